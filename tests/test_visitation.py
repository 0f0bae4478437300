"""state_visitation, state_action_visitation, discounted occupancy, feature expectations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
import reference as ref
from conftest import random_dense


def test_visitation_matches_numpy_loops(x64, mdp_kind, jit_mode):
    rng = np.random.default_rng(0)
    arrays = random_dense(rng, 7, 3, num_successors=3, masked=True, terminal=True)
    mdp = mdp_kind(arrays)
    T = 6
    policy = rng.dirichlet(np.ones(3), size=(T, 7)) * arrays["action_mask"]
    policy = policy / policy.sum(-1, keepdims=True)
    D_ref, Dsa_ref = ref.visitation(arrays["transitions"], policy, arrays["initial"], arrays["terminal"])
    D = jit_mode(lambda p: mj.state_visitation(mdp, p))(jnp.asarray(policy))
    Dsa = jit_mode(lambda p: mj.state_action_visitation(mdp, p))(jnp.asarray(policy))
    np.testing.assert_allclose(D, D_ref, atol=1e-12)
    np.testing.assert_allclose(Dsa, Dsa_ref, atol=1e-12)
    np.testing.assert_allclose(D.sum(-1), 1.0, atol=1e-12)  # terminal states absorb the mass
    assert D.shape == (T + 1, 7) and np.allclose(D[0], arrays["initial"])
    assert np.all(np.asarray(Dsa)[:, arrays["terminal"]] == 0)


def test_discounted_occupancy_matches_linear_solve(x64, mdp_kind):
    rng = np.random.default_rng(1)
    arrays = random_dense(rng, 6, 3, num_successors=3)
    mdp = mdp_kind(arrays)
    pi = rng.dirichlet(np.ones(3), size=6)
    gamma = 0.95
    P_pi = np.einsum("sa,san->sn", pi, arrays["transitions"])
    d_ref = np.linalg.solve(np.eye(6) - gamma * P_pi.T, arrays["initial"])
    d = mj.discounted_occupancy(mdp, jnp.asarray(pi), discount=gamma, tol=1e-13)
    np.testing.assert_allclose(d, d_ref, atol=1e-9)
    np.testing.assert_allclose(d.sum(), 1 / (1 - gamma), rtol=1e-9)
    dsa = mj.discounted_state_action_occupancy(mdp, jnp.asarray(pi), discount=gamma, tol=1e-13)
    np.testing.assert_allclose(dsa, d_ref[:, None] * pi, atol=1e-9)
    # the implicit gradient through the fixed point against finite differences
    w = rng.normal(size=6)
    f = lambda g: mj.discounted_occupancy(mdp, jnp.asarray(pi), discount=g, tol=1e-13) @ w  # noqa: E731
    eps = 1e-6
    np.testing.assert_allclose(jax.grad(f)(gamma), (f(gamma + eps) - f(gamma - eps)) / (2 * eps), rtol=1e-6)


def test_feature_expectations_are_visitation_weighted_features(x64, mdp_kind):
    rng = np.random.default_rng(2)
    arrays = random_dense(rng, 5, 2, num_successors=2, state_action_features=True)
    mdp = mdp_kind(arrays)
    sv = mj.soft_value_iteration(mdp, rng.normal(size=5), horizon=4)
    _, Dsa = ref.visitation(arrays["transitions"], np.asarray(sv.policy), arrays["initial"])
    expected = np.einsum("tsa,sak->k", Dsa, arrays["features"])
    np.testing.assert_allclose(mj.feature_expectations(mdp, sv.policy), expected, atol=1e-12)


def test_bad_policy_shape_is_rejected(mdp_kind):
    arrays = random_dense(np.random.default_rng(3), 4, 2, num_successors=2)
    mdp = mdp_kind(arrays)
    with pytest.raises(ValueError, match=r"policy must have shape \[T, S, A\]"):
        mj.state_visitation(mdp, jnp.ones((3, 4, 3)) / 3)
    with pytest.raises(ValueError, match="initial must sum to 1"):
        mj.state_visitation(mdp, jnp.ones((3, 4, 2)) / 2, initial=np.ones(4))
