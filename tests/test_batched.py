"""The batched fast paths (maxent_jax/_batching.py) against a loop of single calls.

``jax.vmap`` over rewards / discounts / start distributions / demonstrations with one shared MDP
runs the batch-innermost kernels; the tests check that they equal the loop of plain single calls
(which tests/test_planning.py, test_visitation.py and
test_likelihood.py hold against enumeration and NumPy references.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from maxent_jax import _batching, likelihood, planning, visitation
from conftest import make_dense, make_sparse, random_dense

S, A, T, M = 5, 3, 4, 4
TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture
def calls(monkeypatch):
    """Counts the calls of each batched kernel (so a test can tell which path ran); the jit
    caches are cleared so that the kernels are traced again."""
    jax.clear_caches()
    seen = []
    for mod, name in ((planning, "_soft_finite_batched"), (visitation, "_forward_batched"),
                      (likelihood, "_finite_log_probs_batched")):
        fn = getattr(mod, name)

        def wrapped(*a, _fn=fn, _name=name, **k):
            seen.append(_name)
            return _fn(*a, **k)

        monkeypatch.setattr(mod, name, wrapped)
    return seen


CASES = [("dense", "plain", "causal"), ("dense", "masked+terminal", "ziebart2008"),
         ("sparse", "plain", "ziebart2008"), ("sparse", "masked+terminal", "causal")]


def _mdp(kind, variant, seed=0):
    rng = np.random.default_rng(seed)
    extra = variant == "masked+terminal"
    arrays = random_dense(rng, S, A, num_successors=3, masked=extra, terminal=extra)
    return (make_dense if kind == "dense" else make_sparse)(arrays)


def _rewards(seed=1, dtype=None):
    return jnp.asarray(np.random.default_rng(seed).normal(size=(M, S, A)), dtype)


def _close(a, b, tol=TOL):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **tol)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _loop(f, *batched):
    outs = [f(*(x[i] for x in batched)) for i in range(batched[0].shape[0])]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *outs)


@pytest.mark.parametrize("kind,variant,method", CASES)
def test_values_and_visitation_equal_the_loop(kind, variant, method):
    mdp = _mdp(kind, variant)
    R = _rewards()

    boundary = "goal" if variant == "masked+terminal" else "fixed"

    def run(r):
        sv = mj.soft_value_iteration(mdp, r, horizon=T, method=method, discount=0.9, boundary=boundary)
        return sv, mj.state_visitation(mdp, sv.policy), mj.state_action_visitation(mdp, sv.policy)

    got = jax.vmap(run)(R)
    _close(got, _loop(run, R))
    assert np.all(np.isfinite(np.asarray(got[0].log_policy)))


@pytest.mark.parametrize("kind,variant,method,demos_batched",
                         [c + (b,) for c, b in zip(CASES, (False, True, False, True))])
def test_log_likelihood_and_gradients_equal_the_loop(kind, variant, method, demos_batched):
    mdp = _mdp(kind, variant, seed=2)
    R = _rewards(3)
    policy = mj.soft_value_iteration(mdp, R[0], horizon=T).policy
    keys = jax.random.split(jax.random.PRNGKey(0), M)
    demo_list = [mj.sample_demonstrations(k, mdp, policy, num_trajectories=6) for k in keys]
    demos = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *demo_list) if demos_batched else demo_list[0]

    def ll(r, d):
        return mj.log_likelihood(mdp, r, d, horizon=T, method=method, boundary="fixed")

    axes = (0, 0 if demos_batched else None)
    loop_d = [demo_list[i] if demos_batched else demo_list[0] for i in range(M)]
    want_ll = jnp.stack([ll(R[i], loop_d[i]) for i in range(M)])
    want_g = jnp.stack([jax.grad(ll)(R[i], loop_d[i]) for i in range(M)])
    _close(jax.vmap(ll, in_axes=axes)(R, demos), want_ll)
    _close(jax.vmap(jax.grad(ll), in_axes=axes)(R, demos), want_g)
    # grad outside the vmap: d/dR of the mean is each element's gradient / M.
    g_mean = jax.grad(lambda R_: jnp.mean(jax.vmap(ll, in_axes=axes)(R_, demos)))(R)
    _close(g_mean, want_g / M)
    assert np.all(np.isfinite(np.asarray(want_g)))


def test_any_subset_batched():
    """Only the discount, only the start distribution, or reward + discount batched."""
    mdp = _mdp("sparse", "masked+terminal", seed=4)
    r = _rewards(5)[0]
    gammas = jnp.asarray([0.5, 0.8, 0.9, 1.0])
    f = lambda g: mj.soft_value_iteration(mdp, r, horizon=T, discount=g)  # noqa: E731
    _close(jax.vmap(f)(gammas), _loop(f, gammas))
    d0s = jnp.asarray(np.random.default_rng(6).dirichlet(np.ones(S), size=M))
    pol = f(0.9).policy
    h = lambda d0: mj.state_visitation(mdp, pol, initial=d0)  # noqa: E731
    _close(jax.vmap(h)(d0s), _loop(h, d0s))
    R = _rewards(7)
    k = lambda rr, g: mj.soft_value_iteration(mdp, rr, horizon=T, discount=g).v  # noqa: E731
    _close(jax.vmap(k)(R, gammas), _loop(k, R, gammas))
    # d/dγ under vmap, through the fast path.
    dk = jax.grad(lambda g, rr: jnp.sum(mj.state_visitation(mdp, mj.soft_value_iteration(
        mdp, rr, horizon=T, discount=g).policy)[-1] * jnp.arange(S)))
    _close(jax.vmap(dk)(gammas, R), _loop(dk, gammas, R))


def test_jit_nojit_nested_and_chunked(jit_mode, monkeypatch):
    mdp = _mdp("sparse", "plain", seed=8)
    R = _rewards(9)
    f = lambda r: mj.state_visitation(mdp, mj.soft_value_iteration(mdp, r, horizon=T).policy)  # noqa: E731
    want = _loop(f, R)
    _close(jit_mode(jax.vmap(f))(R), want)
    if jit_mode is not jax.jit:  # (eager scans are slow: the rest only jitted)
        return
    _close(jax.jit(jax.vmap(jax.vmap(f)))(R.reshape(2, 2, S, A)), want.reshape(2, 2, T + 1, S))
    # Chunks of 2 (a lax.map over chunks) instead of one batch of 4, values and gradients.
    monkeypatch.setattr(_batching, "CHUNK_ELEMENTS", 2 * T * S * A)
    assert _batching.chunk_size(T * S * A, M) == 2
    _close(jax.jit(jax.vmap(f))(R), want)
    g = jax.grad(lambda r: f(r)[-1] @ jnp.arange(float(S)))
    _close(jax.jit(jax.vmap(g))(R), _loop(g, R))


def test_float64(x64):
    mdp = _mdp("dense", "masked+terminal", seed=10)
    R = _rewards(11, jnp.float64)
    policy = mj.soft_value_iteration(mdp, R[0], horizon=T).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(1), mdp, policy, num_trajectories=5)
    ll = lambda r: mj.log_likelihood(mdp, r, demos, horizon=T)  # noqa: E731
    got = jax.vmap(jax.grad(ll))(R)
    assert got.dtype == jnp.float64
    _close(got, _loop(jax.grad(ll), R), dict(rtol=1e-12, atol=1e-12))
    sv = jax.vmap(lambda r: mj.soft_value_iteration(mdp, r, horizon=T))(R)
    _close(sv, _loop(lambda r: mj.soft_value_iteration(mdp, r, horizon=T), R), dict(rtol=1e-12, atol=1e-12))
    # Stacked sparse MDPs (the block-diagonal kernels) in float64 as well.
    mdps = [_mdp("sparse", "masked+terminal", seed=s) for s in range(M)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *mdps)
    run = lambda m, r: mj.state_visitation(m, mj.soft_value_iteration(m, r, horizon=T).policy)  # noqa: E731
    got = jax.vmap(run)(stacked, R)
    assert got.dtype == jnp.float64
    _close(got, jnp.stack([run(mdps[i], R[i]) for i in range(M)]), dict(rtol=1e-12, atol=1e-12))


def test_stacked_mdps_and_mdp_gradients():
    """Stacked MDPs equal the loop; a gradient w.r.t. the shared MDP's
    probabilities under vmap is per element (the plain pullback), not the batch's sum."""
    mdps = [_mdp("sparse", "masked+terminal", seed=s) for s in range(M)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *mdps)
    R = _rewards(12)
    f = lambda m, r: mj.soft_value_iteration(m, r, horizon=T).v  # noqa: E731
    _close(jax.vmap(f)(stacked, R), jnp.stack([f(mdps[i], R[i]) for i in range(M)]))
    mdp = mdps[0]
    g = jax.grad(lambda p, r: jnp.sum(f(mdp.replace(probabilities=p), r)[0] ** 2))
    got = jax.vmap(g, in_axes=(None, 0))(mdp.probabilities, R)
    _close(got, jnp.stack([g(mdp.probabilities, R[i]) for i in range(M)]))


@pytest.mark.parametrize("method", ["causal", "ziebart2008"])
def test_stacked_sparse_mdps_run_block_diagonal_and_equal_the_loop(method, monkeypatch):
    """Stacked sparse dynamics run as one block-diagonal MDP (backward and forward kernels):
    every output, the state-action visitation, per-element discounts, masked actions, terminal
    states, dead ends and gradients equal the loop; only the probabilities stacked (shared
    successors) takes the same path, a batch of goals (only ``terminal`` batched) does not."""
    built = []
    real = _batching.block_diagonal
    monkeypatch.setattr(_batching, "block_diagonal", lambda *a: built.append(a[2]) or real(*a))
    jax.clear_caches()
    mdps = [_mdp("sparse", "masked+terminal", seed=s) for s in range(M - 1)] + [_dead_end_mdp("sparse", 30)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *mdps)
    R = _rewards(31)
    gammas = jnp.asarray([0.5, 0.8, 0.9, 1.0])

    def run(m, r, g):
        sv = mj.soft_value_iteration(m, r, horizon=T, method=method, discount=g)
        return sv, mj.state_visitation(m, sv.policy), mj.state_action_visitation(m, sv.policy)

    want = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[run(mdps[i], R[i], gammas[i]) for i in range(M)])
    for mode in (lambda f: f, jax.jit):
        built.clear()
        jax.clear_caches()
        _close(mode(jax.vmap(run))(stacked, R, gammas), want)
        assert built == [M, M]  # soft_value_iteration and the (cached) visitation kernel
    # A gradient through both kernels (the pullback is the plain kernel's, vectorised).
    h = lambda m, r: jnp.sum(mj.state_visitation(m, mj.soft_value_iteration(  # noqa: E731
        m, r, horizon=T, method=method).policy) * jnp.arange(S))
    _close(jax.vmap(jax.grad(h, argnums=1))(stacked, R),
           jnp.stack([jax.grad(h, argnums=1)(mdps[i], R[i]) for i in range(M)]))
    # The log-likelihood (demonstrations stacked or shared) and its gradients w.r.t. the reward and
    # the stacked probabilities: block-diagonal forward and reverse passes, no vectorised kernel.
    keys = jax.random.split(jax.random.PRNGKey(5), M)
    demo_list = [mj.sample_demonstrations(k, m, mj.soft_value_iteration(m, R[0], horizon=T).policy,
                                          num_trajectories=6) for k, m in zip(keys[:-1], mdps[:-1])]
    demo_list.append(_demos_around_dead_end(mdps[-1], R[0], keys[-1]))
    demos = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *demo_list)
    ll = lambda p, r, d, m: mj.log_likelihood(m.replace(probabilities=p), r, d, horizon=T,  # noqa: E731
                                              method=method)
    dll = jax.grad(ll, argnums=(0, 1))
    vectorised = []
    real_vectorised = _batching._vectorised
    monkeypatch.setattr(_batching, "_vectorised", lambda *a: vectorised.append(1) or real_vectorised(*a))
    jax.clear_caches()
    # Shared demonstrations need one support: MDP 0 with its probabilities perturbed per element.
    p0 = mdps[0].probabilities
    noise = jnp.asarray(np.random.default_rng(32).uniform(0.5, 1.5, size=(M,) + p0.shape))
    p_k = p0 * noise / jnp.sum(p0 * noise, -1, keepdims=True)
    p_k = jnp.where(jnp.sum(p0, -1, keepdims=True) > 0, p_k, 0.0)
    same = [mdps[0].replace(probabilities=p_k[i]) for i in range(M)]
    for elems, ds, d_arg, d_axis in ((mdps, demo_list, demos, 0), (same, [demo_list[0]] * M, demo_list[0], None)):
        st = _stack(elems)
        axes = (0, 0, d_axis, 0)
        _close(jax.vmap(ll, in_axes=axes)(st.probabilities, R, d_arg, st),
               jnp.stack([ll(elems[i].probabilities, R[i], ds[i], elems[i]) for i in range(M)]))
        _close(jax.vmap(dll, in_axes=axes)(st.probabilities, R, d_arg, st),
               _stack([dll(elems[i].probabilities, R[i], ds[i], elems[i]) for i in range(M)]))
    assert not vectorised
    # Only the probabilities batched: block-diagonal as well.
    probs = jnp.stack([m.probabilities for m in mdps[:2]] * 2)
    f = lambda p, r: run(mdps[0].replace(probabilities=p), r, 0.9)  # noqa: E731
    built.clear()
    jax.clear_caches()
    _close(jax.vmap(f)(probs, R), _loop(f, probs, R))
    assert built
    # Goals batched (shared dynamics): vectorised, no block-diagonal copy.
    built.clear()
    jax.clear_caches()
    goal = lambda g: mj.state_visitation(  # noqa: E731
        mdps[0], mj.soft_value_iteration(mdps[0], R[0], horizon=T, goal=g, boundary="goal").policy, goal=g)
    goals = jnp.arange(M)
    _close(jax.vmap(goal)(goals), _loop(goal, goals))
    assert not built


def test_fit_under_vmap_equals_the_loop():
    mdp = _mdp("sparse", "plain", seed=13)
    policy = mj.soft_value_iteration(mdp, mdp.features @ jnp.ones(mdp.num_features), horizon=T).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(2), mdp, policy, num_trajectories=8)
    lrs = jnp.asarray([0.05, 0.1, 0.2, 0.4])
    f = lambda lr: mj.fit(mdp, demos, horizon=T, learning_rate=lr, steps=5).params  # noqa: E731
    _close(jax.vmap(f)(lrs), _loop(f, lrs))


def test_fast_paths_are_taken(calls):
    """vmap with one shared MDP runs the batched kernels (fit's too); stacked MDPs do not."""
    mdp = _mdp("sparse", "plain", seed=14)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(3), mdp, jnp.full((T, S, A), 1.0 / A),
                                     num_trajectories=4)
    jax.vmap(lambda lr: mj.fit(mdp, demos, horizon=T, learning_rate=lr, steps=1).params)(jnp.ones(2))
    assert {"_soft_finite_batched", "_forward_batched", "_finite_log_probs_batched"} <= set(calls)
    calls.clear()
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), mdp, mdp)
    jax.vmap(lambda m, r: mj.soft_value_iteration(m, r, horizon=T).v)(stacked, _rewards()[:2])
    assert not calls


# --------------------------------------------------------------------------------------------
# Issue 10's options under vmap: goals, shortest-path boundary, RHIP, dead ends, checkpointed
# segment scans.


def _dead_end_mdp(kind, seed):
    """A masked MDP with terminal states whose state 1 is a dead end (no action, not terminal)."""
    arrays = random_dense(np.random.default_rng(seed), S, A, num_successors=3, masked=True, terminal=True)
    arrays["terminal"][1] = False
    arrays["action_mask"][1] = False
    arrays["transitions"][1] = 0.0
    return (make_dense if kind == "dense" else make_sparse)(arrays)


def _demos_around_dead_end(mdp, r, key):
    """Demonstrations on ``mdp`` sampled with its dead end made terminal, so that paths that
    reach it stop there (no step is taken from the dead end)."""
    sampler = mdp.replace(terminal=mdp.terminal_mask | (jnp.arange(S) == 1))
    policy = mj.soft_value_iteration(sampler, r, horizon=T).policy
    return mj.sample_demonstrations(key, sampler, policy, num_trajectories=6)


@pytest.mark.parametrize("kind,boundary,every", [("dense", "shortest_path", None), ("sparse", "goal", 1),
                                                 ("sparse", "shortest_path", 3), ("dense", "fixed", "auto")])
def test_boundaries_dead_ends_and_segments_equal_the_loop(kind, boundary, every, calls):
    """A batched reward gives a batched boundary v_T (shortest_path: computed from each reward)
    and still takes the fast path; the log-likelihood's segment scan (checkpoint_every) too."""
    mdp = _dead_end_mdp(kind, 15)
    assert bool(mdp.planes().dead_end[1])
    R = -jnp.abs(_rewards(16))  # no positive cycles for the shortest-path boundary
    demos = _demos_around_dead_end(mdp, R[0], jax.random.PRNGKey(4))

    def run(r):
        sv = mj.soft_value_iteration(mdp, r, horizon=T, boundary=boundary, discount=0.9)
        return sv.v, sv.log_policy, mj.state_visitation(mdp, sv.policy)

    def ll(r):
        return mj.log_likelihood(mdp, r, demos, horizon=T, boundary=boundary, discount=0.9,
                                 checkpoint_every=every)

    _close(jax.vmap(run)(R), _loop(run, R))
    _close(jax.vmap(ll)(R), _loop(ll, R))
    _close(jax.vmap(jax.grad(ll))(R), _loop(jax.grad(ll), R))
    assert {"_soft_finite_batched", "_forward_batched", "_finite_log_probs_batched"} <= set(calls)


def test_goals_and_receding_under_vmap_equal_the_loop(calls):
    """A batched goal changes mdp.terminal (a batched MDP leaf): the plain kernel, vectorised.
    Per-trajectory goals and RHIP under a vmap over rewards equal the loop too."""
    mdp = _dead_end_mdp("sparse", 17)
    R = -jnp.abs(_rewards(18))
    goals = jnp.asarray([0, 2, 3, 4])
    f = lambda g, r: mj.soft_value_iteration(mdp, r, horizon=T, goal=g, boundary="goal")  # noqa: E731
    _close(jax.vmap(f)(goals, R), _loop(f, goals, R))
    v = lambda g: mj.state_visitation(mdp, f(g, R[0]).policy, goal=g)  # noqa: E731
    _close(jax.vmap(v)(goals), _loop(v, goals))
    assert "_soft_finite_batched" not in calls and "_forward_batched" not in calls
    d = _demos_around_dead_end(mdp, R[0], jax.random.PRNGKey(5))
    # Each trajectory is cut at its last first visit of a state, which is its goal.
    st, lengths, goals = np.asarray(d.states), [], []
    for i, n in enumerate(np.asarray(d.lengths)):
        L = max([t for t in range(1, n + 1) if st[i, t] not in st[i, :t]], default=0)
        lengths.append(L)
        goals.append(st[i, L])
    keep = np.asarray(lengths) > 0
    demos = d.replace(states=d.states[keep], actions=d.actions[keep],
                      lengths=jnp.asarray(lengths, jnp.int32)[keep], goals=np.asarray(goals)[keep])
    assert demos.num_trajectories >= 3
    for opts in (dict(boundary="shortest_path"), dict(boundary="shortest_path", receding=True),
                 dict(boundary="fixed", receding=True, checkpoint_every=1)):
        ll = lambda r: mj.log_likelihood(mdp, r, demos, horizon=T, **opts)  # noqa: E731
        _close(jax.vmap(ll)(R), _loop(ll, R))
        _close(jax.vmap(jax.grad(ll))(R), _loop(jax.grad(ll), R))
