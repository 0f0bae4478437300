"""The jitted explicit-batch programs behind :mod:`maxent_jax.batched` and the batched fits
(``maxent_jax._batched_fit``): soft value iteration, the forward pass and the log-probabilities
of demonstrations for M rewards on one MDP (batch-innermost planes) or on a stack of MDPs. No
input checks: :mod:`maxent_jax.batched` runs them first.
"""

from __future__ import annotations

import functools

import jax

from maxent_jax._forward_pass import forward_batched, forward_plain, forward_stacked
from maxent_jax._likelihood_core import finite_log_probs_batched, finite_log_probs_plain, finite_log_probs_stacked
from maxent_jax._soft_values import soft_finite_batched, soft_finite_plain, soft_finite_stacked
from maxent_jax.mdp import SparseMDP
from maxent_jax.planning import goal_boundary

Array = jax.Array


def _flags(mdp):
    """An MDP-shaped pytree of True: every leaf of a stacked MDP carries the batch."""
    return jax.tree_util.tree_map(lambda _: True, mdp)


def _boundaries(mdp, r_sa, discount, *, boundary, max_iterations, stacked) -> Array:
    """V_T ``[M, S]`` per batch element: a reward-free constant, or MaxEnt++'s best-path solve."""

    def one(m, r, g):
        return goal_boundary(m, r, g, boundary, None, max_iterations=max_iterations)[1]

    return jax.vmap(one, in_axes=(0 if stacked else None, 0, 0))(mdp, r_sa, discount)


@functools.partial(jax.jit, static_argnames=("horizon", "method", "boundary", "max_iterations", "stacked"))
def soft_batch(mdp, r_sa, discount, *, horizon, method, boundary, max_iterations, stacked):
    """Finite-horizon :class:`~maxent_jax.SoftValues` of M rewards ``[M, S, A]`` (discounts
    ``[M]``) on one MDP or (``stacked``) on M MDPs: every field with a leading ``[M]``."""
    v_T = _boundaries(mdp, r_sa, discount, boundary=boundary, max_iterations=max_iterations, stacked=stacked)
    if not stacked:
        return soft_finite_batched(mdp, r_sa, discount, v_T, horizon=horizon, method=method)
    if isinstance(mdp, SparseMDP):
        xs = (mdp, r_sa, discount, v_T)
        return soft_finite_stacked(r_sa.shape[0], (_flags(mdp), True, True, True), xs, horizon=horizon, method=method)
    return jax.vmap(lambda m, r, g, v: soft_finite_plain(m, r, g, v, horizon=horizon, method=method))(
        mdp, r_sa, discount, v_T
    )


@functools.partial(jax.jit, static_argnames=("stacked",))
def forward_batch(mdp, policies, d0, *, stacked):
    """``(D [M, T + 1, S], state-action mass [M, T, S, A])`` of M policies from starts ``[M, S]``."""
    if not stacked:
        return forward_batched(mdp, policies, d0)
    if isinstance(mdp, SparseMDP):
        return forward_stacked(policies.shape[0], (_flags(mdp), True, True), (mdp, policies, d0))
    return jax.vmap(forward_plain)(mdp, policies, d0)


@functools.partial(
    jax.jit, static_argnames=("horizon", "method", "boundary", "every", "max_iterations", "stacked", "demos_stacked")
)
def log_probs_batch(
    mdp, r_sa, discount, demos, *, horizon, method, boundary, every, max_iterations, stacked, demos_stacked
):
    """Σ_t log π_t(a_t | s_t) ``[M, N]`` of prepared demonstrations (shared, or ``[M, N, ...]``
    with ``demos_stacked``) under M rewards; ``every``: the rematerialisation segment."""
    opts = dict(horizon=horizon, method=method, every=every)
    v_T = _boundaries(mdp, r_sa, discount, boundary=boundary, max_iterations=max_iterations, stacked=stacked)
    if not stacked:
        return finite_log_probs_batched(
            mdp, r_sa, discount, v_T, demos.states, demos.actions, demos.step_mask, demos_batched=demos_stacked, **opts
        )
    xs = (mdp, r_sa, discount, v_T, demos.states, demos.actions, demos.step_mask)
    if isinstance(mdp, SparseMDP):
        flags = (_flags(mdp), True, True, True) + (demos_stacked,) * 3
        return finite_log_probs_stacked(r_sa.shape[0], flags, xs, **opts)
    d_axis = 0 if demos_stacked else None
    return jax.vmap(functools.partial(finite_log_probs_plain, **opts), in_axes=(0, 0, 0, 0, d_axis, d_axis, d_axis))(
        *xs
    )
