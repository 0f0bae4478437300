"""fit: recovery of a known reward, optimizers and reward models, compile-once, vmap, resume."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import maxent_jax as mj
from maxent_jax.demo import default_features
from maxent_jax.envs.gridworld import gridworld
import reference as ref
from conftest import random_dense


@pytest.fixture(scope="module")
def grid_problem():
    mdp = gridworld(6, slip=0.1, features=default_features(6))
    theta = jnp.asarray([2.0, -1.5, 0.5, 0.3])
    r = mdp.features @ theta
    T = 15
    pol = mj.soft_value_iteration(mdp, r, horizon=T).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, num_trajectories=300)
    return mdp, theta, r, T, demos


@pytest.mark.slow
def test_recovers_true_reward_log_likelihood_and_value(grid_problem):
    mdp, theta, r, T, demos = grid_problem
    res = mj.fit(mdp, demos, horizon=T, steps=300, learning_rate=0.1)
    ll_true = mj.log_likelihood(mdp, r, demos, horizon=T)
    ll_fit = mj.log_likelihood(mdp, res.reward, demos, horizon=T)
    assert abs(float(ll_fit - ll_true)) <= 0.01 * abs(float(ll_true))
    assert float(ll_fit) >= float(ll_true) - 1e-3  # the MLE is at least as likely as the truth
    evd = mj.expected_value_difference(mdp, r, res.reward, horizon=T)
    v_star = mj.policy_evaluation(mdp, mj.value_iteration(mdp, r, horizon=T).policy, r)
    assert 0 <= float(evd) <= 0.01 * abs(float(v_star))
    assert float(res.history.loss[-1]) < float(res.history.loss[0])
    assert float(res.history.feature_gap[-1]) < 0.2 * float(res.history.feature_gap[0])
    assert res.history.loss.shape == (300,)


def test_feature_matching_gradient_equals_likelihood_gradient_on_deterministic_mdp(x64):
    rng = np.random.default_rng(0)
    mdp = mj.TabularMDP(**random_dense(rng, 8, 3, deterministic=True))
    T = 5
    pol = mj.soft_value_iteration(mdp, mdp.features @ rng.normal(size=3), horizon=T).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(1), mdp, pol, num_trajectories=50)
    a = mj.fit(mdp, demos, horizon=T, steps=20, optimizer=optax.sgd(0.1))
    b = mj.fit(mdp, demos, horizon=T, steps=20, optimizer=optax.sgd(0.1), gradient="feature_matching")
    np.testing.assert_allclose(a.params, b.params, atol=1e-10)
    np.testing.assert_allclose(a.history.grad_norm, b.history.grad_norm, atol=1e-10)


def test_compiled_once_not_retraced_per_step(tiny_problem):
    mdp, T, demos = tiny_problem  # tracing counts do not depend on the size
    traces = []

    def reward_fn(params, features):
        traces.append(1)  # Python side effect: runs only when traced
        return features @ params

    p0 = jnp.zeros(4)
    # The first call also traces reward_fn once for fit's eager shape check (jax.eval_shape,
    # cached from then on); count the calls after it.
    mj.fit(mdp, demos, horizon=T, reward_model=reward_fn, params=p0, steps=3)
    traces.clear()
    mj.fit(mdp, demos, horizon=T, reward_model=reward_fn, params=p0, steps=5)
    n_short = len(traces)
    mj.fit(mdp, demos, horizon=T, reward_model=reward_fn, params=p0, steps=40)
    n_long = len(traces) - n_short
    assert n_short == n_long <= 4  # independent of the number of steps
    traces.clear()
    res = mj.fit(mdp, demos, horizon=T, reward_model=reward_fn, params=p0, steps=40, progress=True)
    assert len(traces) <= 4 and res.history.loss.shape == (40,)  # chunks share one compilation


def test_l2_and_mlp_reward_and_optimizer(grid_problem):
    mdp, _, r, T, demos = grid_problem
    free = mj.fit(mdp, demos, horizon=T, steps=50, learning_rate=0.1)
    reg = mj.fit(mdp, demos, horizon=T, steps=50, learning_rate=0.1, l2=5.0)
    assert float(jnp.linalg.norm(reg.params)) < float(jnp.linalg.norm(free.params))
    mlp = mj.fit(
        mdp,
        demos,
        horizon=T,
        steps=60,
        reward_model=mj.mlp_reward((16,)),
        optimizer=optax.adam(0.02),
        key=jax.random.PRNGKey(3),
    )
    assert mlp.reward.shape == (mdp.num_states,)
    assert float(mlp.history.loss[-1]) < float(mlp.history.loss[0])
    assert np.all(np.isfinite(mlp.history.grad_norm))


@pytest.fixture(scope="module")
def tiny64():
    """A 3 x 3 gridworld in float64, for the tests that compare two execution paths of one fit
    (vmap vs loop, resumed vs not, restarts vs separate fits): they differ only in reduction
    order, ~1e-16 relative per step in float64 whatever the CPU, and are compared at 1e-10; the
    size proves nothing there."""
    with jax.enable_x64(True):
        mdp = gridworld(3, slip=0.1, features=default_features(3))
        r = mdp.features @ jnp.asarray([2.0, -1.5, 0.5, 0.3])
        pol = mj.soft_value_iteration(mdp, r, horizon=4).policy
        demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, num_trajectories=20)
        assert mdp.transitions.dtype == jnp.float64
    return mdp, 4, demos


def test_vmap_over_learning_rates_and_seeds_equals_loop(x64, tiny64):
    mdp, T, demos = tiny64
    lrs = jnp.array([0.01, 0.05, 0.2])
    batched = jax.vmap(lambda lr: mj.fit(mdp, demos, horizon=T, steps=10, learning_rate=lr).params)(lrs)
    looped = jnp.stack([mj.fit(mdp, demos, horizon=T, steps=10, learning_rate=lr).params for lr in lrs])
    np.testing.assert_allclose(batched, looped, rtol=1e-10, atol=1e-12)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    model = mj.mlp_reward((8,))
    # The likelihood ignores constant reward shifts, so the output bias's gradient is round-off
    # noise that Adam normalises into full steps: compare rewards up to a constant.
    centred = lambda r: r - r.mean(-1, keepdims=True)  # noqa: E731
    batched = jax.vmap(lambda k: mj.fit(mdp, demos, horizon=T, steps=5, reward_model=model, key=k).reward)(keys)
    looped = jnp.stack([mj.fit(mdp, demos, horizon=T, steps=5, reward_model=model, key=k).reward for k in keys])
    np.testing.assert_allclose(centred(batched), centred(looped), rtol=1e-10, atol=1e-10)
    assert not np.allclose(centred(looped[0]), centred(looped[1]), atol=1e-3)  # the seeds matter


def test_vmap_fit_over_a_batch_of_mdps(x64):
    rng = np.random.default_rng(5)
    mdps = [mj.TabularMDP(**random_dense(rng, 6, 2, num_successors=2)) for _ in range(3)]
    T = 4
    demos = [
        mj.sample_demonstrations(
            jax.random.PRNGKey(i),
            m,
            mj.soft_value_iteration(m, m.features @ jnp.ones(3), horizon=T).policy,
            num_trajectories=20,
        )
        for i, m in enumerate(mdps)
    ]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    run = lambda m, d: mj.fit(m, d, horizon=T, steps=10).params  # noqa: E731
    batched = jax.vmap(run)(stack(mdps), stack(demos))
    looped = jnp.stack([run(m, d) for m, d in zip(mdps, demos)])
    assert batched.dtype == jnp.float64
    np.testing.assert_allclose(batched, looped, rtol=1e-10, atol=1e-12)


def test_resume_equals_uninterrupted(x64, tiny64):
    mdp, T, demos = tiny64
    full = mj.fit(mdp, demos, horizon=T, steps=30, learning_rate=0.1)
    half = mj.fit(mdp, demos, horizon=T, steps=15, learning_rate=0.1)
    rest = mj.fit(mdp, demos, horizon=T, steps=15, learning_rate=0.1, params=half.params, opt_state=half.opt_state)
    np.testing.assert_allclose(rest.params, full.params, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(rest.history.loss, full.history.loss[15:], rtol=1e-10)


def test_fit_rejects_bad_options(grid_problem):
    mdp, _, _, T, demos = grid_problem
    with pytest.raises(ValueError, match="gradient must be one of"):
        mj.fit(mdp, demos, horizon=T, gradient="newton")
    with pytest.raises(ValueError, match="needs initial params"):
        mj.fit(mdp, demos, horizon=T, reward_model=lambda p, f: f @ p)
    with pytest.raises(ValueError, match="more than the horizon"):
        mj.fit(mdp, demos, horizon=T - 5)
    with pytest.raises(ValueError, match="l2 must be"):
        mj.fit(mdp, demos, horizon=T, l2=-1.0)


# ----------------------------------------------------------------------------------------------
# Discounted feature matching and imitation's MCE IRL.


@pytest.fixture(scope="module")
def mce_problem():
    """A stochastic 6-state MDP with state features, horizon 4, full-length demonstrations."""
    rng = np.random.default_rng(7)
    arrays = random_dense(rng, 6, 3, num_successors=3)
    T, gamma = 4, 0.9
    theta = np.array([1.0, -0.5, 0.3])
    with jax.enable_x64(True):
        mdp = mj.TabularMDP(**arrays)
        pol = mj.soft_value_iteration(mdp, mdp.features @ theta, horizon=T, discount=gamma).policy
        demos = mj.sample_demonstrations(jax.random.PRNGKey(3), mdp, pol, num_trajectories=40)
    return arrays, T, gamma, demos


def _imitation_grad(arrays, T, gamma, theta, demo_om, initial=None):
    """imitation's MCEIRL update direction: F^T (Dcum(θ) - D_demo), Dcum over T + 1 rows."""
    P, F = arrays["transitions"], arrays["features"]
    _, _, pi = ref.imitation_partition(P, F @ theta, T, gamma)
    D, Dcum = ref.imitation_occupancy(P, arrays["initial"] if initial is None else initial, pi, gamma)
    return F.T @ (Dcum - demo_om), D


def test_discounted_feature_matching_against_imitation(x64, mce_problem):
    arrays, T, gamma, demos = mce_problem
    P, F = arrays["transitions"], arrays["features"]
    mdp = mj.TabularMDP(**arrays)
    theta = np.array([0.2, 0.1, -0.4])
    trajs = [list(np.asarray(s)) for s in demos.states]  # all full length (no terminal states)
    demo_om = ref.imitation_demo_occupancy(trajs, 6, gamma)
    # the helper is imitation's demo_state_om
    om = mj.demonstration_occupancy(mdp, demos, horizon=T, discount=gamma)
    np.testing.assert_allclose(om, demo_om, atol=1e-12)
    # with imitation's occupancy, loss_and_grad gives the exact gradient of the dual that counts
    # the same T + 1 rows (the final state's reward included); imitation's update is the
    # gradient of no function (tests/test_fit_promises.py) and differs from it by that reward
    loss, g = mj.loss_and_grad(mdp, om, jnp.asarray(theta), horizon=T, discount=gamma, gradient="feature_matching")

    def state_dual(th):
        return ref.state_occupancy_dual(P, arrays["initial"], F @ th, T, gamma, demo_om)

    eps = 1e-6
    np.testing.assert_allclose(loss, state_dual(theta), atol=1e-10)
    fd = [(state_dual(theta + eps * e) - state_dual(theta - eps * e)) / (2 * eps) for e in np.eye(3)]
    np.testing.assert_allclose(g, fd, atol=1e-7)
    g_imit, D = _imitation_grad(arrays, T, gamma, theta, demo_om)
    assert np.abs(np.asarray(g) - g_imit).max() > 1e-3
    # with Demonstrations, both counts are discounted over the T decisions: imitation's rows 0..T-1
    # (its Dcum and demo_state_om less row T), which is the gradient of the discounted MCE dual
    # E_{s0}[V_0] - Σ_t γ^t E_D r(s_t) (before: undiscounted empirical counts, 0.25 off here)
    # (expected counts start from the demonstrations' own start distribution)
    d0 = np.asarray(demos.initial_distribution(6))
    g_imit, D = _imitation_grad(arrays, T, gamma, theta, demo_om, initial=d0)
    last = np.zeros(6)
    np.add.at(last, np.asarray(demos.states[:, T]), 1.0 / demos.num_trajectories)
    g_dec = g_imit - gamma**T * F.T @ (D[T] - last)
    _, g = mj.loss_and_grad(mdp, demos, jnp.asarray(theta), horizon=T, discount=gamma, gradient="feature_matching")
    np.testing.assert_allclose(g, g_dec, atol=1e-10)
    step = mj.fit(
        mdp,
        demos,
        horizon=T,
        discount=gamma,
        gradient="feature_matching",
        params=jnp.asarray(theta),
        optimizer=optax.sgd(1.0),
        steps=1,
    )
    np.testing.assert_allclose(step.params, theta - g_dec, atol=1e-10)  # fit takes that step

    def dual(th):
        V, _, _ = ref.imitation_partition(P, F @ th, T, gamma)  # its V[0] is ours (boundary fixed)
        return d0 @ V[0] - (om - gamma**T * last) @ (F @ th)

    eps = 1e-6
    fd = [(dual(theta + eps * e) - dual(theta - eps * e)) / (2 * eps) for e in np.eye(3)]
    np.testing.assert_allclose(g, fd, atol=1e-7)


def test_fit_on_an_occupancy_is_imitations_mce_irl_loop(x64, mce_problem):
    arrays, T, gamma, demos = mce_problem
    P, F = arrays["transitions"], arrays["features"]
    mdp = mj.TabularMDP(**arrays)
    om = np.asarray(mj.demonstration_occupancy(mdp, demos, horizon=T, discount=gamma))
    lr, steps = 0.05, 4
    theta = np.zeros(3)
    eps = 1e-6

    def state_dual(th):
        return ref.state_occupancy_dual(P, arrays["initial"], F @ th, T, gamma, om)

    for _ in range(steps):  # MCEIRL.train's SGD loop in NumPy, on the T + 1-row dual
        g = [(state_dual(theta + eps * e) - state_dual(theta - eps * e)) / (2 * eps) for e in np.eye(3)]
        theta = theta - lr * np.asarray(g)
    res = mj.fit(mdp, om, horizon=T, discount=gamma, gradient="feature_matching", optimizer=optax.sgd(lr), steps=steps)
    np.testing.assert_allclose(res.params, theta, atol=1e-8)
    # the time-indexed form [T + 1, S] (imitation's D) gives the same fit
    D_demo = np.zeros((T + 1, 6))
    for t in range(T + 1):
        np.add.at(D_demo[t], np.asarray(demos.states[:, t]), 1.0 / demos.num_trajectories)
    res_t = mj.fit(
        mdp, D_demo, horizon=T, discount=gamma, gradient="feature_matching", optimizer=optax.sgd(lr), steps=steps
    )
    np.testing.assert_allclose(res_t.params, res.params, atol=1e-10)
    # state-action occupancy [S, A] and [T, S, A]: the Demonstrations' own update (an occupancy
    # carries no start distribution: the model starts from mdp.initial, here the demos' one)
    mdp = mdp.replace(initial=demos.initial_distribution(6))
    sa = mj.demonstration_occupancy(mdp, demos, horizon=T, discount=gamma, kind="state_action")
    kw = dict(horizon=T, discount=gamma, gradient="feature_matching", optimizer=optax.sgd(lr), steps=steps)
    a = mj.fit(mdp, sa, **kw)
    b = mj.fit(mdp, demos, **kw)
    np.testing.assert_allclose(a.params, b.params, atol=1e-10)
    Dsa = np.zeros((T, 6, 3))
    for t in range(T):
        np.add.at(
            Dsa[t], (np.asarray(demos.states[:, t]), np.asarray(demos.actions[:, t])), 1.0 / demos.num_trajectories
        )
    np.testing.assert_allclose(mj.fit(mdp, Dsa, **kw).params, a.params, atol=1e-10)
    # loss_and_grad is fit's step: one SGD step from 0 moves by -lr * grads, loss recorded
    loss, g = mj.loss_and_grad(mdp, sa, jnp.zeros(3), horizon=T, discount=gamma, gradient="feature_matching")
    one = mj.fit(mdp, sa, **{**kw, "steps": 1})
    np.testing.assert_allclose(one.params, -lr * np.asarray(g), atol=1e-12)
    np.testing.assert_allclose(one.history.loss[0], loss, atol=1e-12)


def test_fit_rejects_occupancies_it_cannot_use(mce_problem):
    arrays, T, gamma, demos = mce_problem
    mdp = mj.TabularMDP(**arrays)
    om = np.asarray(mj.demonstration_occupancy(mdp, demos, horizon=T, discount=gamma))
    fm = dict(horizon=T, discount=gamma, gradient="feature_matching", steps=1)
    with pytest.raises(ValueError, match="feature_matching"):
        mj.fit(mdp, om, horizon=T, discount=gamma, steps=1)
    with pytest.raises(ValueError, match="shape"):
        mj.fit(mdp, om[:5], **fm)
    bad = om.copy()
    bad[2] = -0.1
    with pytest.raises(ValueError, match=r"negative at index \(2,\)"):
        mj.fit(mdp, bad, **fm)
    with pytest.raises(ValueError, match="sums to"):  # undiscounted counts at γ = 0.9
        mj.fit(mdp, np.full(6, (T + 1) / 6), **fm)
    sa_mdp = mj.TabularMDP(**{**arrays, "features": np.ones((6, 3, 2))})
    with pytest.raises(ValueError, match="state reward"):
        mj.fit(sa_mdp, om, **fm)
    with pytest.raises(ValueError, match="kind"):
        mj.demonstration_occupancy(mdp, demos, horizon=T, kind="states")


def test_linear_reward_with_bias(x64):
    rng = np.random.default_rng(8)
    arrays = random_dense(rng, 6, 3, num_successors=3, terminal=True)  # stopping early: bias matters
    mdp = mj.TabularMDP(**arrays)
    model = mj.linear_reward(bias=True)
    assert mj.linear_reward(bias=True) is model  # one object: fit's compile cache hits
    w, b = model.init(None, mdp.features)
    assert w.shape == (3,) and b.shape == () and float(b) == 0.0
    T = 4
    pol = mj.soft_value_iteration(mdp, mdp.features @ np.array([1.0, 0.0, -1.0]) - 0.5, horizon=T).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, num_trajectories=30)
    params = (jnp.asarray([0.1, 0.2, 0.3]), jnp.asarray(0.4))
    _, (gw, gb) = mj.loss_and_grad(mdp, demos, params, horizon=T, reward_model=model)

    def ll(w, b):
        return float(mj.log_likelihood(mdp, mdp.features @ w + b, demos, horizon=T))

    eps = 1e-6
    fd_b = -(ll(params[0], params[1] + eps) - ll(params[0], params[1] - eps)) / (2 * eps)
    np.testing.assert_allclose(gb, fd_b, atol=1e-7)
    assert abs(float(gb)) > 1e-3
    e0 = jnp.asarray([eps, 0.0, 0.0])
    fd_w0 = -(ll(params[0] + e0, params[1]) - ll(params[0] - e0, params[1])) / (2 * eps)
    np.testing.assert_allclose(gw[0], fd_w0, atol=1e-7)
    res = mj.fit(mdp, demos, horizon=T, reward_model=model, steps=5)
    np.testing.assert_allclose(res.reward, mdp.features @ res.params[0] + res.params[1])


def test_sample_demonstrations_from_a_stationary_policy():
    rng = np.random.default_rng(9)
    arrays = random_dense(rng, 6, 3, num_successors=3, terminal=True)
    mdp = mj.TabularMDP(**arrays)
    pi = jnp.asarray(rng.dirichlet(np.ones(3), size=6))
    key = jax.random.PRNGKey(4)
    a = mj.sample_demonstrations(key, mdp, pi, num_trajectories=20, horizon=7)
    b = mj.sample_demonstrations(key, mdp, jnp.broadcast_to(pi, (7, 6, 3)), num_trajectories=20)
    assert a.states.shape == (20, 8) and a.actions.shape == (20, 7)
    for x, y in zip((a.states, a.actions, a.lengths), (b.states, b.actions, b.lengths)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="horizon="):
        mj.sample_demonstrations(key, mdp, pi, num_trajectories=2)
    with pytest.raises(ValueError, match="does not match"):
        mj.sample_demonstrations(key, mdp, jnp.broadcast_to(pi, (7, 6, 3)), num_trajectories=2, horizon=5)


# --------------------------------------------------------------------------------------------
# Restarts.


@pytest.fixture(scope="module")
def tiny_problem():
    mdp = gridworld(3, slip=0.1, features=default_features(3))
    r = mdp.features @ jnp.asarray([2.0, -1.5, 0.5, 0.3])
    pol = mj.soft_value_iteration(mdp, r, horizon=4).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, num_trajectories=20)
    return mdp, 4, demos


def test_restarts_agree_with_separate_fits_from_the_same_starts(x64, tiny64):
    """The vmapped restarts are K plain fits: each start's result equals fit(params=start), start
    0 is the plain fit's own start, and the returned fit is the one with the smallest final
    objective, recomputed here with log_likelihood."""
    mdp, T, demos = tiny64
    opts = dict(horizon=T, steps=8, learning_rate=0.2, l2=0.01)
    res = mj.fit(mdp, demos, restarts=3, key=jax.random.PRNGKey(3), **opts)
    R = res.restarts
    assert R.loss.shape == (3,) and R.history.loss.shape == (3, 8) and R.starts.shape == (3, 4)
    assert res.history.loss.shape == (8,) and res.params.shape == (4,)
    np.testing.assert_array_equal(R.starts[0], np.zeros(4))  # linear_reward().init
    assert np.all(np.abs(np.asarray(R.starts[1:])) > 0)
    losses = []
    for k in range(3):
        one = mj.fit(mdp, demos, params=R.starts[k], **opts)
        np.testing.assert_allclose(R.params[k], one.params, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(R.history.loss[k], one.history.loss, rtol=1e-10)
        ll = float(mj.log_likelihood(mdp, one.reward, demos, horizon=T))
        np.testing.assert_allclose(R.log_likelihood[k], ll, rtol=1e-10)
        losses.append(-ll + 0.5 * 0.01 * float(jnp.sum(one.params**2)))
    np.testing.assert_allclose(R.loss, losses, rtol=1e-10)
    assert int(R.best) == int(np.argmin(losses))
    np.testing.assert_allclose(res.params, R.params[int(R.best)])
    np.testing.assert_allclose(res.history.loss, R.history.loss[int(R.best)])
    np.testing.assert_allclose(res.reward, mdp.features @ res.params, rtol=1e-12)


@pytest.mark.slow
@pytest.mark.llvm_optimized  # 100 + 4 x 100 steps at H = 400: running dominates
def test_restarts_find_the_right_optimum_of_a_non_concave_objective():
    """ziebart2008 on the stochastic intersection (a 50 m route, 30 demonstrations): from zeros
    Adam stops at a wrong-sign local optimum (w_red < 0: red lights attract, mean log-likelihood
    -83.24); two of 4 starts (key 1) reach the other basin (-68.6 after 100 steps)."""
    from maxent_jax.envs import intersection as ix
    from maxent_jax.experiments.intersection import demonstrations

    env = ix.intersection(ix.IntersectionConfig(route_length_m=50.0, light_m=30.0, view_distance_m=15.0))
    demos, _ = demonstrations(env, num=30, horizon=400, seed=1)
    mdp = env.to_mdp()
    opts = dict(horizon=400, method="ziebart2008", learning_rate=0.1, steps=100)
    plain = mj.fit(mdp, demos, **opts)
    ll_plain = float(mj.log_likelihood(mdp, plain.reward, demos, horizon=400, method="ziebart2008"))
    res = mj.fit(mdp, demos, restarts=4, restart_scale=2.0, key=jax.random.PRNGKey(1), **opts)
    ll_best = float(mj.log_likelihood(mdp, res.reward, demos, horizon=400, method="ziebart2008"))
    assert plain.params[0] < 0 < res.params[0]  # the sign of the red-light weight
    assert ll_plain == pytest.approx(-83.24, abs=0.05) and ll_best > ll_plain + 10
    np.testing.assert_allclose(ll_best, res.restarts.log_likelihood[res.restarts.best], rtol=1e-5)
    np.testing.assert_allclose(res.restarts.params[0], plain.params, rtol=1e-5, atol=1e-5)
    assert bool(np.all(res.restarts.history.finite))


def test_restarts_argument_checks(tiny_problem):
    mdp, T, demos = tiny_problem
    for bad in (0, -1, True, 2.5):
        with pytest.raises(ValueError, match="restarts must be a positive int"):
            mj.fit(mdp, demos, horizon=T, steps=2, restarts=bad)
    first = mj.fit(mdp, demos, horizon=T, steps=2)
    with pytest.raises(ValueError, match="restarts= starts every run afresh"):
        mj.fit(mdp, demos, horizon=T, steps=2, restarts=2, params=first.params, opt_state=first.opt_state)
    with pytest.raises(ValueError, match="restart_scale"):
        mj.fit(mdp, demos, horizon=T, steps=2, restarts=2, restart_scale=-1.0)
