"""log_likelihood: autodiff gradients against finite differences and against feature counts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from conftest import make_dense, random_dense


def _demos_from(mdp, reward, T, n, seed, method="causal", boundary="fixed"):
    pol = mj.soft_value_iteration(mdp, reward, horizon=T, method=method, boundary=boundary).policy
    return mj.sample_demonstrations(jax.random.PRNGKey(seed), mdp, pol, num_trajectories=n)


@pytest.mark.parametrize("method", ["causal", "ziebart2008"])
@pytest.mark.parametrize("boundary", ["fixed", "goal"])
def test_gradient_matches_finite_differences(x64, mdp_kind, method, boundary):
    rng = np.random.default_rng(0)
    arrays = random_dense(rng, 6, 3, num_successors=3, masked=True, terminal=True, state_action_features=True)
    mdp = mdp_kind(arrays)
    theta = rng.normal(size=3)
    T = 5
    demos = _demos_from(mdp, mdp.features @ theta, T, 30, 1, method, boundary)
    if boundary == "goal":  # keep trajectories that reached a goal
        keep = np.asarray(mdp.terminal_mask)[np.asarray(demos.states)[:, -1]]
        demos = mj.Demonstrations(demos.states[keep], demos.actions[keep], demos.lengths[keep])

    def f(th):
        return mj.log_likelihood(mdp, mdp.features @ th, demos, horizon=T, method=method, boundary=boundary)

    g = jax.grad(f)(jnp.asarray(theta))
    eps = 1e-6
    fd = [(f(theta + eps * e) - f(theta - eps * e)) / (2 * eps) for e in np.eye(3)]
    np.testing.assert_allclose(g, fd, atol=1e-7)
    assert float(f(theta)) <= 0


@pytest.mark.parametrize("method", ["causal", "ziebart2008"])
def test_deterministic_gradient_is_empirical_minus_expected_feature_counts(x64, mdp_kind, method):
    rng = np.random.default_rng(1)
    arrays = random_dense(rng, 7, 3, deterministic=True, masked=True)
    mdp = mdp_kind(arrays)
    T = 6
    demos = _demos_from(mdp, mdp.features @ rng.normal(size=3), T, 40, 2)
    theta = jnp.asarray(rng.normal(size=3))  # any reward, not only the demonstrator's
    grad = jax.grad(lambda th: mj.log_likelihood(mdp, mdp.features @ th, demos, horizon=T, method=method))(theta)
    pol = mj.soft_value_iteration(mdp, mdp.features @ theta, horizon=T, method=method).policy
    expected = mj.feature_expectations(mdp, pol, initial=demos.initial_distribution(7))
    np.testing.assert_allclose(grad, demos.feature_counts(mdp.features) - expected, atol=1e-12)


def test_stochastic_gradient_differs_by_a_zero_mean_dynamics_term(x64):
    """Causal likelihood gradient = feature-matching gradient + Σ_t (E[∇V_{t+1}|s_t,a_t] - ∇V_{t+1}(s_{t+1})).

    The extra term is non-zero for a single trajectory but has zero mean over the dynamics' noise,
    whatever policy generated the demonstrations.
    """
    rng = np.random.default_rng(2)
    arrays = random_dense(rng, 6, 3, num_successors=3)
    mdp = make_dense(arrays)
    T = 5
    theta = jnp.asarray(rng.normal(size=3))
    other = mj.soft_value_iteration(mdp, mdp.features @ rng.normal(size=3), horizon=T).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(3), mdp, other, num_trajectories=40_000)

    def per_traj_grad(i):
        one = mj.Demonstrations(demos.states[i : i + 1], demos.actions[i : i + 1])
        g = jax.grad(lambda th: mj.log_likelihood(mdp, mdp.features @ th, one, horizon=T))(theta)
        return g

    pol = mj.soft_value_iteration(mdp, mdp.features @ theta, horizon=T).policy
    # per-trajectory difference on a few trajectories: clearly non-zero
    diffs = []
    for i in range(5):
        one = mj.Demonstrations(demos.states[i : i + 1], demos.actions[i : i + 1])
        fm = one.feature_counts(mdp.features) - mj.feature_expectations(mdp, pol, initial=one.initial_distribution(6))
        diffs.append(np.asarray(per_traj_grad(i) - fm))
    assert np.max(np.abs(diffs)) > 1e-3
    # mean over 40,000 trajectories: the difference vanishes within sampling error
    grad = jax.grad(lambda th: mj.log_likelihood(mdp, mdp.features @ th, demos, horizon=T))(theta)
    fm = demos.feature_counts(mdp.features) - mj.feature_expectations(mdp, pol, initial=demos.initial_distribution(6))
    scale = np.std(np.stack(diffs), axis=0).max() / np.sqrt(40_000)
    assert np.max(np.abs(grad - fm)) < 6 * max(scale, 1e-3)


def test_log_likelihood_is_mean_of_per_trajectory_log_probs(x64, mdp_kind):
    rng = np.random.default_rng(4)
    arrays = random_dense(rng, 5, 2, num_successors=2, terminal=True)
    mdp = mdp_kind(arrays)
    r = rng.normal(size=5)
    demos = _demos_from(mdp, r, 6, 12, 5)
    lp = mj.trajectory_log_probs(mdp, r, demos, horizon=6)
    pol = np.asarray(mj.soft_value_iteration(mdp, r, horizon=6).log_policy)
    s, a, L = map(np.asarray, (demos.states, demos.actions, demos.lengths))
    by_hand = [sum(pol[t, s[i, t], a[i, t]] for t in range(L[i])) for i in range(12)]
    np.testing.assert_allclose(lp, by_hand, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(mj.log_likelihood(mdp, r, demos, horizon=6), np.mean(by_hand), rtol=1e-10)
    # the horizon may exceed the demonstrations: each is scored under the horizon-8 plan's
    # first L_i steps
    lp_long = mj.trajectory_log_probs(mdp, r, demos, horizon=8)
    pol8 = np.asarray(mj.soft_value_iteration(mdp, r, horizon=8).log_policy)
    by_hand_long = [sum(pol8[t, s[i, t], a[i, t]] for t in range(L[i])) for i in range(12)]
    np.testing.assert_allclose(lp_long, by_hand_long, rtol=1e-10, atol=1e-12)


def test_infinite_horizon_likelihood_gradient(x64, mdp_kind):
    rng = np.random.default_rng(6)
    arrays = random_dense(rng, 5, 3, num_successors=2)
    mdp = mdp_kind(arrays)
    pol = mj.soft_value_iteration(mdp, rng.normal(size=5), horizon=None, discount=0.8).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, jnp.broadcast_to(pol, (10, 5, 3)), num_trajectories=20)
    f = lambda th: mj.log_likelihood(mdp, mdp.features @ th, demos, horizon=None, discount=0.8, tol=1e-13)  # noqa
    th = jnp.asarray(rng.normal(size=3))
    eps = 1e-6
    fd = [(f(th + eps * e) - f(th - eps * e)) / (2 * eps) for e in np.eye(3)]
    np.testing.assert_allclose(jax.grad(f)(th), fd, atol=1e-6)


def test_jit_and_no_jit_likelihood_agree(x64, jit_mode):
    rng = np.random.default_rng(7)
    arrays = random_dense(rng, 6, 3, num_successors=3, masked=True)
    mdp = make_dense(arrays)
    r = jnp.asarray(rng.normal(size=(6, 3)))
    demos = _demos_from(mdp, r, 5, 10, 0)
    f = lambda r: jax.value_and_grad(lambda x: mj.log_likelihood(mdp, x, demos, horizon=5))(r)  # noqa: E731
    v0, g0 = jax.jit(f)(r)
    v1, g1 = jit_mode(f)(r)
    assert g1.dtype == jnp.float64
    np.testing.assert_allclose(v1, v0, rtol=1e-10)
    np.testing.assert_allclose(g1, g0, rtol=1e-10, atol=1e-12)
