"""Soft (maximum-entropy) and hard value iteration, in log space, as ``lax.scan`` recursions.

Conventions (see docs/api.md): decisions happen at t = 0..T-1 and collect r(s, a); terminal states
are absorbing and keep their boundary value V_T; ``boundary="fixed"`` sets V_T = 0,
``boundary="goal"`` sets V_T = 0 at the goals and a large finite negative elsewhere, so every path
must end in a goal; ``boundary="shortest_path"`` (MaxEnt++) sets V_T to the best total reward of any
path to a goal. The goals are the MDP's terminal states, or the one state ``goal=`` names (then the
MDP's other terminal states absorb as non-goals: under "goal" / "shortest_path" a path that ends
there has probability 0). States with no valid action that are not terminal are dead ends.
"""

from __future__ import annotations

import functools
import warnings
from typing import Literal, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import _goals
from maxent_jax import _validation as V
from maxent_jax._fixed_point import fixed_point_iterate, linear_fixed_point_solver
from maxent_jax._soft_values import SoftValues, soft_finite_plain, soft_infinite
from maxent_jax._soft_values import (  # re-exported: importable from here
    Backup as Backup,
    backup_inputs as backup_inputs,
    backward_scan as backward_scan,
    log_policy_at as log_policy_at,
    log_policy_from_next as log_policy_from_next,
    soft_backup as soft_backup,
    soft_policy_step as soft_policy_step,
    soft_value_per_action as soft_value_per_action,
)

__all__ = ["ConvergenceWarning", "SoftValues", "Values", "soft_value_iteration", "value_iteration"]

Array = jax.Array

METHODS = ("causal", "ziebart2008")
BOUNDARIES = ("fixed", "goal", "shortest_path")


class Values(NamedTuple):
    """Output of :func:`value_iteration` (hard max): one-hot ``policy``, ``q``, ``v``, and
    ``converged`` as in :class:`SoftValues`."""

    policy: Array
    q: Array
    v: Array
    converged: Array = True


class ConvergenceWarning(RuntimeWarning):
    """An infinite-horizon solve stopped at ``max_iterations`` before reaching ``tol``."""


def warn_unconverged(converged, what: str, max_iterations: int, discount) -> None:
    """Eager calls: warn when ``converged`` is a concrete False (under jit the flag is returned)."""
    if V.is_concrete(converged, discount) and not bool(np.all(np.asarray(converged))):
        warnings.warn(
            f"{what}: the infinite-horizon iteration hit max_iterations={max_iterations} before its "
            f"error bound reached tol (discount {np.asarray(discount).max():.6g}); the result is "
            "not within tol of the fixed point: raise max_iterations or tol",
            ConvergenceWarning,
            stacklevel=3,
        )


# --------------------------------------------------------------------------------------------
# Boundary checks shared by every public entry point.


def check_options(method: str, boundary: str, horizon, discount) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
    if horizon is None:
        if V.is_concrete(discount) and not float(np.max(np.asarray(discount))) < 1.0:
            raise ValueError("horizon=None (infinite horizon) needs discount < 1")
        if boundary != "fixed":
            raise ValueError(f'boundary="{boundary}" needs a finite horizon')
    elif not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) or horizon < 1:
        raise ValueError(f"horizon must be a positive int or None, got {horizon!r}")
    if V.is_concrete(discount):
        d = np.asarray(discount, dtype=np.float64)
        if not np.all(np.isfinite(d)) or np.any(d < 0) or np.any(d > 1):
            raise ValueError(f"discount must lie in [0, 1], got {discount!r}")


def check_goal_boundary(mdp, boundary: str, goal=None) -> None:
    """``boundary="goal"`` (and ``"shortest_path"``) needs somewhere to end: a terminal state of
    the MDP or a given ``goal``.

    Without either, every value is the impossible value, the policy is uniform and ``fit`` learns
    nothing, with no NaN to warn. Eager only (skipped when ``mdp.terminal`` is traced).
    """
    if boundary not in ("goal", "shortest_path") or goal is not None:
        return
    term = mdp.terminal
    if term is not None and not V.is_concrete(term):
        return
    has_goal = term is not None and np.asarray(term).reshape(-1, mdp.num_states).any(-1).all()
    if not has_goal:
        raise ValueError(
            f'boundary="{boundary}" needs a goal state: the MDP has no terminal state '
            "(give it terminal=[S] with at least one True) and no goal was given, so "
            "every path would be impossible"
        )


def reward_to_sa(mdp, reward) -> Array:
    """Broadcast a reward ``[S]`` or ``[S, A]`` to ``[S, A]`` (checked when concrete)."""
    S, A = mdp.num_states, mdp.num_actions
    if not V.is_concrete(reward):
        r = jnp.asarray(reward)
    else:
        r = V.as_float(reward, "reward")
        if r.shape not in ((S,), (S, A)):
            raise ValueError(f"reward must have shape [S] = ({S},) or [S, A] = ({S}, {A}), got {tuple(r.shape)}")
        V.check_finite(r, "reward", ("state", "action")[: r.ndim])
    if r.ndim == 1:
        r = jnp.broadcast_to(r[:, None], (S, A))
    return r


# --------------------------------------------------------------------------------------------
# Boundaries.


def boundary_values(mdp, boundary: str, dtype) -> Array:
    """V_T ``[S]`` of the reward-free boundaries: 0 ("fixed"), or 0 at terminal states and NEG
    elsewhere ("goal"; also the start of the "shortest_path" iteration)."""
    if boundary == "fixed":
        return jnp.zeros(mdp.num_states, dtype)
    return jnp.where(mdp.terminal_mask, 0.0, V.NEG).astype(dtype)


def with_goal(mdp, goal):
    """``(mdp', is_goal)`` for one destination ``goal`` (an int, possibly traced, or None).

    ``mdp'`` has ``goal`` added to its terminal (absorbing) states and ``is_goal`` ``[S]`` marks the
    goal alone; with ``goal=None`` the MDP is unchanged and its terminal states are the goals.
    Only ``terminal`` differs between goals, so a vmap over goals keeps every other leaf of the
    MDP unbatched.
    """
    if goal is None:
        return mdp, mdp.terminal_mask
    is_goal = jnp.arange(mdp.num_states) == goal
    return mdp.replace(terminal=mdp.terminal_mask | is_goal), is_goal


def shortest_path_values(mdp, r_sa, discount, is_goal, *, max_iterations: int) -> Array:
    """MaxEnt++'s boundary ``[S]``: the best (hard-max) total reward of any path to a goal.

    Hard value iteration to the goal (Bellman-Ford: V_k = the best path of at most k steps) from
    V_0 = 0 at ``is_goal`` and NEG elsewhere; terminal non-goal states keep NEG. It stops when
    no value changes (exactly: the hard max repeats its arithmetic), after at most
    ``max_iterations`` sweeps, and undiscounted after at most S + 1: a best path without a
    positive cycle is a simple path of at most S - 1 moves, so by then the values have stopped
    changing unless a cycle of positive reward makes them grow without bound. NEG where no goal
    is reachable. Rewards must not form a positive cycle (the best path would be unbounded; the
    values returned are then those of the last sweep, meaningless). A line search that tries
    negative route costs creates such cycles: the cap keeps that trial point at S + 1 sweeps
    (docs/routing.md, "The H = 2 outlier, found").

    Differentiated, not under ``stop_gradient``: with a finite horizon the likelihood depends on
    the reward through this boundary (RHIP with H = 1 has almost all its dependence here), and
    the gradient of a best-path value is the feature count of the best path (envelope theorem).
    ``lax.custom_root`` gives it by implicit differentiation: the tangent system is solved by
    iterating the greedy policy's transition map, which is nilpotent when greedy paths reach
    the goal, so it ends after as many iterations as the longest best path has moves.
    """
    v_goal = jnp.where(is_goal, 0.0, V.NEG).astype(r_sa.dtype)
    # Undiscounted, S + 1 sweeps settle every best path (see above), and S + 1 iterations solve
    # the tangent system (the greedy map is nilpotent of order <= S); discounted, the iteration
    # converges geometrically and only max_iterations bounds it.
    cap = jnp.where(
        jnp.min(jnp.asarray(discount)) >= 1.0, min(int(max_iterations), int(mdp.num_states) + 1), int(max_iterations)
    )

    def bellman(v):
        return _hard_backup(mdp, r_sa, v, discount, v_goal)[1]

    # The sweeps stop when no value changes: the hard max repeats its arithmetic exactly, and a
    # value that goes from NEG to finite is a change (fixed_point_iterate's norm ignores entries
    # beyond 1e29, so it would stop after one sweep). The tangent iteration, which computes
    # (J x - x) + x and can wobble in the last bits, stops at fixed_point_iterate's rounding
    # floor (an exact-repeat rule ran it to max_iterations: 180 ms per goal on the DRT map).
    # A sweep is the Bellman backup itself, not f(v) + v: (b - v) + v rounds to 0 where v is
    # still NEG, which let states enter above their best path (custom_root differentiates
    # through the residual, never through this solve).
    def solve(f, v0):
        del f

        def cond(c):
            k, _, changed = c
            return changed & (k < cap)

        def body(c):
            k, v, _ = c
            v_new = bellman(v)
            # NaN != NaN: a NaN value that repeats is no change (it would run the sweeps to the cap)
            return k + 1, v_new, jnp.any((v_new != v) & ~(jnp.isnan(v_new) & jnp.isnan(v)))

        return jax.lax.while_loop(cond, body, (jnp.array(0), v0, jnp.array(True)))[1]

    return jax.lax.custom_root(lambda v: bellman(v) - v, v_goal, solve, linear_fixed_point_solver(discount, 0.0, cap))


def goal_boundary(mdp, r_sa, discount, boundary: str, goal, *, max_iterations: int = 10_000):
    """``(mdp', v_T)``: the MDP with ``goal`` absorbing (see :func:`with_goal`) and the boundary
    values ``[S]``; terminal states keep v_T for all t (NEG at non-goal ones under "goal" and
    "shortest_path")."""
    mdp, is_goal = with_goal(mdp, goal)
    if boundary == "fixed":
        return mdp, jnp.zeros(mdp.num_states, r_sa.dtype)
    if boundary == "goal":
        return mdp, jnp.where(is_goal, 0.0, V.NEG).astype(r_sa.dtype)
    return mdp, shortest_path_values(mdp, r_sa, discount, is_goal, max_iterations=max_iterations)


# --------------------------------------------------------------------------------------------
# Soft value iteration.


@functools.partial(jax.jit, static_argnames=("horizon", "method", "boundary", "max_iterations"))
def _soft_finite(mdp, r_sa, discount, goal=None, *, horizon, method, boundary, max_iterations=10_000) -> SoftValues:
    mdp, v_T = goal_boundary(mdp, r_sa, discount, boundary, goal, max_iterations=max_iterations)
    return soft_finite_plain(mdp, r_sa, discount, v_T, horizon=horizon, method=method)


def soft_value_iteration(
    mdp,
    reward,
    *,
    horizon: Optional[int],
    discount=1.0,
    method: Literal["causal", "ziebart2008"] = "causal",
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    tol: float = 1e-6,
    max_iterations: int = 10_000,
    goal=None,
    mesh=None,
) -> SoftValues:
    """Soft value iteration in log space.

    Args:
      mdp: ``TabularMDP`` or ``SparseMDP``.
      reward: ``[S]`` or ``[S, A]``.
      horizon: T (static) or None for the infinite-horizon fixed point (needs ``discount < 1``).
      discount: γ in [0, 1] (an array leaf: it can be vmapped or differentiated).
      method: ``"causal"`` (Ziebart 2010: Q = r + γ Σ P V') or ``"ziebart2008"`` (log Z_{s,a} =
        r + γ log Σ P Z'; exact for deterministic dynamics, for stochastic dynamics the seed's
        approximation, which lets the agent pick its outcome optimistically).
      boundary: ``"fixed"`` (V_T = 0), ``"goal"`` (paths must end in a goal) or
        ``"shortest_path"`` (MaxEnt++: V_T = the best total reward of any path to a goal, see
        :func:`shortest_path_values`).
      tol: infinite horizon: bound on the max-norm error of the returned ``v`` (static). The
        iteration stops when γ/(1-γ)·max|V_{k+1} - V_k| <= tol, which bounds |V - V*| by the
        contraction argument; about log(|V|(1-γ)/tol) / (1-γ) iterations. In float32 the iteration
        stops earlier, at rounding noise (steps of a few ulps of |V|): the error is then about
        1e-7·|V|/(1-γ), whatever ``tol`` says.
      max_iterations: cap on the iterations (static); reaching it before ``tol`` sets
        ``converged=False`` in the result and, for an eager call, warns (``ConvergenceWarning``).
        It also bounds the sweeps of the shortest-path boundary (undiscounted, S + 1 bound them too).
      goal: None (the goals are the MDP's terminal states), an int (that state is the only goal;
        the MDP's other terminal states absorb without being goals), or int ``[G]`` (one pass per
        goal, vmapped: every output gets a leading ``[G]`` axis).
      mesh: with ``goal`` ``[G]``, a one-axis ``jax.sharding.Mesh`` to split the goals over.

    Returns:
      :class:`SoftValues`.

    Examples:
      >>> import jax.numpy as jnp
      >>> import maxent_jax as mj
      >>> from maxent_jax.envs import gridworld
      >>> mdp = gridworld(3, slip=0.1)                 # 9 states, actions up, right, down, left
      >>> reward = jnp.zeros(9).at[8].set(1.0)         # reward in the bottom-right corner
      >>> sv = mj.soft_value_iteration(mdp, reward, horizon=5)
      >>> sv.policy.shape, sv.v.shape                  # [T, S, A], [T + 1, S]
      ((5, 9, 4), (6, 9))
      >>> print(f"{float(sv.policy[0, 5].sum()):.3f}")  # each row is a distribution over actions
      1.000
      >>> int(sv.policy[0, 5].argmax())                # from (1, 2) the likeliest move is down
      2
      >>> stationary = mj.soft_value_iteration(mdp, reward, horizon=None, discount=0.9)
      >>> stationary.policy.shape, stationary.v.shape, bool(stationary.converged)
      ((9, 4), (9,), True)
    """
    check_options(method, boundary, horizon, discount)
    check_goal_boundary(mdp, boundary, goal)
    r_sa = reward_to_sa(mdp, reward)
    discount = jnp.asarray(discount, r_sa.dtype)
    if horizon is None:

        def one(g):
            return soft_infinite(
                with_goal(mdp, g)[0], r_sa, discount, method=method, tol=float(tol), max_iterations=int(max_iterations)
            )
    else:

        def one(g):
            return _soft_finite(
                mdp,
                r_sa,
                discount,
                g,
                horizon=int(horizon),
                method=method,
                boundary=boundary,
                max_iterations=int(max_iterations),
            )

    out = _goals.for_each_goal(one, goal, mdp.num_states, mesh=mesh)
    if horizon is None:
        warn_unconverged(out.converged, "soft_value_iteration", max_iterations, discount)
    return out


# --------------------------------------------------------------------------------------------
# Hard value iteration (baselines, expected value difference).


def _hard_backup(mdp, r_sa, v_next, discount, v_terminal=0.0):
    q = r_sa + discount * mdp.expected_next(v_next)
    q = jnp.where(~mdp.mask | (q <= V.IMPOSSIBLE), V.NEG, q)  # a NaN stays NaN (as in soft_backup)
    v = jnp.where(mdp.terminal_mask, v_terminal, q.max(-1))
    return q, v


def _greedy(mdp, q):
    ops = mdp.planes()
    x = jnp.where(ops.policy_mask.T, q, -jnp.inf)
    a = jnp.argmax(x, axis=-1)
    policy = jax.nn.one_hot(a, q.shape[-1], dtype=q.dtype)
    # argmax picks some action from a NaN row; the policy of NaN values is NaN
    policy = jnp.where(jnp.isnan(x).any(-1, keepdims=True), jnp.nan, policy)
    return jnp.where(ops.dead_end[:, None], 0.0, policy)


@functools.partial(jax.jit, static_argnames=("horizon", "boundary", "tol", "max_iterations"))
def _hard(mdp, r_sa, discount, goal=None, *, horizon, boundary, tol, max_iterations) -> Values:
    if horizon is None:
        mdp = with_goal(mdp, goal)[0]
        v, converged = fixed_point_iterate(
            lambda v: _hard_backup(mdp, r_sa, v, discount)[1],
            jnp.zeros(mdp.num_states, r_sa.dtype),
            discount,
            tol,
            max_iterations,
        )
        q, v = _hard_backup(mdp, r_sa, v, discount)
        return Values(_greedy(mdp, q), q, v, converged)
    mdp, v_T = goal_boundary(mdp, r_sa, discount, boundary, goal, max_iterations=max_iterations)

    def step(v_next, _):
        q, v = _hard_backup(mdp, r_sa, v_next, discount, v_T)
        return v, (q, v)

    _, (q, v) = jax.lax.scan(step, v_T, None, length=horizon, reverse=True)
    policy = jax.vmap(lambda qt: _greedy(mdp, qt))(q)
    return Values(policy, q, jnp.concatenate([v, v_T[None]], axis=0), jnp.array(True))


def value_iteration(
    mdp,
    reward,
    *,
    horizon: Optional[int],
    discount=1.0,
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    tol: float = 1e-6,
    max_iterations: int = 10_000,
    goal=None,
    mesh=None,
) -> Values:
    """Hard-max value iteration: ``Values(policy, q, v, converged)`` with a one-hot (ties: lowest
    index) policy (all zero at dead ends).

    Shapes, ``tol``, ``max_iterations``, ``boundary``, ``goal`` and ``mesh`` as in
    :func:`soft_value_iteration`.
    """
    check_options("causal", boundary, horizon, discount)
    check_goal_boundary(mdp, boundary, goal)
    r_sa = reward_to_sa(mdp, reward)
    discount = jnp.asarray(discount, r_sa.dtype)

    def one(g):
        return _hard(
            mdp,
            r_sa,
            discount,
            g,
            horizon=None if horizon is None else int(horizon),
            boundary=boundary,
            tol=float(tol),
            max_iterations=int(max_iterations),
        )

    out = _goals.for_each_goal(one, goal, mdp.num_states, mesh=mesh)
    if horizon is None:
        warn_unconverged(out.converged, "value_iteration", max_iterations, discount)
    return out
