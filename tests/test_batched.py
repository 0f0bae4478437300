"""The explicit-batch kernels (maxent_jax.batched, maxent_jax/_batching.py) against a loop of
single plain calls, in float64 at 1e-10 (the plain calls are held against enumeration and NumPy
references in test_planning.py, test_visitation.py and test_likelihood.py); and every
transformation (jvp, grad, hessian, vmap) through them against the same transformation of the loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from conftest import make_dense, make_sparse, pad_to_per_action, random_dense

S, A, T, M = 5, 3, 4, 3
TOL = dict(rtol=1e-10, atol=1e-12)


def _mdp(kind, variant, seed=0):
    rng = np.random.default_rng(seed)
    extra = variant == "masked+terminal"
    arrays = random_dense(rng, S, A, num_successors=3, masked=extra, terminal=extra)
    return (make_dense if kind == "dense" else make_sparse)(arrays)


def _rewards(seed=1, num_states=S):
    return jnp.asarray(np.random.default_rng(seed).normal(size=(M, num_states, A)))


def _close(a, b, tol=TOL):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **tol)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _demos(mdp, seed, n=6):
    sv = mj.soft_value_iteration(mdp, jnp.zeros(mdp.num_states), horizon=T)
    return mj.sample_demonstrations(jax.random.PRNGKey(seed), mdp, sv.policy, num_trajectories=n)


CASES = [
    ("dense", "plain", "causal", "fixed"),
    ("dense", "masked+terminal", "ziebart2008", "goal"),
    ("sparse", "plain", "ziebart2008", "fixed"),
    ("sparse", "masked+terminal", "causal", "goal"),
    ("sparse", "masked+terminal", "causal", "shortest_path"),
]


@pytest.mark.parametrize("kind,variant,method,boundary", CASES)
def test_shared_mdp_equals_the_loop(kind, variant, method, boundary, x64):
    """Values, visitation, log-likelihood and its gradient for M rewards and discounts on one MDP."""
    _check_shared_mdp(_mdp(kind, variant), method, boundary)


def _check_shared_mdp(mdp, method, boundary):
    S = mdp.num_states
    R = _rewards(num_states=S)
    g = jnp.array([0.9, 1.0, 0.7])
    opts = dict(horizon=T, method=method, boundary=boundary)
    sv = mj.batched.soft_value_iteration(mdp, R, discount=g, **opts)
    for m in range(M):
        _close([x[m] for x in sv[:4]], mj.soft_value_iteration(mdp, R[m], discount=g[m], **opts)[:4])
    d = mj.batched.state_visitation(mdp, sv.policy)
    dsa = mj.batched.state_action_visitation(mdp, sv.policy, initial=jnp.full(S, 1 / S))
    for m in range(M):
        _close(d[m], mj.state_visitation(mdp, sv.policy[m]))
        _close(dsa[m], mj.state_action_visitation(mdp, sv.policy[m], initial=jnp.full(S, 1 / S)))
    demos = _demos(mdp, 0) if boundary == "fixed" else _goal_demos(mdp)
    ll = mj.batched.log_likelihood(mdp, R, demos, discount=g, **opts)
    grads = jax.grad(lambda r: jnp.sum(mj.batched.log_likelihood(mdp, r, demos, discount=g, **opts)))(R)
    for m in range(M):
        _close(ll[m], mj.log_likelihood(mdp, R[m], demos, discount=g[m], **opts))
        _close(grads[m], jax.grad(lambda r: mj.log_likelihood(mdp, r, demos, discount=g[m], **opts))(R[m]))


@pytest.mark.parametrize("kind,variant,method,boundary", [CASES[2], CASES[3]])
def test_shared_mdp_equals_the_loop_per_action(kind, variant, method, boundary, x64):
    """The same with the backups per action (what MDPs of >= 2^16 state-action pairs run, see
    ``maxent_jax.mdp.PER_ACTION_MIN_ELEMENTS``; the MDP padded to that size with unreachable
    states, ``conftest.pad_to_per_action``): the batch's log-likelihood then scores its shared
    demonstrations from V_{t+1} on [S, M] values (``planning.log_policy_from_next``)."""
    _check_shared_mdp(pad_to_per_action(_mdp(kind, variant)), method, boundary)


def _goal_demos(mdp):
    """Demonstrations that end in a terminal state (for the goal boundaries), sampled from the
    goal-conditioned policy."""
    sv = mj.soft_value_iteration(mdp, jnp.zeros(mdp.num_states), horizon=T, boundary="goal")
    return mj.sample_demonstrations(jax.random.PRNGKey(3), mdp, sv.policy, num_trajectories=6)


@pytest.mark.parametrize("kind", ["dense", "sparse"])
def test_stacked_mdps_equal_the_loop(kind, x64):
    """M MDPs of their own dynamics (sparse: one block-diagonal MDP), with their own
    demonstrations; values, visitation, log-likelihood and the gradient w.r.t. the rewards and
    the MDPs' probabilities."""
    mdps = [_mdp(kind, "masked+terminal", seed=s) for s in range(M)]
    mdp = _stack(mdps)
    R = _rewards()
    opts = dict(horizon=T, method="causal", boundary="fixed")
    sv = mj.batched.soft_value_iteration(mdp, R, stacked=True, **opts)
    d = mj.batched.state_visitation(mdp, sv.policy, stacked=True)
    demos = [_demos(m, 10 + i) for i, m in enumerate(mdps)]
    ll = mj.batched.log_likelihood(mdp, R, _stack(demos), stacked=True, **opts)
    for m in range(M):
        ref = mj.soft_value_iteration(mdps[m], R[m], **opts)
        _close([x[m] for x in sv[:4]], ref[:4])
        _close(d[m], mj.state_visitation(mdps[m], ref.policy))
        _close(ll[m], mj.log_likelihood(mdps[m], R[m], demos[m], **opts))
    leaf = "probabilities" if kind == "sparse" else "transitions"

    def total(p, r):
        return jnp.sum(mj.batched.log_likelihood(mdp.replace(**{leaf: p}), r, _stack(demos), stacked=True, **opts))

    g_p, g_r = jax.grad(total, argnums=(0, 1))(getattr(mdp, leaf), R)
    for m in range(M):

        def one(p, r):
            return mj.log_likelihood(mdps[m].replace(**{leaf: p}), r, demos[m], **opts)

        ref_p, ref_r = jax.grad(one, argnums=(0, 1))(getattr(mdps[m], leaf), R[m])
        _close(g_r[m], ref_r)
        _close(g_p[m], ref_p)


def test_fallbacks_equal_the_loop(x64):
    """Options without a batch kernel (infinite horizon, receding, per-trajectory goals) run the
    plain function vectorised: equal to the loop."""
    mdp = _mdp("sparse", "plain")
    R = _rewards()
    sv = mj.batched.soft_value_iteration(mdp, R, horizon=None, discount=0.9, tol=1e-12)
    for m in range(M):
        _close([x[m] for x in sv[:4]], mj.soft_value_iteration(mdp, R[m], horizon=None, discount=0.9, tol=1e-12)[:4])
    demos = _demos(mdp, 1)
    # each trajectory cut at its first visit of its last state, which becomes its goal
    paths = []
    for s, a, n in zip(np.asarray(demos.states), np.asarray(demos.actions), np.asarray(demos.lengths)):
        cut = int(np.argmax(s[: n + 1] == s[n]))
        if cut > 0:
            paths.append((s[: cut + 1], a[:cut], s[n]))
    goals = mj.Demonstrations([p[0] for p in paths], [p[1] for p in paths], goals=[p[2] for p in paths])
    for d, opts in (
        (goals, dict(horizon=2, boundary="shortest_path", receding=True)),
        (goals, dict(horizon=T, boundary="goal")),
    ):
        ll = mj.batched.log_likelihood(mdp, R, d, **opts)
        for m in range(M):
            _close(ll[m], mj.log_likelihood(mdp, R[m], d, **opts))


@pytest.mark.parametrize("kind", ["dense", "sparse"])
def test_transformations_compose(kind, x64):
    """jvp, hessian and vmap of the batched log-likelihood equal those of the loop of plain calls;
    jit and no-jit agree."""
    mdp = _mdp(kind, "plain")
    demos = _demos(mdp, 2)
    R = _rewards()
    opts = dict(horizon=T)

    def batched(r):
        return jnp.sum(mj.batched.log_likelihood(mdp, r, demos, **opts))

    def loop(r):
        return sum(mj.log_likelihood(mdp, r[m], demos, **opts) for m in range(M))

    t = jnp.asarray(np.random.default_rng(5).normal(size=R.shape))
    _close(jax.jvp(batched, (R,), (t,)), jax.jvp(loop, (R,), (t,)))
    # the Hessian in one direction (an [M·S·A]^2 matrix is not needed to show it composes)
    hvp = lambda f: jax.jvp(jax.grad(f), (R,), (t,))[1]  # noqa: E731
    _close(hvp(batched), hvp(loop))
    scales = jnp.array([1.0, 0.5])
    outer = jax.vmap(lambda c: batched(c * R))(scales)
    _close(outer, jnp.stack([loop(c * R) for c in scales]))
    with jax.disable_jit():
        _close(batched(R), loop(R))


def test_bad_input_is_named():
    mdp = _mdp("sparse", "plain")
    with pytest.raises(ValueError, match=r"rewards must have shape \[M, S\] or \[M, S, A\]"):
        mj.batched.soft_value_iteration(mdp, jnp.zeros(S), horizon=T)
    with pytest.raises(ValueError, match=r"discount must be a scalar or \[M\]"):
        mj.batched.soft_value_iteration(mdp, jnp.zeros((M, S)), horizon=T, discount=jnp.ones(M + 1))
    with pytest.raises(ValueError, match="rewards has a non-finite value .* at batch element 1, state 2"):
        mj.batched.soft_value_iteration(mdp, jnp.zeros((M, S)).at[1, 2].set(jnp.nan), horizon=T)
    with pytest.raises(ValueError, match="every leaf of mdp needs the leading batch axis"):
        mj.batched.soft_value_iteration(mdp, jnp.zeros((M, S)), horizon=T, stacked=True)
    with pytest.raises(ValueError, match="policies must have shape"):
        mj.batched.state_visitation(mdp, jnp.zeros((T, S, A)))


def test_restarts_and_sweeps_take_the_batched_loop_and_equal_separate_fits(monkeypatch, x64):
    """fit(restarts=) and a single-MDP sweep run on the explicit-batch kernels (the batched loop's
    objective is traced), and give what separate fits give (1e-10)."""
    from maxent_jax import _batched_fit
    from maxent_jax.sweep import _compiled, sweep

    traced = []
    real = _batched_fit.objective
    monkeypatch.setattr(_batched_fit, "objective", lambda *a, **k: traced.append(1) or real(*a, **k))
    # the batched loop is traced when fit's restart programs and sweep's chunk are built: drop
    # just those from the caches (jax.clear_caches() would make this worker's later tests
    # recompile everything)
    mj.train._run_restarts.clear_cache()
    mj.train._final_losses.clear_cache()
    _compiled.cache_clear()
    mdp = _mdp("sparse", "plain")
    demos = _demos(mdp, 4)
    res = mj.fit(mdp, demos, horizon=T, steps=5, restarts=3, key=jax.random.PRNGKey(1))
    assert traced, "fit(restarts=) did not run the batched loop"
    for k in range(3):
        one = mj.fit(mdp, demos, horizon=T, steps=5, params=res.restarts.starts[k])
        _close(res.restarts.params[k], one.params)
        _close(res.restarts.history.loss[k], one.history.loss)
    traced.clear()
    out = sweep(mdp, demos, horizon=T, learning_rate=[0.05, 0.1], temperature=[1.0, 2.0], steps=4)
    assert traced, "sweep did not run the batched loop"
    models = {}  # one model (a static argument of fit's compiled loop) per temperature: a
    # fresh closure per row would compile the same loop again for each learning rate
    for b, row in enumerate(out.rows):
        model = models.setdefault(
            row["temperature"],
            mj.RewardModel(
                mj.linear_reward().init, lambda p, f, t=row["temperature"]: mj.linear_reward().apply(p, f) / t
            ),
        )
        one = mj.fit(
            mdp,
            demos,
            horizon=T,
            steps=4,
            learning_rate=row["learning_rate"],
            reward_model=model,
            params=mj.linear_reward().init(jax.random.PRNGKey(row["seed"]), mdp.features),
        )
        _close(out.params[b], one.params)
