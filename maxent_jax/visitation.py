"""State and state-action visitation: the forward pass, a second ``lax.scan``.

Terminal states absorb: mass that reaches them stays and makes no further decisions
(state-action visitation is 0 there). Every row of D is a distribution unless mass reaches a dead
end (a state with no valid action that is not terminal), where the path stops and its mass
leaves; soft-optimal policies under ``boundary="goal"`` never send mass there.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import _batching
from maxent_jax import _goals
from maxent_jax import _validation as V
from maxent_jax.mdp import TabularMDP
from maxent_jax.planning import (
    _fixed_point_iterate,
    _float_flag,
    linear_fixed_point_solver,
    warn_unconverged,
    with_goal,
)

__all__ = [
    "discounted_occupancy",
    "discounted_state_action_occupancy",
    "feature_expectations",
    "state_action_visitation",
    "state_visitation",
]

Array = jax.Array


def _initial(mdp, initial):
    if initial is None:
        return mdp.initial
    d0 = V.as_float(initial, "initial") if V.is_concrete(initial) else initial
    if V.is_concrete(d0):
        V.check_shape(d0.shape, "initial", (mdp.num_states,), "[S]")
        V.check_distribution(d0, "initial")
    return d0


def _check_policy(mdp, policy, ndim: int, batched: bool = False) -> None:
    S, A = mdp.num_states, mdp.num_actions
    if policy.ndim not in ((ndim, ndim + 1) if batched else (ndim,)) or policy.shape[-2:] != (S, A):
        doc = "[T, S, A]" if ndim == 3 else "[S, A]"
        raise ValueError(f"policy must have shape {doc} with S={S}, A={A}, got {tuple(policy.shape)}")
    if not V.is_concrete(policy):
        return
    names = ("time", "state", "action")[-ndim:]
    if not V.is_concrete(mdp.terminal, mdp.action_mask):
        V.check_finite(policy, "policy", names)
    else:
        # Rows of terminal states and of dead ends (no valid action) are never read as a
        # distribution: the forward pass keeps mass at a terminal state and drops it at a dead end.
        unread = mdp.terminal_mask | ~mdp.mask.any(-1)
        if V.policy_needs_a_look(policy, mdp.mask, unread):
            V.check_finite(policy, "policy", names)
            V.check_policy_rows(policy, V.np_mask(mdp), np.asarray(unread), names)


def _decisions(ops, d: Array, pi_as: Array) -> Array:
    """State-action mass ``[A, S]`` of the decisions taken from state mass ``d`` ``[S]``
    (action planes, ``ops = mdp.planes()``); none at terminal states (as d · 0, so that a NaN
    mass stays NaN)."""
    return d * jnp.where(ops.terminal, 0.0, pi_as)


def _step(ops, d: Array, pi_as: Array):
    d_as = _decisions(ops, d, pi_as)
    return ops.push_forward(d_as) + jnp.where(ops.terminal, d, 0.0), d_as


# Dense MDPs up to this size get a transposed copy of P for the forward pass (see
# TabularMDP.planes): it pays from a few steps on and doubles the memory while the pass runs.
_FORWARD_COPY_MAX_BYTES = 2**30
_FORWARD_COPY_MIN_STEPS = 4


def forward_scan(ops, pi_as: Array, d0: Array, out=lambda d: d):
    """The finite-horizon forward pass under ``pi_as`` ``[T, A, S, ...]``: (D ``[T + 1, ...]``,
    state-action mass ``[T, A, S, ...]``), each step's D stored as ``out(d)``. Layout-generic:
    plain or batch planes."""

    def step(d, pi_t):
        d_next, d_as = _step(ops, d, pi_t)
        return d_next, (out(d), d_as)

    d_T, (d, d_as) = jax.lax.scan(step, d0, pi_as)
    return jnp.concatenate([d, out(d_T)[None]], axis=0), d_as


def _forward_plain(mdp, policy, d0):
    copy = (isinstance(mdp, TabularMDP) and policy.shape[0] >= _FORWARD_COPY_MIN_STEPS
            and mdp.transitions.size * mdp.transitions.dtype.itemsize <= _FORWARD_COPY_MAX_BYTES)
    # The loop runs on action planes [A, S]; under one jit the two transposes cancel against those
    # of soft_value_iteration.
    d, d_as = forward_scan(mdp.planes(forward_copy=copy), jnp.swapaxes(policy, -1, -2),
                           d0.astype(policy.dtype))
    return d, jnp.swapaxes(d_as, -1, -2)


def _forward_batched(mdp, policy, d0, *, demos_batched=False):
    """:func:`_forward_plain` for M policies ``[M, T, S, A]`` and starts ``[M, S]`` on one MDP, on
    batch-innermost planes (``maxent_jax._batching``); outputs with a leading ``[M]``."""
    del demos_batched
    pi_as = jnp.transpose(policy, (1, 3, 2, 0))  # [T, A, S, M]
    # D is stored per step as [M, S] (a transpose of cache-sized rows): one transpose of the
    # whole [T + 1, S, M] afterwards ran at ~40 ns per element (a cache miss each).
    d, d_as = forward_scan(_batching.batch_planes(mdp), pi_as, _batching.innermost(d0).astype(policy.dtype),
                           out=jnp.transpose)
    return jnp.swapaxes(d, 0, 1), jnp.transpose(d_as, (3, 0, 2, 1))


def _forward_stacked(axis_size, in_batched, xs):
    """:func:`_forward_plain` for a stack of sparse dynamics, on its block-diagonal MDP
    (``maxent_jax._batching.block_diagonal``): outputs with a leading ``[M]``."""
    mdp, policy, d0 = xs
    flags = in_batched
    M = axis_size
    # [M, T, S, A] -> [T, M·S, A]: a copy of contiguous [S, A] blocks.
    pol = policy if flags[1] else jnp.broadcast_to(policy, (M,) + policy.shape)
    pol = jnp.moveaxis(pol, 0, 1).reshape((pol.shape[1], -1, pol.shape[-1]))
    d, d_as = _forward_plain(_batching.block_diagonal(mdp, flags[0], M), pol, _batching.merge_states(d0, flags[2], M))
    return _batching.split_states(d, M, 1), _batching.split_states(d_as, M, 1)


@jax.jit
def _forward(mdp, policy, d0):
    return _forward_plain(mdp, policy, d0)


def _goal_forward(mdp, policy, initial, goal, mesh):
    if goal is None:
        _check_policy(mdp, policy, 3)
        return _forward(mdp, policy, _initial(mdp, initial))
    g = _goals.check_goals(goal, mdp.num_states)
    _check_policy(mdp, policy, 3, batched=g.ndim == 1)
    if g.ndim == 0:
        return _forward(with_goal(mdp, g)[0], policy, _initial(mdp, initial))
    G = g.shape[0]
    if initial is not None and np.ndim(initial) == 2:
        d0 = jnp.stack([_initial(mdp, d) for d in initial]) if V.is_concrete(initial) else initial
        if d0.shape[0] != G:
            raise ValueError(f"initial [G, S] must have G = {G} rows (one per goal), got {d0.shape}")
    else:
        d0 = jnp.broadcast_to(_initial(mdp, initial), (G, mdp.num_states))
    pol = policy if policy.ndim == 4 else jnp.broadcast_to(policy, (G,) + policy.shape)
    if pol.shape[0] != G:
        raise ValueError(f"policy [G, T, S, A] must have G = {G} (one per goal), got {pol.shape}")
    return _goals.map_goals(lambda x: _forward(with_goal(mdp, x[0])[0], x[1], x[2]), (g, pol, d0),
                            mesh=mesh)


def state_visitation(mdp, policy, *, initial=None, goal=None, mesh=None) -> Array:
    """D[t, s] = Pr(s_t = s) for t = 0..T under a time-indexed policy.

    Args:
      mdp: ``TabularMDP`` or ``SparseMDP``.
      policy: ``[T, S, A]`` (``[G, T, S, A]`` or ``[T, S, A]`` with ``goal`` ``[G]``).
      initial: ``[S]`` start distribution (default ``mdp.initial``); ``[G, S]`` with ``goal`` ``[G]``.
      goal: None, an int (that state absorbs: mass stays there, as at terminal states) or int
        ``[G]`` (one pass per goal; the output gets a leading ``[G]`` axis), as in
        ``soft_value_iteration(..., goal=)``.
      mesh: with ``goal`` ``[G]``, a one-axis mesh to split the goals over.

    Returns:
      ``[T + 1, S]`` with ``D[0] = initial``.

    Examples:
      >>> import jax.numpy as jnp
      >>> import maxent_jax as mj
      >>> from maxent_jax.envs import gridworld
      >>> mdp = gridworld(3, slip=0.1)                 # starts uniform over the 9 states
      >>> policy = mj.soft_value_iteration(mdp, jnp.zeros(9).at[8].set(1.0), horizon=5).policy
      >>> D = mj.state_visitation(mdp, policy)
      >>> D.shape                                      # [T + 1, S]; D[0] = mdp.initial
      (6, 9)
      >>> print(" ".join(f"{float(d):.3f}" for d in D.sum(axis=1)))  # a distribution at every t
      1.000 1.000 1.000 1.000 1.000 1.000
      >>> bool(D[5, 8] > D[0, 8])                      # mass moves to the rewarded corner
      True
    """
    return _goal_forward(mdp, policy, initial, goal, mesh)[0]


def state_action_visitation(mdp, policy, *, initial=None, goal=None, mesh=None) -> Array:
    """D[t, s, a] = Pr(s_t = s, a_t = a), ``[T, S, A]`` (0 at terminal states); ``goal`` and
    ``mesh`` as in :func:`state_visitation`."""
    return _goal_forward(mdp, policy, initial, goal, mesh)[1]


@functools.partial(jax.jit, static_argnames=("tol", "max_iterations"))
def _discounted(mdp, policy, d0, discount, *, tol, max_iterations):
    """``(d [S], d_sa [S, A], converged)``; d solves d = d0 + γ P_πᵀ d to 1-norm error <= tol."""
    ops = mdp.planes()
    pi_as = policy.T

    def residual(d):
        return d0 + discount * _step(ops, d, pi_as)[0] - d

    def solve(f, x0):
        return _float_flag(_fixed_point_iterate(lambda d: f(d) + d, x0, discount, tol, max_iterations,
                                                "one"))

    d, converged = jax.lax.custom_root(
        residual, d0.astype(policy.dtype), solve,
        linear_fixed_point_solver(discount, tol, max_iterations, "one"), has_aux=True)
    return d, _decisions(ops, d, pi_as).T, jax.lax.stop_gradient(converged) > 0


def _discounted_checked(mdp, policy, initial, discount, tol, max_iterations, what):
    _check_policy(mdp, policy, 2)
    discount = jnp.asarray(discount, policy.dtype)
    out = _discounted(mdp, policy, _initial(mdp, initial), discount, tol=float(tol),
                      max_iterations=int(max_iterations))
    warn_unconverged(out[2], what, max_iterations, discount)
    return out


def discounted_occupancy(mdp, policy, *, discount, initial=None, tol=1e-7, max_iterations=100_000,
                         return_converged: bool = False):
    """d(s) = Σ_t γ^t Pr(s_t = s) under a stationary policy ``[S, A]``; sums to 1 / (1 - γ).

    Solved as the fixed point d = d0 + γ P_πᵀ d (implicit differentiation for ``jax.grad``). The
    map contracts by γ in the 1-norm, so the iteration stops when γ/(1-γ)·Σ|d_{k+1} - d_k| <= tol:
    ``tol`` bounds Σ_s |d(s) - d*(s)| (hence every entry and the total). float32 stops at rounding
    noise instead (relative error about 1e-7/(1-γ)). Hitting ``max_iterations`` first warns
    (eager calls); ``return_converged=True`` returns ``(d, converged)`` for use under jit.
    """
    d, _, converged = _discounted_checked(mdp, policy, initial, discount, tol, max_iterations,
                                          "discounted_occupancy")
    return (d, converged) if return_converged else d


def discounted_state_action_occupancy(mdp, policy, *, discount, initial=None, tol=1e-7,
                                      max_iterations=100_000, return_converged: bool = False):
    """d(s, a) = Σ_t γ^t Pr(s_t = s, a_t = a), ``[S, A]`` (0 at terminal states); ``tol``,
    ``max_iterations`` and ``return_converged`` as in :func:`discounted_occupancy`."""
    _, d_sa, converged = _discounted_checked(mdp, policy, initial, discount, tol, max_iterations,
                                             "discounted_state_action_occupancy")
    return (d_sa, converged) if return_converged else d_sa


def feature_expectations(mdp, policy, *, initial=None, discount=None, features=None) -> Array:
    """Expected feature counts ``[K]``: Σ_t Σ_{s,a} D_t(s, a) f(s, a).

    ``policy`` ``[T, S, A]`` (finite horizon) or ``[S, A]`` with ``discount`` (discounted counts).
    ``features`` defaults to ``mdp.features`` (``[S, K]`` or ``[S, A, K]``).
    """
    if features is not None and V.is_concrete(features):
        features = V.as_float(features, "features")
        V.check_features(features)
    f = mdp.state_action_features if features is None else mdp.replace(features=features).state_action_features
    if policy.ndim == 3:
        d_sa = state_action_visitation(mdp, policy, initial=initial).sum(0)
    else:
        if discount is None:
            raise ValueError("a stationary policy [S, A] needs discount= for discounted feature counts")
        d_sa = discounted_state_action_occupancy(mdp, policy, discount=discount, initial=initial)
    return jnp.einsum("sa,sak->k", d_sa, f)
