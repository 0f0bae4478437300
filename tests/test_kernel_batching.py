"""The native kernels on a batch (``jax.vmap`` of their primitives), on a shard's rows, at
out-of-range indices and at non-finite values.

* Under ``jax.vmap`` each primitive's batching rule binds the same primitive on the batch, which
  the CPU lowering runs as one native call: a batch equals a loop of single calls bit for bit
  (each element is computed as an unbatched call computes it), for a batched reward, a stacked
  MDP, both, and nested vmaps; and the vmapped program calls the kernel, not jnp.
* Values ``[R]`` with R != S (one shard's states reading a larger value vector) agree with jnp.
* Indices outside ``[0, R)`` under ``jit``, where eager validation cannot see them, give what the
  jnp path gives (XLA clamps a gather and drops a scatter update; a negative index counts from
  the end), never a read or write outside the buffers.
* NaN and +-inf in rewards and values give what jnp gives, in every lane (the vector lanes and the
  scalar tail).
"""

from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from maxent_jax import _backup, _push
from maxent_jax import _validation as V
from conftest import make_sparse, pad_to_per_action, random_dense

pytestmark = pytest.mark.skipif(
    shutil.which("c++") is None and shutil.which("g++") is None,
    reason="no C++ compiler: the kernels are off and the jnp path (tested everywhere else) runs",
)

MDP_KEYS = ("succ", "prob", "pmask", "terminal", "dead_end")


def _problem(seed, S, A, B, *, dtype, R=None, N=None, stacked=False):
    """Random arguments of one backup (values ``[R]``, R = S unless given), with masked actions,
    an impossible value and terminal states; with N, N rewards and values (and, ``stacked``, N
    MDPs) on a leading axis."""
    rng = np.random.default_rng(seed)
    R = S if R is None else R
    lead = () if N is None else (N,)
    mdp_lead = lead if stacked else ()
    succ = rng.integers(0, R, mdp_lead + (B, A, S)).astype(np.int32)
    prob = rng.dirichlet(np.ones(B), mdp_lead + (A, S))
    prob = np.moveaxis(prob, -1, -3)
    mask = rng.random(mdp_lead + (A, S)) < 0.75
    mask[..., 0, :] = True
    pmask = mask
    reward = np.where(mask, rng.normal(size=lead + (A, S)) * 3, V.NEG)
    v_next = rng.normal(size=lead + (R,)) * 5
    v_next[..., 2] = V.NEG
    terminal = rng.random(mdp_lead + (S,)) < 0.1
    discount = rng.uniform(0.5, 1.0, lead + (1,))
    v_terminal = rng.normal(size=lead + (S,))
    ct = rng.normal(size=lead + (S,))
    x = rng.random(lead + (A, S))
    # tangents of the reverse step's cotangent, values and reward (its tangent kernel)
    dct, dv, dr = rng.normal(size=lead + (S,)), rng.normal(size=lead + (R,)), rng.normal(size=lead + (A, S))
    f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    return dict(
        v_next=f(v_next),
        reward=f(reward),
        discount=f(discount),
        v_terminal=f(v_terminal),
        succ=jnp.asarray(succ),
        prob=f(prob),
        pmask=jnp.asarray(pmask),
        terminal=jnp.asarray(terminal),
        dead_end=jnp.zeros(terminal.shape, bool),
        ct=f(ct),
        x=f(x),
        dct=f(dct),
        dv=f(dv),
        dr=f(dr),
    )


def _value(p, causal=True):
    return _backup.soft_value(
        p["v_next"],
        p["reward"],
        p["discount"],
        p["v_terminal"],
        p["succ"],
        p["prob"],
        p["pmask"],
        p["terminal"],
        causal,
    )


def _vjp(p, causal=True):
    return _backup._vjp_p.bind(
        p["ct"],
        p["v_next"],
        p["reward"],
        p["discount"],
        p["succ"],
        p["prob"],
        p["pmask"],
        p["terminal"],
        causal=causal,
        batch=(),
    )


def _tangent(p, causal=True):
    return _backup._tangent_p.bind(
        *(p[k] for k in ("ct", "v_next", "reward", "discount", "succ", "prob", "pmask", "terminal", "dct", "dv", "dr")),
        causal=causal,
        cols=False,
        batch=(),
    )


def _policy(p, causal=True):
    return _backup.soft_policy(
        p["v_next"],
        p["reward"],
        p["discount"],
        p["v_terminal"],
        p["succ"],
        p["prob"],
        p["pmask"],
        p["terminal"],
        p["dead_end"],
        causal,
    )


def _push_rows(p):
    return _push.push_rows(p["x"], p["prob"], p["succ"], num_rows=p["v_next"].shape[-1])


KERNELS = {
    "value": (_value, "MjSoftBackupValue"),
    "vjp": (_vjp, "MjSoftBackupVjpF"),  # F32 / F64: not the tangent's MjSoftBackupVjpTangent
    "tangent": (_tangent, "MjSoftBackupVjpTangent"),
    "policy": (_policy, "MjSoftBackupPolicy"),
    "push": (_push_rows, "MjPush"),
}
BATCHED_KEYS = ("v_next", "reward", "discount", "v_terminal", "ct", "x", "dct", "dv", "dr")


def _loop(fn, p, N, batched):
    outs = [jax.jit(fn)({k: (v[m] if k in batched else v) for k, v in p.items()}) for m in range(N)]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *outs)


@pytest.mark.parametrize("kind", sorted(KERNELS))
@pytest.mark.parametrize("case", ["rewards", "mdps", "nested"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_vmap_runs_the_kernel_and_equals_a_loop_bit_for_bit(kind, case, dtype, x64):
    fn, target = KERNELS[kind]
    S, A, B, N = 37, 3, 2, 5  # S not a multiple of 8: vector lanes and a scalar tail
    p = _problem(0, S, A, B, dtype=dtype, N=N, stacked=case != "rewards")
    batched = BATCHED_KEYS + (MDP_KEYS if case != "rewards" else ())
    if case == "nested":
        # outer vmap over the MDPs (and their rewards), inner over 2 rewards each (shared MDP)
        inner = {k: (jnp.stack([v, v * 0.5 + 0.1]) if k in BATCHED_KEYS else v) for k, v in p.items()}
        inner_axes = {k: (0 if k in BATCHED_KEYS else None) for k in p}
        f = jax.jit(
            jax.vmap(jax.vmap(fn, in_axes=(inner_axes,)), in_axes=({k: (1 if k in BATCHED_KEYS else 0) for k in p},))
        )
        got = f(inner)
        want = jax.tree.map(
            lambda *xs: jnp.stack(xs, 1),
            *[
                _loop(fn, {k: (v[j] if k in BATCHED_KEYS else v) for k, v in inner.items()}, N, batched)
                for j in range(2)
            ],
        )
        text = f.lower(inner).as_text()
    else:
        axes = ({k: (0 if k in batched else None) for k in p},)
        f = jax.jit(jax.vmap(fn, in_axes=axes))
        got = f(p)
        want = _loop(fn, p, N, batched)
        text = f.lower(p).as_text()
    assert target in text, "the vmapped program must call the native kernel"
    jax.tree.map(np.testing.assert_array_equal, got, want)


def test_vmap_of_the_pass_gradient_and_hessian_equal_a_loop(x64):
    """Through the public functions, on a sparse MDP large enough for the per-action backups the
    kernels run: a vmapped pass, gradient and Hessian over rewards against a loop of single calls
    (float64: one computation in two summation orders agrees to ~1e-12), the kernels in the
    vmapped programs."""
    rng = np.random.default_rng(1)
    small = make_sparse(random_dense(rng, 6, 3, num_successors=2, masked=True, terminal=True))
    mdp = pad_to_per_action(small)
    S = mdp.num_states
    T = 4
    demos = mj.sample_demonstrations(
        jax.random.PRNGKey(0), small, mj.soft_value_iteration(small, jnp.zeros(6), horizon=T).policy, num_trajectories=8
    )
    rewards = jax.random.normal(jax.random.PRNGKey(2), (3, S))
    ll = lambda r: mj.log_likelihood(mdp, r, demos, horizon=T)  # noqa: E731

    def visitation(r):
        return mj.state_visitation(mdp, mj.soft_value_iteration(mdp, r, horizon=T).policy)

    for fn, target in ((visitation, "MjSoftBackupPolicy"), (jax.grad(ll), "MjSoftBackupVjp")):
        f = jax.jit(jax.vmap(fn))
        assert target in f.lower(rewards).as_text()
        want = jnp.stack([jax.jit(fn)(r) for r in rewards])
        np.testing.assert_allclose(f(rewards), want, rtol=1e-12, atol=1e-12)
    theta = jax.random.normal(jax.random.PRNGKey(3), (2, mdp.features.shape[-1]))
    hess = jax.hessian(lambda th: ll(mdp.features @ th))
    got = jax.jit(jax.vmap(hess))(theta)
    want = jnp.stack([jax.jit(hess)(th) for th in theta])
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_the_tangent_kernel_takes_columns_of_tangents_sharing_a_step(dtype, x64, monkeypatch):
    """``jax.vmap`` of the reverse step's tangent over its tangents alone (``jacfwd``'s columns:
    the primal step shared) runs the kernel on K columns per element, also under a second vmap
    over the rewards: bit for bit a loop of single calls (each column computed as alone), and the
    jnp definition's numbers with the kernels off."""
    S, A, B, N, K = 37, 3, 2, 4, 3
    p = _problem(7, S, A, B, dtype=dtype, N=N)
    rng = np.random.default_rng(8)
    cols = {k: jnp.asarray(rng.normal(size=(K,) + p[k].shape), dtype) for k in ("dct", "dv", "dr")}
    p = dict(p, **cols)  # tangents [K, N, ...]
    primal_keys = ("v_next", "reward", "discount", "ct")

    def columns(q):  # K tangent columns sharing one element's step
        return jax.vmap(_tangent, in_axes=({k: (0 if k in cols else None) for k in q},))(q)

    f = jax.jit(jax.vmap(columns, in_axes=({k: (1 if k in cols else 0 if k in primal_keys else None) for k in p},)))
    got = f(p)
    assert "MjSoftBackupVjpTangent" in f.lower(p).as_text()
    single = jax.jit(_tangent)
    want = [
        [
            single({k: (v[j, m] if k in cols else v[m] if k in primal_keys else v) for k, v in p.items()})
            for j in range(K)
        ]
        for m in range(N)
    ]
    want = jax.tree.map(lambda *xs: jnp.stack(xs).reshape((N, K) + xs[0].shape), *[w for row in want for w in row])
    jax.tree.map(np.testing.assert_array_equal, got, want)
    plain, text = _kernels_off(monkeypatch, f, p)
    assert "MjSoftBackupVjpTangent" not in text
    tol = 1e-12 if dtype == "float64" else 2e-5  # float32: the kernel's polynomial exp, ~1e-7 relative
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=tol, atol=tol), got, plain)


def test_the_tangent_kernel_takes_empty_batches_and_no_columns(x64):
    """No tangent columns (``jacfwd`` in zero weights) and an empty batch: empty results of the
    right shapes from the kernel's program, as jnp gives (the kernel writes nothing)."""
    p = _problem(9, 37, 3, 2, dtype="float64", N=4)
    cols = {k: jnp.zeros((0,) + p[k].shape) for k in ("dct", "dv", "dr")}
    q = dict(p, **cols)
    primal_keys = ("v_next", "reward", "discount", "ct")

    def columns(x):
        return jax.vmap(_tangent, in_axes=({k: (0 if k in cols else None) for k in x},))(x)

    f = jax.jit(jax.vmap(columns, in_axes=({k: (1 if k in cols else 0 if k in primal_keys else None) for k in q},)))
    assert "MjSoftBackupVjpTangent" in f.lower(q).as_text()
    assert [o.shape for o in f(q)] == [(4, 0, 37), (4, 0, 3, 37)]
    empty = {k: (v[:0] if k in BATCHED_KEYS else v) for k, v in p.items()}
    g = jax.jit(jax.vmap(_tangent, in_axes=({k: (0 if k in BATCHED_KEYS else None) for k in empty},)))
    assert "MjSoftBackupVjpTangent" in g.lower(empty).as_text()
    assert [o.shape for o in g(empty)] == [(0, 37), (0, 3, 37)]


def _kernels_off(monkeypatch, fn, *args):
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "0")
    try:
        f = jax.jit(lambda *a: fn(*a))  # a fresh function: the switch acts when a program is lowered
        return f(*args), f.lower(*args).as_text()
    finally:
        monkeypatch.delenv("MAXENT_JAX_NATIVE")


@pytest.mark.parametrize("kind", sorted(KERNELS))
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_rows_other_than_states_agree_with_jnp(kind, dtype, x64, monkeypatch):
    """Values of R = 50 rows read by S = 21 states (one shard of a larger MDP's states)."""
    fn, target = KERNELS[kind]
    p = _problem(3, 21, 3, 2, dtype=dtype, R=50)
    f = jax.jit(lambda q: fn(q))
    got = f(p)
    assert target in f.lower(p).as_text()
    want, text = _kernels_off(monkeypatch, fn, p)
    assert target not in text
    tol = 1e-12 if dtype == "float64" else 2e-5  # float32: the kernel's polynomial exp / log, ~1e-7 each
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=tol, atol=tol), got, want)


@pytest.mark.parametrize("kind", sorted(KERNELS))
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_out_of_range_indices_under_jit_do_what_jnp_does(kind, dtype, x64, monkeypatch):
    """Successors traced under jit (no eager check sees them) beyond the rows, at -1 and below -R:
    the same result as the jnp path (XLA clamps a gather and drops a scatter update), with no
    read or write outside the kernel's buffers (tests/sanitize: AddressSanitizer)."""
    fn, target = KERNELS[kind]
    p = _problem(4, 29, 3, 2, dtype=dtype)
    succ = np.array(p["succ"])
    succ[0, 0, :6] = [29, 10_000, -1, -29, -30, -100_000]
    succ[1, 2, 20:23] = [2**31 - 1, -(2**31), 31]
    p["succ"] = jnp.asarray(succ)
    f = jax.jit(lambda q: fn(q))
    got = f(p)
    assert target in f.lower(p).as_text()
    want, _ = _kernels_off(monkeypatch, fn, p)
    tol = 1e-12 if dtype == "float64" else 2e-5
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=tol, atol=tol), got, want)


@pytest.mark.parametrize("kind", ["value", "vjp", "tangent", "policy"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_non_finite_inputs_give_what_jnp_gives_in_every_lane(kind, bad, dtype, x64, monkeypatch):
    """A non-finite reward at a state in a vector lane (s = 3) and in the scalar tail (s = 36),
    and a non-finite value read by some successors: NaN where jnp has NaN, the same numbers
    elsewhere."""
    fn, target = KERNELS[kind]
    p = _problem(5, 37, 3, 2, dtype=dtype)
    p["reward"] = p["reward"].at[1, 3].set(bad).at[0, 36].set(bad)
    p["pmask"] = p["pmask"].at[1, 3].set(True).at[0, 36].set(True)
    p["terminal"] = p["terminal"].at[3].set(False).at[36].set(False)
    p["v_next"] = p["v_next"].at[11].set(bad)
    f = jax.jit(lambda q: fn(q))
    got = f(p)
    assert target in f.lower(p).as_text()
    want, _ = _kernels_off(monkeypatch, fn, p)
    if bad != -np.inf:
        assert any(np.isnan(np.asarray(w)).any() for w in jax.tree.leaves(want))  # the case tests something
    tol = 1e-12 if dtype == "float64" else 2e-5

    def same(a, b):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(np.where(np.isnan(a), 0, a), np.where(np.isnan(b), 0, b), rtol=tol, atol=tol)

    jax.tree.map(same, got, want)


def test_a_vmapped_call_the_kernels_do_not_take_warns_once_and_runs_jnp(x64, monkeypatch):
    """Nine actions (the kernels take at most eight): the vmapped value step runs the jnp
    definition, with one warning naming the operands, and equals the loop."""
    monkeypatch.setattr(_backup, "_WARNED_BATCHES", set())
    p = _problem(6, 20, 9, 2, dtype="float64", N=3)
    axes = ({k: (0 if k in BATCHED_KEYS else None) for k in p},)
    with pytest.warns(RuntimeWarning, match="vmapped value step"):
        f = jax.jit(jax.vmap(_value, in_axes=axes))
        text = f.lower(p).as_text()
    assert "MjSoftBackupValue" not in text
    np.testing.assert_allclose(f(p), _loop(_value, p, 3, BATCHED_KEYS), rtol=1e-12, atol=1e-12)
