"""``fit`` with a new but equal optimizer object reuses the compiled loop.

Compilations are counted with ``jax.monitoring``: every program jax builds is traced
(``/jax/core/compile/jaxpr_trace_duration``) and compiled or fetched from the persistent cache
(``backend_compile_duration``); a call that reuses a compiled program records neither.
"""

from __future__ import annotations

import collections
import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import maxent_jax as mj
from maxent_jax import _fit_loop, train

T = 4
EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/backend_compile_duration")


@contextlib.contextmanager
def compile_events():
    counts = collections.Counter()

    def listener(name, secs, **kwargs):
        if name in EVENTS:
            counts[name] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counts
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def _fit(problem, optimizer, **kw):
    mdp, demos = problem
    res = mj.fit(mdp, demos, horizon=T, steps=3, optimizer=optimizer, **kw)
    jax.block_until_ready(res.params)
    return res


@pytest.mark.parametrize("make", [lambda: optax.adam(1e-2), lambda: optax.lbfgs()], ids=["adam", "lbfgs"])
def test_an_equal_inline_optimizer_compiles_nothing(problem, make):
    first = _fit(problem, make())
    with compile_events() as counts:
        second = _fit(problem, make())
    assert not counts, f"the second fit with an equal optimizer compiled: {dict(counts)}"
    np.testing.assert_array_equal(np.asarray(first.params), np.asarray(second.params))


def test_a_different_optimizer_compiles_and_is_the_one_used(problem):
    _fit(problem, optax.adam(1e-2))
    with compile_events() as counts:
        other = _fit(problem, optax.adam(0.3))
    assert counts, "adam(0.3) reused adam(1e-2)'s program"
    # the default optimizer is Adam at a traced learning rate: the same steps
    default = _fit(problem, None, learning_rate=0.3)
    np.testing.assert_allclose(np.asarray(other.params), np.asarray(default.params), rtol=1e-6)
    # and another optimizer type is not mistaken for Adam: SGD's steps by hand
    mdp, demos = problem
    p = jnp.zeros(mdp.features.shape[-1])
    for _ in range(3):
        _, g = mj.loss_and_grad(mdp, demos, p, horizon=T)
        p = p - 0.3 * g
    sgd = _fit(problem, optax.sgd(0.3))
    np.testing.assert_allclose(np.asarray(sgd.params), np.asarray(p), rtol=1e-5, atol=1e-7)


def _key(opt):
    return _fit_loop.OptimizerKey(opt)


def test_optimizer_keys_compare_structure():
    assert _key(optax.lbfgs()) == _key(optax.lbfgs())
    assert hash(_key(optax.lbfgs())) == hash(_key(optax.lbfgs()))
    assert _key(optax.adam(1e-2)) == _key(optax.adam(1e-2))
    sched = lambda: optax.exponential_decay(0.1, 10, 0.9)  # noqa: E731
    assert _key(optax.adam(sched())) == _key(optax.adam(sched()))
    assert _key(optax.adam(1e-2)) != _key(optax.adam(2e-2))
    assert _key(optax.adam(1e-2)) != _key(optax.sgd(1e-2))
    assert _key(optax.adam(1e-2)) != _key(optax.adam(np.float32(1e-2)))  # another constant dtype
    assert _key(optax.lbfgs()) != _key(optax.lbfgs(memory_size=5))
    # small arrays by value, an object it cannot see into by identity
    mask = np.array([True, False])
    assert _key(optax.masked(optax.sgd(0.1), mask)) == _key(optax.masked(optax.sgd(0.1), mask.copy()))

    class Opaque:
        pass

    shared = Opaque()

    def scaled(obj):
        return optax.GradientTransformation(lambda p: optax.EmptyState(), lambda g, s, p=None: ((g, obj), s))

    assert _key(scaled(shared)) == _key(scaled(shared))
    assert _key(scaled(Opaque())) != _key(scaled(Opaque()))


def test_compiled_loops_are_kept_for_a_bounded_number_of_optimizers(monkeypatch):
    cleared = []

    class Stub:
        def __init__(self, name):
            self.name = name

        def clear_cache(self):
            cleared.append(self.name)

    monkeypatch.setattr(_fit_loop, "KEYS_KEPT", 3)
    monkeypatch.setattr(_fit_loop, "keys_seen", collections.OrderedDict())
    for name in ("_run", "_run_restarts"):
        monkeypatch.setattr(train, name, Stub(name))
    monkeypatch.setattr(train._batched_fit, "run", Stub("batched"))
    for lr in (0.1, 0.2, 0.3):
        _fit_loop.optimizer_key(optax.sgd(lr))
    _fit_loop.optimizer_key(optax.sgd(0.1))  # seen: kept, nothing cleared
    assert not cleared and len(_fit_loop.keys_seen) == 3
    _fit_loop.optimizer_key(optax.sgd(0.4))
    assert sorted(cleared) == ["_run", "_run_restarts", "batched"]
    assert len(_fit_loop.keys_seen) <= 3
