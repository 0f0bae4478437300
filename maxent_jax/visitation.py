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

from maxent_jax import _goals
from maxent_jax import _validation as V
from maxent_jax._fixed_point import fixed_point_iterate, float_flag, linear_fixed_point_solver
from maxent_jax._forward_pass import decisions, forward_plain, step_forward
from maxent_jax._forward_pass import forward_scan as forward_scan  # re-exported: importable from here
from maxent_jax.planning import warn_unconverged, with_goal

__all__ = [
    "discounted_occupancy",
    "discounted_state_action_occupancy",
    "feature_expectations",
    "state_action_visitation",
    "state_visitation",
]

Array = jax.Array


@jax.jit
def _forward(mdp, policy, d0):
    return forward_plain(mdp, policy, d0)


def _goal_forward(mdp, policy, initial, goal, mesh):
    if goal is None:
        V.check_policy(mdp, policy, 3)
        return _forward(mdp, policy, V.start_distribution(mdp, initial))
    g = _goals.check_goals(goal, mdp.num_states)
    V.check_policy(mdp, policy, 3, batched=g.ndim == 1)
    if g.ndim == 0:
        return _forward(with_goal(mdp, g)[0], policy, V.start_distribution(mdp, initial))
    G = g.shape[0]
    if initial is not None and np.ndim(initial) == 2:
        d0 = jnp.stack([V.start_distribution(mdp, d) for d in initial]) if V.is_concrete(initial) else initial
        if d0.shape[0] != G:
            raise ValueError(f"initial [G, S] must have G = {G} rows (one per goal), got {d0.shape}")
    else:
        d0 = jnp.broadcast_to(V.start_distribution(mdp, initial), (G, mdp.num_states))
    pol = policy if policy.ndim == 4 else jnp.broadcast_to(policy, (G,) + policy.shape)
    if pol.shape[0] != G:
        raise ValueError(f"policy [G, T, S, A] must have G = {G} (one per goal), got {pol.shape}")
    return _goals.map_goals(lambda x: _forward(with_goal(mdp, x[0])[0], x[1], x[2]), (g, pol, d0), mesh=mesh)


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
        return d0 + discount * step_forward(ops, d, pi_as)[0] - d

    def solve(f, x0):
        return float_flag(fixed_point_iterate(lambda d: f(d) + d, x0, discount, tol, max_iterations, "one"))

    d, converged = jax.lax.custom_root(
        residual,
        d0.astype(policy.dtype),
        solve,
        linear_fixed_point_solver(discount, tol, max_iterations, "one"),
        has_aux=True,
    )
    return d, decisions(ops, d, pi_as).T, jax.lax.stop_gradient(converged) > 0


def _discounted_checked(mdp, policy, initial, discount, tol, max_iterations, what):
    V.check_policy(mdp, policy, 2)
    discount = jnp.asarray(discount, policy.dtype)
    out = _discounted(
        mdp, policy, V.start_distribution(mdp, initial), discount, tol=float(tol), max_iterations=int(max_iterations)
    )
    warn_unconverged(out[2], what, max_iterations, discount)
    return out


def discounted_occupancy(
    mdp, policy, *, discount, initial=None, tol=1e-7, max_iterations=100_000, return_converged: bool = False
):
    """d(s) = Σ_t γ^t Pr(s_t = s) under a stationary policy ``[S, A]``; sums to 1 / (1 - γ).

    Solved as the fixed point d = d0 + γ P_πᵀ d (implicit differentiation for ``jax.grad``). The
    map contracts by γ in the 1-norm, so the iteration stops when γ/(1-γ)·Σ|d_{k+1} - d_k| <= tol:
    ``tol`` bounds Σ_s |d(s) - d*(s)| (hence every entry and the total). float32 stops at rounding
    noise instead (relative error about 1e-7/(1-γ)). Hitting ``max_iterations`` first warns
    (eager calls); ``return_converged=True`` returns ``(d, converged)`` for use under jit.
    """
    d, _, converged = _discounted_checked(mdp, policy, initial, discount, tol, max_iterations, "discounted_occupancy")
    return (d, converged) if return_converged else d


def discounted_state_action_occupancy(
    mdp, policy, *, discount, initial=None, tol=1e-7, max_iterations=100_000, return_converged: bool = False
):
    """d(s, a) = Σ_t γ^t Pr(s_t = s, a_t = a), ``[S, A]`` (0 at terminal states); ``tol``,
    ``max_iterations`` and ``return_converged`` as in :func:`discounted_occupancy`."""
    _, d_sa, converged = _discounted_checked(
        mdp, policy, initial, discount, tol, max_iterations, "discounted_state_action_occupancy"
    )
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
