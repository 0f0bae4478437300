"""Evaluating learned rewards: returns of policies and the expected value difference."""

from __future__ import annotations

from typing import Literal, Optional

import jax
import jax.numpy as jnp

from maxent_jax.planning import reward_to_sa, value_iteration
from maxent_jax.visitation import discounted_state_action_occupancy, state_action_visitation

__all__ = ["expected_value_difference", "policy_evaluation"]

Array = jax.Array


def policy_evaluation(mdp, policy, reward, *, discount=1.0, initial=None) -> Array:
    """Expected return E[Σ_t γ^t r(s_t, a_t)] of ``policy`` from ``initial`` (default ``mdp.initial``).

    ``policy`` ``[T, S, A]`` (finite horizon) or ``[S, A]`` (infinite, needs ``discount < 1``);
    ``reward`` ``[S]`` or ``[S, A]``.
    """
    r_sa = reward_to_sa(mdp, reward)
    if policy.ndim == 3:
        d_sa = state_action_visitation(mdp, policy, initial=initial)
        weights = jnp.asarray(discount, r_sa.dtype) ** jnp.arange(policy.shape[0])
        return jnp.einsum("t,tsa,sa->", weights, d_sa, r_sa)
    d_sa = discounted_state_action_occupancy(mdp, policy, discount=discount, initial=initial)
    return jnp.sum(d_sa * r_sa)


def expected_value_difference(
    mdp,
    true_reward,
    learned_reward,
    *,
    horizon: Optional[int],
    discount=1.0,
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    initial=None,
) -> Array:
    """EVD (Levine et al. 2011): V*(true) minus the true-reward value of the optimal policy for
    the learned reward, both from ``initial`` (default ``mdp.initial``); ≥ 0, 0 when the learned
    reward induces an optimal policy.
    """
    opts = dict(horizon=horizon, discount=discount, boundary=boundary)
    best = value_iteration(mdp, true_reward, **opts).policy
    learned = value_iteration(mdp, learned_reward, **opts).policy
    return policy_evaluation(mdp, best, true_reward, discount=discount, initial=initial) - policy_evaluation(
        mdp, learned, true_reward, discount=discount, initial=initial
    )
