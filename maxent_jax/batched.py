"""Many rewards (or many MDPs) in one call, with an explicit batch axis.

The functions here are the public planners with a leading batch axis ``[M]`` on the rewards (and
on the MDP's leaves with ``stacked=True``), run by kernels written for that axis (mctx style: the
batch is in the arrays, not in a batching rule):

* one shared MDP: the backward and forward scans run on batch-innermost planes (values
  ``[S, M]``), so every successor gather fetches M contiguous values and the MDP is read once per
  step for the whole batch;
* ``stacked=True`` with sparse dynamics: the M MDPs run as one block-diagonal MDP of M·S states.

They are ordinary JAX code: ``jit``, ``grad``, ``jvp``, ``hessian``, ``vmap`` and their nestings go
through them (tests/test_batched.py, tests/test_transformations.py). ``jax.vmap`` of the plain
functions computes the same numbers; these are what to call when the batch is known, as
``fit(restarts=)`` and ``sweep`` do. Options the batch kernels do not cover (an infinite horizon,
``receding``, per-trajectory goals, dense stacks) run as ``jax.vmap`` of the plain function.

Shapes: ``rewards`` ``[M, S]`` or ``[M, S, A]``; ``discount`` a scalar or ``[M]``; outputs carry a
leading ``[M]``.
"""

from __future__ import annotations

from typing import Literal, Optional

import jax
import jax.numpy as jnp

from maxent_jax import _validation as V
from maxent_jax import likelihood as _lik
from maxent_jax import planning as _plan
from maxent_jax._batch_kernels import forward_batch, log_probs_batch, soft_batch
from maxent_jax._likelihood_core import prepare
from maxent_jax._soft_values import soft_infinite
from maxent_jax.demonstrations import Demonstrations

Array = jax.Array

__all__ = [
    "log_likelihood",
    "soft_value_iteration",
    "state_action_visitation",
    "state_visitation",
    "trajectory_log_probs",
]


def _batch_size(mdp, x, stacked: bool, name: str) -> int:
    M = x.shape[0]
    if stacked:
        sizes = {leaf.shape[0] for leaf in jax.tree_util.tree_leaves(mdp)}
        if sizes != {M}:
            raise ValueError(
                f"stacked=True: every leaf of mdp needs the leading batch axis M = {M} of "
                f"{name}, got leading sizes {sorted(sizes)}"
            )
    return M


def _one(mdp, stacked: bool):
    """The first element of a stacked MDP (for shapes and eager checks), or the MDP itself."""
    if not stacked:
        return mdp
    ref = mdp.transitions if hasattr(mdp, "transitions") else mdp.successors
    if ref.ndim != 4:
        raise ValueError(
            f"stacked=True: every leaf of mdp needs the leading batch axis M (dynamics "
            f"[M, S, A, ...]), got {'transitions' if hasattr(mdp, 'transitions') else 'successors'} "
            f"of shape {tuple(ref.shape)}"
        )
    return jax.tree_util.tree_map(lambda x: x[0], mdp)


def _rewards(mdp1, rewards) -> Array:
    """``[M, S]`` / ``[M, S, A]`` rewards as ``[M, S, A]`` (checked when concrete)."""
    S, A = mdp1.num_states, mdp1.num_actions
    r = V.as_float(rewards, "rewards") if V.is_concrete(rewards) else jnp.asarray(rewards)
    if r.ndim not in (2, 3) or r.shape[1:] not in ((S,), (S, A)):
        raise ValueError(f"rewards must have shape [M, S] or [M, S, A] with S = {S}, A = {A}, got {tuple(r.shape)}")
    if V.is_concrete(r):
        V.check_finite(r, "rewards", ("batch element", "state", "action")[: r.ndim])
    return jnp.broadcast_to(r[..., None], r.shape + (A,)) if r.ndim == 2 else r


def _discounts(discount, M: int, dtype) -> Array:
    d = jnp.asarray(discount, dtype)
    if d.ndim == 0:
        return jnp.broadcast_to(d, (M,))
    if d.shape != (M,):
        raise ValueError(f"discount must be a scalar or [M] = ({M},), got shape {tuple(d.shape)}")
    return d


def soft_value_iteration(
    mdp,
    rewards,
    *,
    horizon: Optional[int],
    discount=1.0,
    method: Literal["causal", "ziebart2008"] = "causal",
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    tol: float = 1e-6,
    max_iterations: int = 10_000,
    stacked: bool = False,
) -> _plan.SoftValues:
    """:func:`maxent_jax.soft_value_iteration` for M rewards at once.

    Args:
      mdp: one MDP shared by the batch, or (``stacked=True``) an MDP whose every leaf has a
        leading ``[M]`` axis (``jax.tree_util.tree_map(lambda *x: jnp.stack(x), *mdps)``).
      rewards: ``[M, S]`` or ``[M, S, A]``.
      discount: γ, a scalar or ``[M]`` (one per batch element).
      horizon, method, boundary, tol, max_iterations: as in
        :func:`maxent_jax.soft_value_iteration`.
      stacked: whether ``mdp`` carries the batch (see ``mdp``).

    Examples:
      >>> import jax.numpy as jnp, maxent_jax as mj
      >>> mdp = mj.TabularMDP(jnp.full((3, 2, 3), 1 / 3), jnp.full(3, 1 / 3))
      >>> sv = mj.batched.soft_value_iteration(mdp, jnp.zeros((4, 3)), horizon=2)
      >>> sv.policy.shape
      (4, 2, 3, 2)

    Returns:
      :class:`~maxent_jax.SoftValues` with a leading ``[M]`` on every field (``converged`` ``[M]``).
    """
    _plan.check_options(method, boundary, horizon, discount)
    mdp1 = _one(mdp, stacked)
    if not stacked:
        _plan.check_goal_boundary(mdp, boundary)
    r_sa = _rewards(mdp1, rewards)
    M = _batch_size(mdp, r_sa, stacked, "rewards")
    discount = _discounts(discount, M, r_sa.dtype)
    if horizon is None:

        def one(m, r, g):
            return soft_infinite(m, r, g, method=method, tol=float(tol), max_iterations=int(max_iterations))

        out = jax.vmap(one, in_axes=(0 if stacked else None, 0, 0))(mdp, r_sa, discount)
        _plan.warn_unconverged(out.converged, "batched.soft_value_iteration", max_iterations, discount)
        return out
    return soft_batch(
        mdp,
        r_sa,
        discount,
        horizon=int(horizon),
        method=method,
        boundary=boundary,
        max_iterations=int(max_iterations),
        stacked=stacked,
    )


def _visitations(mdp, policies, initial, stacked):
    mdp1 = _one(mdp, stacked)
    pol = jnp.asarray(policies)
    S, A = mdp1.num_states, mdp1.num_actions
    if pol.ndim != 4 or pol.shape[2:] != (S, A):
        raise ValueError(f"policies must have shape [M, T, S, A] with S = {S}, A = {A}, got {tuple(pol.shape)}")
    M = _batch_size(mdp, pol, stacked, "policies")
    if V.is_concrete(pol) and not stacked:
        for m in range(M):
            V.check_policy(mdp, pol[m], 3)
    if initial is None:
        d0 = mdp.initial if stacked else jnp.broadcast_to(mdp.initial, (M, S))
    else:
        d0 = jnp.asarray(initial)
        if d0.ndim == 1:
            d0 = jnp.broadcast_to(V.start_distribution(mdp1, d0), (M, S))
        elif d0.shape != (M, S):
            raise ValueError(f"initial must have shape [S] or [M, S] = ({M}, {S}), got {tuple(d0.shape)}")
    return forward_batch(mdp, pol, d0, stacked=stacked)


def state_visitation(mdp, policies, *, initial=None, stacked: bool = False) -> Array:
    """:func:`maxent_jax.state_visitation` for M policies ``[M, T, S, A]`` (``initial`` ``[S]`` or
    ``[M, S]``): ``[M, T + 1, S]``. ``mdp`` and ``stacked`` as in :func:`soft_value_iteration`."""
    return _visitations(mdp, policies, initial, stacked)[0]


def state_action_visitation(mdp, policies, *, initial=None, stacked: bool = False) -> Array:
    """:func:`maxent_jax.state_action_visitation` for M policies: ``[M, T, S, A]``."""
    return _visitations(mdp, policies, initial, stacked)[1]


def trajectory_log_probs(
    mdp,
    rewards,
    demos: Demonstrations,
    *,
    horizon: Optional[int],
    discount=1.0,
    method: Literal["causal", "ziebart2008"] = "causal",
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    receding: bool = False,
    tol: float = 1e-6,
    max_iterations: int = 10_000,
    goal_batch_size: int | Literal["auto"] | None = "auto",
    checkpoint_every: int | Literal["auto"] | None = "auto",
    stacked: bool = False,
) -> Array:
    """:func:`maxent_jax.trajectory_log_probs` for M rewards: ``[M, N]``.

    ``demos`` are shared by the batch, or (``stacked=True`` only) a :class:`Demonstrations` whose
    arrays have a leading ``[M]`` (one set per MDP, of one N and horizon; ``states`` ``[M, N,
    T + 1]``). Other arguments as in :func:`maxent_jax.trajectory_log_probs` and
    :func:`soft_value_iteration`.
    """
    mdp1 = _one(mdp, stacked)
    r_sa = _rewards(mdp1, rewards)
    M = _batch_size(mdp, r_sa, stacked, "rewards")
    discount = _discounts(discount, M, r_sa.dtype)
    demos_stacked = jnp.ndim(demos.states) == 3
    if demos_stacked and not stacked:
        raise ValueError("demos with a leading batch axis ([M, N, T + 1] states) need stacked=True")
    if demos_stacked and demos.goals is not None:
        raise ValueError("stacked demos with goals= are not supported: call trajectory_log_probs per MDP")
    _lik.check_likelihood_options(method, boundary, horizon, discount, receding, goal_batch_size)
    if horizon is None or receding or demos.goals is not None:
        # No batch kernel for these: the plain function, vectorised (its own checks run inside).
        opts = dict(
            horizon=horizon,
            method=method,
            boundary=boundary,
            receding=receding,
            tol=tol,
            max_iterations=max_iterations,
            goal_batch_size=goal_batch_size,
            checkpoint_every=checkpoint_every,
        )
        if demos_stacked:

            def one(m, r, g, d):
                return _lik.trajectory_log_probs(m, r, d, discount=g, **opts)

            return jax.vmap(one)(mdp, r_sa, discount, demos)
        return jax.vmap(
            lambda m, r, g: _lik.trajectory_log_probs(m, r, demos, discount=g, **opts),
            in_axes=(0 if stacked else None, 0, 0),
        )(mdp, r_sa, discount)
    every = _lik.segment_length(int(horizon), checkpoint_every, mdp1, batch=M)
    if demos_stacked:
        if V.is_concrete(demos.states):
            for m in range(M):
                one = Demonstrations(demos.states[m], demos.actions[m], demos.lengths[m])
                prepare(jax.tree_util.tree_map(lambda x: x[m], mdp), one, horizon)
        demos = _stack_prepared(demos, int(horizon))
    else:
        if not stacked:
            _plan.check_goal_boundary(mdp, boundary)
        demos = prepare(mdp1, demos, horizon)
    return log_probs_batch(
        mdp,
        r_sa,
        discount,
        demos,
        horizon=int(horizon),
        method=method,
        boundary=boundary,
        every=every,
        max_iterations=int(max_iterations),
        stacked=stacked,
        demos_stacked=demos_stacked,
    )


class _StackedDemos:
    """Stacked demonstrations' arrays ``[M, N, ...]`` with the kernels' ``step_mask``."""

    def __init__(self, states, actions, lengths):
        self.states, self.actions, self.lengths = states, actions, lengths
        self.step_mask = jnp.arange(actions.shape[-1]) < lengths[..., None]


jax.tree_util.register_pytree_node(
    _StackedDemos, lambda d: ((d.states, d.actions, d.lengths), None), lambda _, xs: _StackedDemos(*xs)
)


def _stack_prepared(demos, horizon: int) -> _StackedDemos:
    """Stacked demonstrations padded (or cut) to ``horizon`` actions."""
    states, actions, lengths = jnp.asarray(demos.states), jnp.asarray(demos.actions), jnp.asarray(demos.lengths)
    T = actions.shape[-1]
    if T < horizon:
        pad = horizon - T
        states = jnp.concatenate([states, jnp.repeat(states[..., -1:], pad, axis=-1)], axis=-1)
        actions = jnp.concatenate([actions, jnp.zeros(actions.shape[:-1] + (pad,), actions.dtype)], axis=-1)
    return _StackedDemos(states[..., : horizon + 1], actions[..., :horizon], lengths)


def log_likelihood(mdp, rewards, demos: Demonstrations, *, horizon: Optional[int], **kwargs) -> Array:
    """:func:`maxent_jax.log_likelihood` for M rewards: ``[M]`` (the mean over trajectories of
    :func:`trajectory_log_probs`; arguments as there)."""
    return jnp.mean(trajectory_log_probs(mdp, rewards, demos, horizon=horizon, **kwargs), axis=-1)
