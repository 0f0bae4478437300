"""The native soft-backup kernels (maxent_jax/_kernels/soft_backup.cc, the CPU lowering of
maxent_jax/_backup.py's primitives) against a NumPy loop and an independent jnp backup, and every
JAX transformation through ``soft_value``, with the kernels on and off.

Which path ran is checked on the lowered program (a ``custom_call`` is the kernel), since the
switch ``MAXENT_JAX_NATIVE`` acts when a program is lowered: each variant is a fresh function.
"""

from __future__ import annotations

import functools
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from maxent_jax import _backup, _kernels
from maxent_jax import _validation as V
from conftest import make_sparse, pad_to_per_action, random_dense

NEG, IMPOSSIBLE = V.NEG, V.IMPOSSIBLE

needs_compiler = pytest.mark.skipif(
    shutil.which("c++") is None and shutil.which("g++") is None,
    reason="no C++ compiler: the kernels are off and the jnp path (tested everywhere else) runs",
)


def _problem(seed, S, A, B, *, causal, per_state, dtype, G=None, terminal_per_column=False):
    """Random backup arguments with masked actions (reward NEG), impossible values (NEG in V'),
    terminal states, a state whose actions are all masked and S not a multiple of 8; values
    ``[S]``, or ``[S, G]`` (G columns sharing the MDP and the reward; ``terminal_per_column``:
    each column its own terminal states, as each goal of a goal chunk has)."""
    rng = np.random.default_rng(seed)
    shape = (S,) if G is None else (S, G)
    succ = rng.integers(0, S, (B, A, S)).astype(np.int32)
    prob = rng.dirichlet(np.ones(B), (A, S)).transpose(2, 0, 1) if causal else np.ones((B, A, S))
    mask = rng.random((A, S)) < 0.75
    mask[0, : S // 2] = True
    mask[:, 1] = False  # no valid action: a dead end
    # the policy's actions, as Planes.policy_mask builds them: all of them where none is valid
    pmask = np.where(mask.any(0), mask, True)
    reward = np.where(mask, rng.normal(size=(A, S)) * 3, NEG)
    v_next = rng.normal(size=shape) * 5
    v_next[2] = NEG
    terminal = rng.random(shape if terminal_per_column else (S,)) < 0.1
    terminal[1] = False
    discount = rng.uniform(0.5, 1.0, S if per_state else 1)
    v_terminal = rng.normal(size=shape)
    # no valid action and not terminal (per state: the policy kernel's [S] layout)
    dead_end = ~mask.any(0) & ~(terminal if terminal.ndim == 1 else terminal.any(1))
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return dict(
        v_next=f(v_next),
        reward=f(reward),
        discount=f(discount),
        v_terminal=f(v_terminal),
        succ=jnp.asarray(succ),
        prob=f(prob),
        pmask=jnp.asarray(pmask),
        terminal=jnp.asarray(terminal),
        dead_end=jnp.asarray(dead_end),
    )


def _numpy_value(p, causal):
    """V of the backup, one state (and column) at a time in float64 NumPy."""
    v_next, reward, discount = (np.asarray(p[k], np.float64) for k in ("v_next", "reward", "discount"))
    succ, prob, pmask, terminal = (np.asarray(p[k]) for k in ("succ", "prob", "pmask", "terminal"))
    v_terminal = np.asarray(p["v_terminal"], np.float64)
    B, A, S = succ.shape
    columns = v_next.reshape(S, -1)
    terminal = np.broadcast_to(terminal.reshape(S, -1), columns.shape)
    out = np.empty(columns.shape)
    for s in range(S):
        for g in range(columns.shape[1]):
            if terminal[s, g]:
                out[s, g] = v_terminal.reshape(S, -1)[s, g]
                continue
            d = discount[s] if discount.size == S else discount[0]
            xs = []
            for a in range(A):
                c = (
                    sum(prob[b, a, s] * columns[succ[b, a, s], g] for b in range(B))
                    if causal
                    else columns[succ[0, a, s], g]
                )
                q = reward[a, s] + d * c
                if pmask[a, s]:
                    xs.append(q if q > IMPOSSIBLE else NEG)
            m = max(xs)
            out[s, g] = m + np.log(sum(np.exp(x - m) for x in xs))
    return out.reshape(v_next.shape)


def _jnp_value(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, causal):
    """The backup in jnp on stacked planes, written apart from the library's: its reference.
    Values ``[S]`` or ``[S, G]`` (then the per-state arrays get a trailing unit axis)."""
    col = (lambda x: x[..., None]) if v_next.ndim == 2 else (lambda x: x)
    c = jnp.sum(col(prob) * v_next[succ], axis=0) if causal else v_next[succ[0]]
    q = col(reward) + col(discount) * c
    x = jnp.where(col(pmask), jnp.where(q > IMPOSSIBLE, q, NEG), -jnp.inf)
    m = jax.lax.stop_gradient(jnp.max(x, axis=0))
    v = m + jnp.log(jnp.sum(jnp.exp(x - m), axis=0))
    return jnp.where(terminal if terminal.ndim == v.ndim else col(terminal), v_terminal, v)


def _native(p, causal):
    return lambda v, r: _backup.soft_value(
        v, r, p["discount"], p["v_terminal"], p["succ"], p["prob"], p["pmask"], p["terminal"], causal
    )


def _reference(p, causal):
    return lambda v, r: _jnp_value(
        v, r, p["discount"], p["v_terminal"], p["succ"], p["prob"], p["pmask"], p["terminal"], causal
    )


def _lowered_uses_kernel(fn, *args) -> bool:
    return "custom_call" in jax.jit(fn).lower(*args).as_text()


def _jit_or_eager(jitted):
    """``f -> jax.jit(f)``, or ``f`` run with jit disabled (each op compiled on its own)."""

    def wrap(f):
        if jitted:
            return jax.jit(f)

        def eager(*args):
            with jax.disable_jit():
                return f(*args)

        return eager

    return wrap


CASES = [  # S, A, B, causal, per-state discount, columns G (None: values [S]), terminal per column
    (101, 4, 1, False, False, None, False),  # the routing layout: ziebart2008, one successor per action
    (37, 3, 2, True, True, None, False),
    (64, 8, 4, True, False, None, False),
    (9, 1, 1, False, True, None, False),
    (13, 5, 3, True, False, None, False),
    (11, 2, 6, True, True, None, False),  # more successors than the 4 unrolled by the planes
    (29, 4, 1, False, False, 8, True),  # a chunk of 8 destinations: one vector register per state
    (17, 3, 2, True, True, 11, False),  # 8 columns in a register, 3 one at a time
    (10, 2, 1, False, True, 3, True),
]


@needs_compiler
@pytest.mark.parametrize("S,A,B,causal,per_state,G,tcol", CASES)
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_kernels_match_numpy_and_jnp(S, A, B, causal, per_state, G, tcol, dtype):
    with jax.enable_x64(dtype == "float64"):
        p = _problem(S * A + B, S, A, B, causal=causal, per_state=per_state, dtype=dtype, G=G, terminal_per_column=tcol)
        ct = jnp.asarray(np.random.default_rng(1).normal(size=p["v_next"].shape), dtype)
        value = lambda v, r: _native(p, causal)(v, r)  # noqa: E731
        pullback = lambda v, r, c: jax.vjp(_native(p, causal), v, r)[1](c)  # noqa: E731
        assert _lowered_uses_kernel(value, p["v_next"], p["reward"])
        assert _lowered_uses_kernel(pullback, p["v_next"], p["reward"], ct)
        got_v = jax.jit(value)(p["v_next"], p["reward"])
        got_ct = jax.jit(pullback)(p["v_next"], p["reward"], ct)
        want_ct = jax.vjp(_reference(p, causal), p["v_next"], p["reward"])[1](ct)
        # float32: the kernel's exp and log (polynomials, relative error < 2e-8) and XLA's differ
        # by a few roundings of 2^-24 in values up to |V| ~ 20 and in weights <= 1: 1e-5 absolute
        # covers ten of them at that size; float64 rounds at 1e-16.
        tol = dict(rtol=1e-12, atol=1e-12) if dtype == "float64" else dict(rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(np.asarray(got_v, np.float64), _numpy_value(p, causal), **tol)
        for g, w in zip(got_ct, want_ct):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), **tol)
        # both cotangents are finite; a masked action and a dead end get none
        assert np.all(np.isfinite(np.asarray(got_ct[0]))) and np.all(np.isfinite(np.asarray(got_ct[1])))
        assert np.all(np.asarray(got_ct[1])[~np.asarray(p["pmask"])] == 0)


@needs_compiler
@pytest.mark.parametrize(
    "S,A,B,G,causal", [(20_004, 2, 2, None, True), (3001, 3, 2, 11, True), (9001, 4, 1, 8, False)]
)  # the last: the routing layout
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_likelihood_step_in_chunks_on_threads(S, A, B, G, causal, dtype, monkeypatch):
    """The likelihood's step and its reverse in chunks of states on XLA's threads against the
    NumPy loop and jnp's vjp, and with one thread the same numbers to the last bit. [S] values:
    2 chunks of the value, the second with a 4-state tail; the reverse in two, the second into a
    scratch cotangent added afterwards. [S, 11] columns: 6 and two; ziebart2008 on [S, 8]: 8 and
    two."""
    with jax.enable_x64(dtype == "float64"):
        p = _problem(S + B, S, A, B, causal=causal, per_state=True, dtype=dtype, G=G, terminal_per_column=G is not None)
        ct = jnp.asarray(np.random.default_rng(1).normal(size=p["v_next"].shape), dtype)
        value = lambda v, r: _native(p, causal)(v, r)  # noqa: E731
        both = lambda v, r, c: (value(v, r), jax.vjp(value, v, r)[1](c))  # noqa: E731
        text = jax.jit(both).lower(p["v_next"], p["reward"], ct).compile().as_text()
        assert "SoftBackupValue" in text and f"[{p['v_next'].size}]{{0}})" in text  # the scratch
        got_v, got_ct = jax.jit(both)(p["v_next"], p["reward"], ct)
        want_ct = jax.vjp(_reference(p, causal), p["v_next"], p["reward"])[1](ct)
        # as test_kernels_match_numpy_and_jnp
        tol = dict(rtol=1e-12, atol=1e-12) if dtype == "float64" else dict(rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(np.asarray(got_v, np.float64), _numpy_value(p, causal), **tol)
        for g, w in zip(got_ct, want_ct, strict=True):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), **tol)
        monkeypatch.setenv("MAXENT_JAX_THREADS", "1")
        one_thread = jax.jit(lambda v, r, c: both(v, r, c))(p["v_next"], p["reward"], ct)
        for g, w in zip(jax.tree_util.tree_leaves(one_thread), jax.tree_util.tree_leaves((got_v, got_ct))):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


def _numpy_policy(p, causal):
    """(V, π, log π) of the backup, one state at a time in float64 NumPy, as soft_value_iteration
    defines them: softmax over the policy's actions; at terminal states V = the boundary and π
    uniform over the policy's actions; π = 0 and log π = NEG off them and at dead ends."""
    v_next, reward, discount, v_terminal = (
        np.asarray(p[k], np.float64) for k in ("v_next", "reward", "discount", "v_terminal")
    )
    succ, prob, pmask, terminal, dead = (np.asarray(p[k]) for k in ("succ", "prob", "pmask", "terminal", "dead_end"))
    B, A, S = succ.shape
    v, pi, log_pi = np.empty(S), np.zeros((A, S)), np.full((A, S), NEG)
    for s in range(S):
        d = discount[s] if discount.size == S else discount[0]
        acts = [a for a in range(A) if pmask[a, s]]
        x = {}
        for a in acts:
            c = sum(prob[b, a, s] * v_next[succ[b, a, s]] for b in range(B)) if causal else v_next[succ[0, a, s]]
            q = reward[a, s] + d * c
            x[a] = q if q > IMPOSSIBLE else NEG
        m = max(x.values())
        total = sum(np.exp(x[a] - m) for a in acts)
        v[s] = v_terminal[s] if terminal[s] else m + np.log(total)
        if dead[s]:
            continue
        for a in acts:
            pi[a, s] = 1 / len(acts) if terminal[s] else np.exp(x[a] - m) / total
            log_pi[a, s] = -np.log(len(acts)) if terminal[s] else x[a] - m - np.log(total)
    return v, pi, log_pi


def _policy_args(p):
    return (p["reward"], p["discount"], p["v_terminal"], p["succ"], p["prob"], p["pmask"], p["terminal"], p["dead_end"])


POLICY_CASES = [c[:5] for c in CASES if c[5] is None] + [
    (4100, 4, 4, True, False),  # two chunks of states on two threads, and a tail of 4 states
]


@needs_compiler
@pytest.mark.parametrize("S,A,B,causal,per_state", POLICY_CASES)
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_policy_kernel_matches_numpy(S, A, B, causal, per_state, dtype, monkeypatch):
    """soft_value_iteration's step (V, π, log π in one native loop, in chunks of states on XLA's
    threads) against a NumPy loop; with one thread, the same numbers to the last bit."""
    with jax.enable_x64(dtype == "float64"):
        p = _problem(S * A + B + 1, S, A, B, causal=causal, per_state=per_state, dtype=dtype)
        step = lambda v: _backup.soft_policy(v, *_policy_args(p), causal)  # noqa: E731
        assert _lowered_uses_kernel(step, p["v_next"])
        got = [np.asarray(x, np.float64) for x in jax.jit(step)(p["v_next"])]
        want = _numpy_policy(p, causal)
        # float32: as test_kernels_match_numpy_and_jnp (values up to |V| ~ 20, π <= 1); log π
        # of an impossible action (NEG - m) is exact to float32's rounding of 1e30: rtol 1e-6
        tol = dict(rtol=1e-12, atol=1e-12) if dtype == "float64" else dict(rtol=1e-6, atol=1e-5)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g, w, **tol)
        np.testing.assert_allclose(got[1].sum(0)[~np.asarray(p["dead_end"])], 1.0, **tol)
        monkeypatch.setenv("MAXENT_JAX_THREADS", "1")
        one_thread = [np.asarray(x, np.float64) for x in jax.jit(lambda v: step(v))(p["v_next"])]
        for g, w in zip(got, one_thread):
            np.testing.assert_array_equal(g, w)


def _policy_kernel_outputs(fn, *args):
    """The shapes of the policy kernel's three outputs in ``fn``'s compiled program."""
    calls = [
        line
        for line in jax.jit(fn).lower(*args).compile().as_text().splitlines()
        if "custom-call(" in line and "SoftBackupPolicy" in line
    ]
    assert len(calls) == 1, calls
    return re.findall(r"f(?:32|64)\[([\d,]*)\]", calls[0].split("custom-call(")[0])


@needs_compiler
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_policy_kernel_computes_only_the_outputs_a_program_reads(dtype):
    """π or log π that nothing reads is left out of the kernel's work (a [0] output, by the
    primitive's dead-code rule), in the step itself and through soft_value_iteration's scan; the
    outputs that are read are bitwise those of the full step."""
    with jax.enable_x64(dtype == "float64"):
        p = _problem(40, 37, 3, 2, causal=True, per_state=True, dtype=dtype)
        step = lambda v: _backup.soft_policy(v, *_policy_args(p), True)  # noqa: E731
        full = jax.jit(step)(p["v_next"])
        S, A = 37, 3
        for pick, shapes in (
            ((0,), ["37", "0", "0"]),
            ((0, 1), ["37", "3,37", "0"]),
            ((2,), ["37", "0", "3,37"]),
            ((0, 1, 2), ["37", "3,37", "3,37"]),
        ):
            part = lambda v, pick=pick: [x for i, x in enumerate(step(v)) if i in pick]  # noqa: E731
            assert _policy_kernel_outputs(part, p["v_next"]) == shapes
            for i, got in zip(pick, jax.jit(part)(p["v_next"])):
                np.testing.assert_array_equal(np.asarray(got), np.asarray(full[i]))
        rng = np.random.default_rng(3)
        mdp = make_sparse(random_dense(rng, S, A, num_successors=2, masked=True, terminal=True))
        r = jnp.asarray(rng.normal(size=(S, A)), dtype)
        solve = lambda r: mj.soft_value_iteration(mdp, r, horizon=4)  # noqa: E731
        assert _policy_kernel_outputs(lambda r: solve(r).policy, r) == [str(S), f"{A},{S}", "0"]
        assert _policy_kernel_outputs(lambda r: solve(r).v, r) == [str(S), "0", "0"]
        every = jax.jit(solve)(r)
        np.testing.assert_array_equal(np.asarray(jax.jit(lambda r: solve(r).policy)(r)), np.asarray(every.policy))
        np.testing.assert_array_equal(np.asarray(jax.jit(lambda r: solve(r).v)(r)), np.asarray(every.v))


@pytest.mark.parametrize("native,jitted", [("on", True), ("on", False), ("off", True)])
def test_soft_value_iteration_composes_through_the_policy_kernel(native, jitted, x64, monkeypatch):
    """grad, jvp, vmap(grad), and jitted also hessian and jacrev(grad), of a scalar of
    soft_value_iteration's outputs on a sparse MDP (masked actions, terminal states), the kernel
    on (jitted and eager) and off (its jnp lowering), against the same on the equal dense MDP
    (XLA's dense backup: another path)."""
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "1" if native == "on" else "0")

    jit_mode = _jit_or_eager(jitted)

    rng = np.random.default_rng(11)
    arrays = random_dense(rng, 6, 3, num_successors=2, masked=True, terminal=True)
    sparse, dense = make_sparse(arrays), mj.TabularMDP(**arrays)
    r0 = jnp.asarray(rng.normal(size=(6, 3)))
    weights = jnp.asarray(rng.normal(size=(3, 6, 3)))

    def scalar_on(mdp):
        def f(r):
            sv = mj.soft_value_iteration(mdp, r, horizon=3)
            live = sv.log_policy > NEG / 2
            return (
                jnp.sum(jnp.sin(sv.policy) * weights)
                + jnp.sum(jnp.where(live, sv.log_policy, 0.0) * weights)
                + jnp.sum(sv.v**2)
                + jnp.sum(jnp.where(sv.q > NEG / 2, jnp.cos(sv.q), 0.0))
            )

        return f

    lib, ref = scalar_on(sparse), scalar_on(dense)
    t = jnp.cos(jnp.arange(r0.size, dtype=r0.dtype)).reshape(r0.shape)
    rs = jnp.stack([r0, 0.5 * r0, -r0])

    def checks(f):
        # every check in one program (compiling dominates; the reference's is jitted once);
        # eagerly, where each op compiles on its own, the second order is left to the jitted run
        def run(r, t, rs):
            first = (f(r), jax.grad(f)(r), jax.jvp(f, (r,), (t,)), jax.vmap(jax.grad(f))(rs))
            return first + ((jax.hessian(f)(r), jax.jacrev(jax.grad(f))(r)) if jitted else ())

        return run

    got, want = jit_mode(checks(lib))(r0, t, rs), jax.jit(checks(ref))(r0, t, rs)
    for u, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(np.asarray(u), np.asarray(w), rtol=1e-10, atol=1e-10)
    # the primal program runs the kernel where it is on
    assert _lowered_uses_kernel(lib, r0) == (native == "on" and _kernels.targets() is not None)


def test_soft_value_iteration_per_action_runs_the_policy_kernel(x64):
    """A sparse MDP large enough to back up per action (one array [S] per action, the road
    networks' layout): the kernel's V, π, log π and Q at the original states equal the dense MDP's."""
    rng = np.random.default_rng(12)
    arrays = random_dense(rng, 9, 3, num_successors=2, masked=True, terminal=True)
    padded, dense = pad_to_per_action(make_sparse(arrays)), mj.TabularMDP(**arrays)
    r = rng.normal(size=(9, 3))
    r_padded = jnp.zeros((padded.num_states, 3)).at[:9].set(r)
    solve = lambda m, r: mj.soft_value_iteration(m, r, horizon=5)  # noqa: E731
    assert _lowered_uses_kernel(solve, padded, r_padded) == (_kernels.targets() is not None)
    got, want = jax.jit(solve)(padded, r_padded), solve(dense, jnp.asarray(r))
    for g, w in zip(got[:4], want[:4]):
        np.testing.assert_allclose(
            np.asarray(g)[..., :9, :] if g.ndim == 3 else np.asarray(g)[:, :9], np.asarray(w), rtol=1e-10, atol=1e-10
        )


def test_threads_setting_is_checked(monkeypatch):
    monkeypatch.setenv("MAXENT_JAX_THREADS", "2")
    assert _kernels.threads() == 2
    for bad in ("-1", "two"):
        monkeypatch.setenv("MAXENT_JAX_THREADS", bad)
        with pytest.raises(ValueError, match="MAXENT_JAX_THREADS"):
            _kernels.threads()


def test_switched_off_lowers_to_jnp(monkeypatch):
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "0")
    p = _problem(0, 21, 4, 1, causal=False, per_state=False, dtype="float32")
    pullback = lambda v, r, c: jax.vjp(_native(p, False), v, r)[1](c)  # noqa: E731
    assert not _lowered_uses_kernel(pullback, p["v_next"], p["reward"], p["v_next"])
    got = jax.jit(pullback)(p["v_next"], p["reward"], p["v_next"])
    want = jax.vjp(_reference(p, False), p["v_next"], p["reward"])[1](p["v_next"])
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6, atol=1e-6)


def _scalar(fn, p):
    """A scalar of two backups (so that V' itself depends on the reward), smooth in every float
    argument: the discount, the boundary values and the probabilities too."""

    def f(r, d, vt, prob):
        args = (d, vt, p["succ"], prob, p["pmask"], p["terminal"])
        v1 = fn(p["v_next"], r, *args)
        v0 = fn(v1, r, *args)
        return jnp.sum(jnp.sin(v0) * jnp.arange(1.0, v0.size + 1).reshape(v0.shape))

    return f


def _transformations(f, first_order_only=False):
    """grad, jvp and vmap(grad) of ``f(r, d, vt, prob)``, and (unless ``first_order_only``)
    hessian, jacrev(grad), jacfwd(grad) and vmap(hessian), as one function of
    ``(x, t, rs)``: the arguments, a tangent of each, and a batch of rewards."""

    def run(x, t, rs):
        out = (
            jax.grad(f, (0, 1, 2, 3))(*x),
            jax.jvp(f, x, t),
            jax.vmap(jax.grad(f), (0, None, None, None))(rs, *x[1:]),
        )
        if first_order_only:
            return out
        return out + (
            jax.hessian(f, (0, 1))(*x),
            jax.jacrev(jax.grad(f))(*x),
            jax.jacfwd(jax.grad(f, 2), 2)(*x),
            jax.vmap(jax.hessian(f), (0, None, None, None))(rs[:2], *x[1:]),
        )

    return run


def _assert_trees_close(got, want, tol=1e-10):
    for u, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(u), np.asarray(w), rtol=tol, atol=tol)


# Eagerly the primitives run their jnp definitions, the kernels on or off: one eager run.
@pytest.mark.parametrize("native,jitted", [("on", True), ("off", True), ("on", False)])
def test_every_transformation_composes(native, jitted, x64, monkeypatch):
    """Every transformation of a scalar of two backups, against the jnp reference (jitted: one
    program; compiling dominates). Eagerly, where each op compiles on its own, the first order and
    the hessian; the rest of the second order is the jitted run's."""
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "1" if native == "on" else "0")

    jit_mode = _jit_or_eager(jitted)

    p = _problem(3, 19, 3, 2, causal=True, per_state=True, dtype="float64")
    lib = _scalar(lambda v, r, *a: _backup.soft_value(v, r, *a, True), p)
    ref = _scalar(lambda v, r, *a: _jnp_value(v, r, *a, True), p)
    x = (p["reward"], p["discount"], p["v_terminal"], p["prob"])
    t = jax.tree_util.tree_map(lambda a: jnp.cos(jnp.arange(a.size, dtype=a.dtype)).reshape(a.shape), x)
    rs = jnp.stack([x[0], 0.5 * x[0], -x[0]])
    eager = not jitted
    got = jit_mode(_transformations(lib, first_order_only=eager))(x, t, rs)
    want = jax.jit(_transformations(ref, first_order_only=eager))(x, t, rs)
    _assert_trees_close(got, want)
    if eager:
        _assert_trees_close(jit_mode(jax.hessian(lib, (0, 1)))(*x), jax.jit(jax.hessian(ref, (0, 1)))(*x))
    # the first-order program is the kernel's where it is on
    assert _lowered_uses_kernel(jax.grad(lib), *x) == (native == "on" and _kernels.targets() is not None)


def test_transformations_compose_on_columns(x64):
    """The same on [S, G] values (a goal chunk's layout), jitted, the kernels on."""
    p = _problem(4, 13, 3, 2, causal=True, per_state=False, dtype="float64", G=3, terminal_per_column=True)
    lib = _scalar(lambda v, r, *a: _backup.soft_value(v, r, *a, True), p)
    ref = _scalar(lambda v, r, *a: _jnp_value(v, r, *a, True), p)
    x = (p["reward"], p["discount"], p["v_terminal"], p["prob"])
    t = jax.tree_util.tree_map(jnp.ones_like, x)
    rs = jnp.stack([x[0], -x[0]])
    _assert_trees_close(jax.jit(_transformations(lib))(x, t, rs), jax.jit(_transformations(ref))(x, t, rs))
    if _kernels.targets() is not None:
        assert _lowered_uses_kernel(jax.grad(lib), *x)


def test_jvp_and_vjp_primitives_are_each_others_transpose(x64):
    p = _problem(5, 23, 4, 3, causal=True, per_state=False, dtype="float64")
    rest = (p["discount"], p["succ"], p["prob"], p["pmask"], p["terminal"])
    rng = np.random.default_rng(2)
    dv, dr, ct = (jnp.asarray(rng.normal(size=s)) for s in ((23,), (4, 23), (23,)))
    jv = _backup._jvp_p.bind(dv, dr, p["v_next"], p["reward"], *rest, causal=True)
    ct_v, ct_r = _backup._vjp_p.bind(ct, p["v_next"], p["reward"], *rest, causal=True)
    np.testing.assert_allclose(float(ct @ jv), float(ct_v @ dv + jnp.sum(ct_r * dr)), rtol=1e-12)


# The second order's rules (the JVPs of backup_value and backup_vjp, which keep the kernels)
# against the jnp definitions' JVPs: both methods, a per-state discount, B above the planes'
# unrolling, values [S, G], masked actions, dead ends, terminal states; unbatched, on a batch of
# values and rewards sharing the MDP (the batch-last path) and on a batch of rewards alone. Every
# comparison of a case in one program (compiling dominates).
SECOND_ORDER_CASES = [0, 1, 5, 6, 8]


@pytest.mark.parametrize("case", SECOND_ORDER_CASES)
def test_second_order_rules_equal_the_jnp_definitions_jvps(case, x64):
    S, A, B, causal, per_state, G, tcol = CASES[case]
    p = _problem(case, S, A, B, causal=causal, per_state=per_state, dtype="float64", G=G, terminal_per_column=tcol)
    rng = np.random.default_rng(100 + case)
    rest = (p["succ"], p["prob"], p["pmask"], p["terminal"])
    N = 3
    stack = lambda x, k: jnp.stack([x * (1 + 0.5 * i) + k * i for i in range(N)])  # noqa: E731
    ct = jnp.asarray(rng.normal(size=p["v_next"].shape))
    rows = (False,) * 5
    vjp_cases = [  # (primals ct, V', r), their batch flags (then discount, succ, prob, pmask, terminal)
        ((ct, p["v_next"], p["reward"]), ()),
        ((stack(ct, 0.0), stack(p["v_next"], 1.0), stack(p["reward"], 0.3)), (True, True, True) + rows),
        ((ct, p["v_next"], stack(p["reward"], 0.3)), (False, False, True) + rows),
    ]
    value_cases = [  # (V', r, boundary) and their batch flags
        ((p["v_next"], p["reward"], p["v_terminal"]), ()),
        (
            (stack(p["v_next"], 1.0), stack(p["reward"], 0.3), stack(p["v_terminal"], 0.0)),
            (True, True, False, True) + rows[1:],
        ),
    ]
    tangents = [tuple(jnp.asarray(rng.normal(size=x.shape)) for x in xs) for xs, _ in vjp_cases + value_cases]

    def both(tangents):
        got, want = [], []
        for (xs, batch), ts in zip(vjp_cases, tangents):
            kernel = functools.partial(_backup._vjp_p.bind, causal=causal, batch=batch)
            plain = functools.partial(_backup._with_batch(_backup._plain_vjp), causal=causal, batch=batch)
            got.append(jax.jvp(lambda *a: kernel(*a, p["discount"], *rest), xs, ts))
            want.append(jax.jvp(lambda *a: plain(*a, p["discount"], *rest), xs, ts))
        for (xs, batch), ts in zip(value_cases, tangents[len(vjp_cases) :]):
            kernel = functools.partial(_backup._value_p.bind, causal=causal, batch=batch)
            plain = functools.partial(_backup._with_batch(_backup._plain_value), causal=causal, batch=batch)
            got.append(jax.jvp(lambda v, r, vt: kernel(v, r, p["discount"], vt, *rest), xs, ts))
            want.append(jax.jvp(lambda v, r, vt: plain(v, r, p["discount"], vt, *rest), xs, ts))
        return got, want

    got, want = jax.jit(both)(tangents)
    _assert_trees_close(got, want, 1e-12)


@needs_compiler
def test_the_hessian_runs_the_kernels(x64):
    """Forward over reverse of a backup's scalar: the backups, the reverse steps and their
    tangents are the kernels' custom calls, and the Hessian equals the jnp reference's."""
    p = _problem(6, 29, 4, 2, causal=True, per_state=True, dtype="float64")
    lib = _scalar(lambda v, r, *a: _backup.soft_value(v, r, *a, True), p)
    ref = _scalar(lambda v, r, *a: _jnp_value(v, r, *a, True), p)
    x = (p["reward"], p["discount"], p["v_terminal"], p["prob"])
    hessian = lambda f: jax.hessian(lambda r: f(r, *x[1:]))  # noqa: E731
    text = jax.jit(hessian(lib)).lower(x[0]).as_text()
    if _kernels.targets() is not None:
        for kind in ("value", "vjp", "tangent"):
            assert _kernels.TARGETS[kind, "f64"] in text, kind
    _assert_trees_close(jax.jit(hessian(lib))(x[0]), jax.jit(hessian(ref))(x[0]))


@needs_compiler
@pytest.mark.parametrize("method", ["ziebart2008", "causal"])
def test_likelihood_gradient_native_equals_xla(method, x64, monkeypatch):
    """The per-action likelihood (the routing engine's path): the gradient with the kernels equals
    the one XLA computes from the jnp backup, on a padded random MDP with goals."""
    S, A, T = 8, 3, 4
    rng = np.random.default_rng(7)
    small = make_sparse(
        random_dense(
            rng,
            S,
            A,
            num_successors=1 if method == "ziebart2008" else 2,
            masked=True,
            terminal=True,
            deterministic=method == "ziebart2008",
        )
    )
    r = jnp.asarray(rng.normal(size=(S, A)))
    d = mj.sample_demonstrations(
        jax.random.PRNGKey(1), small, mj.soft_value_iteration(small, r, horizon=T).policy, num_trajectories=8
    )
    states = np.asarray(d.states)
    ends = np.minimum(1 + np.arange(8) % T, np.asarray(d.lengths))
    goals = states[np.arange(8), ends]
    lengths = np.array([int(np.argmax(s == g)) for s, g in zip(states, goals)])
    demos = mj.Demonstrations(states, d.actions, lengths, goals=goals)
    mdp = pad_to_per_action(small)
    theta = jnp.asarray(rng.normal(size=mdp.features.shape[-1]))

    def grad_fn():
        return jax.jit(
            jax.value_and_grad(
                lambda th: mj.log_likelihood(mdp, mdp.features @ th, demos, horizon=T, method=method, boundary="goal")
            )
        )

    monkeypatch.setenv("MAXENT_JAX_NATIVE", "1")
    assert "custom_call" in grad_fn().lower(theta).as_text()
    native = grad_fn()(theta)
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "0")
    assert "custom_call" not in grad_fn().lower(theta).as_text()
    xla = grad_fn()(theta)
    np.testing.assert_allclose(float(native[0]), float(xla[0]), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(native[1]), np.asarray(xla[1]), rtol=1e-10, atol=1e-12)


def test_auto_goal_chunks_follow_the_kernels(monkeypatch):
    """``goal_batch_size="auto"`` on CPU: chunks of 8 destinations where the kernels run the
    backups (a per-action sparse MDP), one goal at a time where XLA does (maxent_jax/_goals.py)."""
    from maxent_jax.likelihood import check_likelihood_options

    small = make_sparse(random_dense(np.random.default_rng(0), 8, 3, num_successors=1, deterministic=True))
    big = pad_to_per_action(small)
    options = ("ziebart2008", "goal", 4, 1.0, False, "auto")
    assert check_likelihood_options(*options, small) == 1
    assert check_likelihood_options(*options, big) == (8 if _kernels.compiler() else 1)
    assert check_likelihood_options(*options[:-1], 3, big) == 3  # an explicit size is kept
    monkeypatch.setenv("MAXENT_JAX_NATIVE", "0")
    assert check_likelihood_options(*options, big) == 1


def test_without_a_compiler_the_kernels_are_off_with_one_warning(tmp_path):
    """A fresh process whose compiler does not exist: one RuntimeWarning, no custom call, and the
    gradient XLA computes, equal to this process's (kernels on where a compiler exists)."""
    import os
    import subprocess
    import sys

    script = """
import warnings, numpy as np, jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from maxent_jax import _backup, _kernels
import test_backup as tb
p = tb._problem(0, 23, 4, 1, causal=False, per_state=False, dtype="float64")
f = lambda r: jnp.sum(tb._native(p, False)(p["v_next"], r) ** 2)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    text = jax.jit(jax.grad(f)).lower(p["reward"]).as_text()
    g = jax.jit(jax.grad(f))(p["reward"])
assert _kernels.targets() is None
assert "custom_call" not in text
ours = [str(w.message) for w in caught if "soft-backup kernels" in str(w.message)]
assert len(ours) == 1 and all(issubclass(w.category, RuntimeWarning) for w in caught if str(w.message) in ours), ours
print(ours[0])
np.save(sys.argv[1], np.asarray(g))
"""
    env = dict(
        os.environ,
        CXX=str(tmp_path / "no-such-compiler"),
        MAXENT_JAX_CACHE=str(tmp_path / "cache"),
        PYTHONPATH=os.pathsep.join([os.path.dirname(__file__), os.environ.get("PYTHONPATH", "")]),
    )
    out = tmp_path / "grad.npy"
    run = subprocess.run(
        [sys.executable, "-c", "import sys; " + script, str(out)], env=env, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert "building the native CPU soft-backup kernels failed" in run.stdout
    with jax.enable_x64(True):
        p = _problem(0, 23, 4, 1, causal=False, per_state=False, dtype="float64")
        f = lambda r: jnp.sum(_native(p, False)(p["v_next"], r) ** 2)  # noqa: E731
        np.testing.assert_allclose(np.load(out), np.asarray(jax.jit(jax.grad(f))(p["reward"])), rtol=1e-12, atol=1e-12)
