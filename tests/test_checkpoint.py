"""Tests for maxent_jax.checkpoint: round trips, atomic writes, corruption, resumed fits."""

import os
import stat
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from maxent_jax import checkpoint as ck


class _Hist(NamedTuple):
    loss: np.ndarray
    grad_norm: np.ndarray


def _tree_equal(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb, (ta, tb)
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def _adam_state(params):
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-2))
    state = opt.init(params)
    grads = jax.tree_util.tree_map(jnp.ones_like, params)
    _, state = opt.update(grads, state, params)
    return state


def test_round_trip_restores_structure_dtypes_and_values(tmp_path):
    params = {"w": jnp.arange(6.0).reshape(2, 3), "layers": [jnp.ones(3), (jnp.zeros(2), None)]}
    state = _adam_state(params)
    hist = _Hist(loss=np.linspace(1, 0, 5, dtype=np.float32), grad_norm=np.ones(5, np.float32))
    path = ck.save_checkpoint(
        tmp_path / "c.npz", params=params, opt_state=state, history=hist, metadata={"lr": 0.01, "tag": "x"}
    )
    out = ck.load_checkpoint(path)
    _tree_equal(out.params, params)
    _tree_equal(out.opt_state, state)  # optax NamedTuple states come back as themselves
    assert type(out.history) is _Hist
    _tree_equal(out.history, hist)
    assert out.step == 5  # from len(history.loss)
    assert out.metadata == {"lr": 0.01, "tag": "x"}
    # the restored optimizer state is usable
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-2))
    jax.tree_util.tree_map(jnp.asarray, out.opt_state)
    opt.update(jax.tree_util.tree_map(jnp.ones_like, params), out.opt_state, params)


def test_like_template_checks_shapes_and_dtypes(tmp_path):
    params = {"w": np.ones(3, np.float32)}
    p = ck.save_checkpoint(tmp_path / "c.npz", params=params, step=7)
    template = ck.Checkpoint(params={"w": np.zeros(3, np.float32)})
    out = ck.load_checkpoint(p, like=template)
    assert out.step == 7
    np.testing.assert_array_equal(out.params["w"], 1.0)
    with pytest.raises(ValueError, match="shape"):
        ck.load_checkpoint(p, like=ck.Checkpoint(params={"w": np.zeros(4, np.float32)}))
    with pytest.raises(ValueError, match="dtype"):
        ck.load_checkpoint(p, like=ck.Checkpoint(params={"w": np.zeros(3, np.float64)}))
    with pytest.raises(ValueError, match="leaves"):
        ck.load_checkpoint(p, like=ck.Checkpoint(params={"w": np.zeros(3), "b": np.zeros(1)}))


def test_crash_mid_save_leaves_previous_checkpoint_intact(tmp_path, monkeypatch):
    path = tmp_path / "c.npz"
    ck.save_checkpoint(path, params={"w": np.arange(4.0)}, step=1)
    before = path.read_bytes()

    real_savez = np.savez

    def crashing_savez(f, **arrays):
        real_savez(f, **arrays)  # bytes hit the temp file ...
        f.seek(len(before) // 3)
        f.truncate()  # ... a partial file ...
        raise KeyboardInterrupt("killed mid-save")  # ... and the process dies

    monkeypatch.setattr(np, "savez", crashing_savez)
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint(path, params={"w": np.arange(4.0) * 100}, step=2)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["c.npz"]  # temp file cleaned up
    out = ck.load_checkpoint(path)
    assert out.step == 1
    np.testing.assert_array_equal(out.params["w"], np.arange(4.0))


def test_damaged_files_raise_value_error(tmp_path):
    path = tmp_path / "c.npz"
    ck.save_checkpoint(path, params={"w": np.arange(1000.0)})
    data = bytearray(path.read_bytes())

    truncated = tmp_path / "t.npz"
    truncated.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(ValueError, match="truncated or corrupt|corrupt"):
        ck.load_checkpoint(truncated)

    # flip bytes inside the stored array data (npz members are stored uncompressed)
    flipped = tmp_path / "f.npz"
    raw = bytes(data)
    needle = np.arange(1000.0)[500:502].tobytes()
    i = raw.index(needle)
    damaged = bytearray(raw)
    damaged[i] ^= 0xFF
    flipped.write_bytes(bytes(damaged))
    with pytest.raises(ValueError, match="corrupt"):
        ck.load_checkpoint(flipped)

    foreign = tmp_path / "other.npz"
    np.savez(foreign, a=np.ones(2))
    with pytest.raises(ValueError, match="not a maxent-jax checkpoint"):
        ck.load_checkpoint(foreign)
    with pytest.raises(ValueError, match="no checkpoint file"):
        ck.load_checkpoint(tmp_path / "missing.npz")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(params={1: np.ones(2)}), "keys must be str"),
        (dict(params={"w": np.array(["a"])}), "dtype"),
        (dict(params={"w": object()}), "cannot save a pytree node"),
        (dict(params=np.ones(2), metadata={"f": object()}), "JSON"),
        (dict(params=np.ones(2), step=-1), "step"),
    ],
)
def test_save_rejects_bad_input(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ck.save_checkpoint(tmp_path / "c.npz", **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_save_rejects_missing_directory_and_traced_values(tmp_path):
    with pytest.raises(ValueError, match="directory"):
        ck.save_checkpoint(tmp_path / "nope" / "c.npz", params=np.ones(2))

    @jax.jit
    def inside(x):
        ck.save_checkpoint(tmp_path / "c.npz", params=x)
        return x

    with pytest.raises(ValueError, match="traced"):
        inside(jnp.ones(2))


# ----------------------------------------------------------------------------------------------
# resumed fits (needs the core engine)

import maxent_jax as mj  # noqa: E402


@pytest.fixture(scope="module")
def problem():
    """A small float64 problem: the resume tests compare a resumed fit with an uninterrupted one
    (the same steps in differently chunked programs, equal up to reduction order: ~1e-16 relative
    in float64 on any CPU), at 1e-10; the tests that use it take the ``x64`` fixture."""
    with jax.enable_x64(True):
        return _problem()


def _problem():
    rng = np.random.default_rng(0)
    S, A, K, T = 6, 3, 3, 5
    P = rng.dirichlet(np.ones(S), size=(S, A))
    feats = rng.normal(size=(S, K))
    mdp = mj.TabularMDP(P, np.full(S, 1.0 / S), features=feats)
    expert = mj.soft_value_iteration(mdp, feats @ np.array([1.0, -0.5, 0.3]), horizon=T)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(1), mdp, expert.policy, num_trajectories=40)
    return mdp, demos, T


def _assert_results_close(a, b, rtol=1e-10, atol=1e-12):
    for x, y in zip(
        jax.tree_util.tree_leaves((a.params, a.opt_state, a.history, a.reward)),
        jax.tree_util.tree_leaves((b.params, b.opt_state, b.history, b.reward)),
    ):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


def test_resume_from_saved_state_equals_uninterrupted_fit(tmp_path, x64, problem):
    mdp, demos, T = problem
    opts = dict(horizon=T, learning_rate=0.1, l2=0.01)
    full = mj.fit(mdp, demos, steps=8, **opts)
    first = mj.fit(mdp, demos, steps=4, **opts)
    ck.save_checkpoint(tmp_path / "c.npz", params=first.params, opt_state=first.opt_state, history=first.history)
    saved = ck.load_checkpoint(tmp_path / "c.npz", like=first)  # a fresh process would do this
    assert saved.step == 4
    rest = mj.fit(mdp, demos, steps=4, params=saved.params, opt_state=saved.opt_state, **opts)
    assert rest.params.dtype == np.float64
    np.testing.assert_allclose(rest.params, full.params, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(
        np.concatenate([saved.history.loss, rest.history.loss]), full.history.loss, rtol=1e-10, atol=1e-12
    )
    # without the optimizer state, Adam restarts its moments: a different path
    cold = mj.fit(mdp, demos, steps=4, params=saved.params, **opts)
    assert not np.allclose(cold.params, full.params, rtol=1e-4, atol=1e-5)


def test_fit_with_checkpoints_survives_a_crash(tmp_path, x64, problem):
    mdp, demos, T = problem
    model = mj.mlp_reward((8,))
    opt = optax.chain(optax.clip_by_global_norm(5.0), optax.adam(0.05))
    opts = dict(horizon=T, reward_model=model, optimizer=opt, key=jax.random.PRNGKey(3))
    full = mj.fit(mdp, demos, steps=8, **opts)

    calls = []

    def dying_fit(*args, **kwargs):
        if len(calls) == 1:
            raise KeyboardInterrupt("power cut")
        calls.append(kwargs["steps"])
        return mj.fit(*args, **kwargs)

    path = tmp_path / "run.npz"
    with pytest.raises(KeyboardInterrupt):
        ck.fit_with_checkpoints(
            mdp, demos, path=path, steps=8, chunk_steps=4, fit=dying_fit, metadata={"run": "a"}, **opts
        )
    assert ck.load_checkpoint(path).step == 4
    resumed = ck.fit_with_checkpoints(mdp, demos, path=path, steps=8, chunk_steps=4, metadata={"run": "a"}, **opts)
    assert resumed.history.loss.shape == (8,)
    _assert_results_close(resumed, full)
    # a finished checkpoint returns the same result without optimising further
    again = ck.fit_with_checkpoints(
        mdp,
        demos,
        path=path,
        steps=8,
        chunk_steps=4,
        fit=lambda *a, **k: pytest.fail("should not fit"),
        metadata={"run": "a"},
        **opts,
    )
    _assert_results_close(again, full)
    with pytest.raises(ValueError, match="metadata"):
        ck.fit_with_checkpoints(mdp, demos, path=path, steps=8, metadata={"run": "b"}, **opts)
    with pytest.raises(ValueError, match="already has 8 steps"):
        ck.fit_with_checkpoints(mdp, demos, path=path, steps=4, metadata={"run": "a"}, **opts)


@pytest.mark.parametrize("umask, expected", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_write_honours_the_umask_like_open(tmp_path, umask, expected):
    old = os.umask(umask)
    try:
        ck.save_checkpoint(tmp_path / "c.npz", params={"w": np.arange(3.0)})
        ck.atomic_write(tmp_path / "raw.bin", lambda f: f.write(b"x"), durable=False)
        with open(tmp_path / "plain.bin", "wb"):
            pass
    finally:
        os.umask(old)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()}
    assert modes == {"c.npz": expected, "raw.bin": expected, "plain.bin": expected}


def test_atomic_write_keeps_an_existing_files_mode(tmp_path):
    path = tmp_path / "c.npz"
    ck.save_checkpoint(path, params={"w": np.arange(3.0)})
    os.chmod(path, 0o640)
    ck.save_checkpoint(path, params={"w": np.arange(4.0)})
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    np.testing.assert_array_equal(ck.load_checkpoint(path).params["w"], np.arange(4.0))


def test_fit_with_checkpoints_rejects_restarts(tmp_path):
    with pytest.raises(ValueError, match="restarts= cannot be resumed"):
        ck.fit_with_checkpoints(None, None, path=tmp_path / "c.npz", steps=4, restarts=2)
