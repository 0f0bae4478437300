"""The bias of ``linear_reward(bias=True)`` stays exactly at its start wherever a constant shift of
the reward cannot change ``fit``'s objective, terminal states and goals included: the MCE dual of
a state occupancy ``[S]`` (imitation's convention, ``gradient="feature_matching"``) counts an
absorbed terminal state at every one of the T + 1 rows it sits in, so every path collects the
same number of rows of reward and a shift c adds c · Σ_t γ^t to both sides of the dual.

Computed, the bias's gradient is Σ_s (expected - demonstrated occupancy): zero up to rounding,
which Adam scales to full-size steps (the issue: +28 / -40 under float32 Adam, -304 under float64
L-BFGS). Masked (``stop_gradient``), it is exactly 0.0: so the bias must equal its start bit for
bit after fitting, under Adam and L-BFGS, in float32 and float64, and the gradient that
``loss_and_grad`` reports for it must be exactly 0.0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import maxent_jax as mj
from conftest import random_dense

T = 4
B0 = 0.7  # a start that is not 0, so that "unchanged" is not "stayed at zero by symmetry"


def _chain():
    """Six states in a row, the last terminal (the goal), deterministic moves: +2, +1, -1
    (clamped), so that every state reaches the goal within T = 4 moves and ``boundary="goal"``
    leaves every start possible."""
    S = 6
    P = np.zeros((S, 3, S))
    for s in range(S):
        for a, step in enumerate((2, 1, -1)):
            P[s, a, min(max(s + step, 0), S - 1)] = 1.0
    terminal = np.zeros(S, bool)
    terminal[-1] = True
    features = np.random.default_rng(1).normal(size=(S, 3))
    return mj.TabularMDP(P, np.full(S, 1 / S), features=features, terminal=terminal)


def _problem(dtype, horizon, discount, boundary):
    """An MDP with a terminal state (random stochastic dynamics; the chain for the goal boundary)
    and the [S] occupancy of a planted reward's soft-optimal policy (full mass: T + 1 rows, or
    1 / (1 - γ))."""
    if boundary == "goal":
        mdp = _chain()
    else:
        mdp = mj.TabularMDP(**random_dense(np.random.default_rng(0), 6, 3, num_features=3, terminal=True))
    assert bool(mdp.terminal_mask.any())
    r = mdp.features @ jnp.asarray([1.0, 0.0, -1.0], dtype)
    sv = mj.soft_value_iteration(mdp, r, horizon=horizon, discount=discount, boundary=boundary)
    if horizon is None:
        om = mj.discounted_occupancy(mdp, sv.policy, discount=discount)
    else:
        om = (discount ** jnp.arange(horizon + 1, dtype=dtype)) @ mj.state_visitation(mdp, sv.policy)
    return mdp, om


def _start(dtype):
    return (jnp.asarray([0.2, -0.1, 0.3], dtype), jnp.asarray(B0, dtype))


CASES = [
    # (horizon, discount, boundary, optimizer, dtype)
    (T, 1.0, "fixed", "adam", "float32"),
    (T, 1.0, "fixed", "adam", "float64"),
    (T, 1.0, "fixed", "lbfgs", "float32"),
    (T, 1.0, "fixed", "lbfgs", "float64"),
    (T, 0.9, "goal", "adam", "float32"),
    (T, 0.9, "goal", "lbfgs", "float64"),
    (None, 0.9, "fixed", "adam", "float32"),
    (None, 0.9, "fixed", "lbfgs", "float64"),
]


@pytest.mark.parametrize("horizon,discount,boundary,optimizer,dtype", CASES)
def test_bias_stays_put_with_a_terminal_state(horizon, discount, boundary, optimizer, dtype):
    with jax.enable_x64(dtype == "float64"):
        mdp, om = _problem(dtype, horizon, discount, boundary)
        model = mj.linear_reward(bias=True)
        opts = dict(
            horizon=horizon, discount=discount, boundary=boundary, gradient="feature_matching", reward_model=model
        )
        opt = optax.lbfgs() if optimizer == "lbfgs" else optax.adam(0.05)
        res = mj.fit(mdp, om, params=_start(dtype), optimizer=opt, steps=60, **opts)
        w, b = res.params
        assert b.dtype == np.dtype(dtype)
        assert float(b) == float(np.asarray(B0, dtype))  # bit for bit: no step ever moved it
        assert not np.allclose(np.asarray(w), np.asarray(_start(dtype)[0]))  # the weights did move
        _, (_, gb) = mj.loss_and_grad(mdp, om, res.params, **opts)
        assert float(gb) == 0.0
        # its L2 term stays its gradient (l2 · b): only the data term is masked
        _, (_, gb) = mj.loss_and_grad(mdp, om, res.params, l2=0.5, **opts)
        assert float(gb) == pytest.approx(0.5 * B0, rel=1e-6)


@pytest.mark.parametrize(
    "gradient,optimizer,dtype", [("likelihood", "lbfgs", "float64"), ("feature_matching", "lbfgs", "float32")]
)
def test_bias_stays_put_without_terminal_states(gradient, optimizer, dtype):
    """Demonstrations of full length on an MDP without terminal states, both gradient modes:
    L-BFGS and float64 as well (Adam in float32: tests/test_fit_promises.py)."""
    with jax.enable_x64(dtype == "float64"):
        arrays = random_dense(np.random.default_rng(2), 5, 2, num_features=3)
        mdp = mj.TabularMDP(**arrays)
        pol = mj.soft_value_iteration(mdp, mdp.features @ jnp.asarray([1.0, 0.0, -1.0], dtype), horizon=T).policy
        demos = mj.sample_demonstrations(jax.random.PRNGKey(1), mdp, pol, num_trajectories=20)
        opts = dict(horizon=T, gradient=gradient, reward_model=mj.linear_reward(bias=True))
        res = mj.fit(mdp, demos, params=_start(dtype), optimizer=optax.lbfgs(), steps=30, **opts)
        assert float(res.params[1]) == float(np.asarray(B0, dtype))
        assert float(mj.loss_and_grad(mdp, demos, res.params, **opts)[1][1]) == 0.0


def test_the_shift_is_inert_there():
    """What the masking relies on, in float64: with a terminal state the state-occupancy dual is
    unchanged by a bias of 3 (to rounding, ~1e-15 of its size; the infinite horizon to the
    occupancy's own mass error, <= 1e-5 · 1 / (1 - γ) · 3 by the check on its mass)."""
    with jax.enable_x64(True):
        for horizon, discount, boundary in [(T, 1.0, "fixed"), (T, 0.9, "goal"), (None, 0.9, "fixed")]:
            mdp, om = _problem("float64", horizon, discount, boundary)
            opts = dict(
                horizon=horizon,
                discount=discount,
                boundary=boundary,
                gradient="feature_matching",
                reward_model=mj.linear_reward(bias=True),
            )
            w = jnp.asarray([0.2, -0.1, 0.3])
            l0, _ = mj.loss_and_grad(mdp, om, (w, jnp.asarray(0.0)), **opts)
            l3, _ = mj.loss_and_grad(mdp, om, (w, jnp.asarray(3.0)), **opts)
            tol = 1e-12 if horizon is not None else 3e-5 * 3 / (1 - discount)
            assert abs(float(l3) - float(l0)) <= tol, (horizon, boundary)


def test_a_bias_that_matters_still_moves():
    """The same MDP's likelihood: terminal states stop paths early, so a shift changes the policy
    and the bias keeps its gradient (the documented exception)."""
    mdp, _ = _problem("float32", T, 1.0, "fixed")
    pol = mj.soft_value_iteration(mdp, mdp.features @ jnp.asarray([1.0, 0.0, -1.0]) - 0.5, horizon=T).policy
    demos = mj.sample_demonstrations(jax.random.PRNGKey(1), mdp, pol, num_trajectories=30)
    _, (_, gb) = mj.loss_and_grad(mdp, demos, _start("float32"), horizon=T, reward_model=mj.linear_reward(bias=True))
    assert abs(float(gb)) > 1e-3
