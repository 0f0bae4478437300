"""Soft (maximum-entropy) and hard value iteration, in log space, as ``lax.scan`` recursions.

Conventions (see docs/api.md): decisions happen at t = 0..T-1 and collect r(s, a); terminal states
are absorbing with V = 0; ``boundary="fixed"`` sets V_T = 0, ``boundary="goal"`` sets V_T = 0 at
terminal states and a large finite negative elsewhere, so every path must end in a goal.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import _validation as V
from maxent_jax.mdp import log_softmax_last, logsumexp_last

Array = jax.Array

METHODS = ("causal", "ziebart2008")
BOUNDARIES = ("fixed", "goal")


class SoftValues(NamedTuple):
    """Output of :func:`soft_value_iteration`.

    Finite horizon T: ``policy``, ``log_policy``, ``q`` are ``[T, S, A]`` (time-indexed, t = 0..T-1)
    and ``v`` is ``[T + 1, S]`` (row T is the boundary). Infinite horizon: ``[S, A]`` and ``[S]``.
    ``q`` and ``v`` are log-space: for ``ziebart2008`` they are log Z_{s,a} and log Z_s.
    """

    policy: Array
    log_policy: Array
    q: Array
    v: Array


class Values(NamedTuple):
    """Output of :func:`value_iteration` (hard max): one-hot ``policy``, ``q``, ``v``."""

    policy: Array
    q: Array
    v: Array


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
        if boundary == "goal":
            raise ValueError('boundary="goal" needs a finite horizon')
    elif not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) or horizon < 1:
        raise ValueError(f"horizon must be a positive int or None, got {horizon!r}")
    if V.is_concrete(discount):
        d = np.asarray(discount, dtype=np.float64)
        if not np.all(np.isfinite(d)) or np.any(d < 0) or np.any(d > 1):
            raise ValueError(f"discount must lie in [0, 1], got {discount!r}")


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
# One backup.


def _policy_mask(mdp) -> Array:
    """Actions a policy may put mass on: the valid ones, or all of them at action-less states."""
    mask = mdp.mask
    return jnp.where(mask.any(-1, keepdims=True), mask, True)


def soft_backup(mdp, r_sa: Array, v_next: Array, discount, method: str):
    """Q ``[S, A]`` and V ``[S]`` from V_{t+1} ``[S]``: one step of the soft Bellman recursion."""
    if method == "causal":
        cont = mdp.expected_next(v_next)
    else:
        cont = mdp.log_expected_next(v_next)
    q = r_sa + discount * cont
    q = jnp.where(mdp.mask & (q > V.IMPOSSIBLE), q, V.NEG)
    v = logsumexp_last(q)  # unrolled over the few actions: XLA:CPU reduces short minor axes slowly
    v = jnp.where(mdp.terminal_mask, 0.0, v)
    return q, v


def log_policy_from(mdp, q: Array, v: Array) -> Array:
    """log π(a|s) = Q - V on valid actions, uniform at terminal states, NEG on masked actions."""
    pmask = _policy_mask(mdp)
    n_valid = pmask.sum(-1, keepdims=True).astype(q.dtype)
    uniform = -jnp.log(n_valid)
    del v  # log_softmax(q) is v-consistent and keeps its precision when |q| is large in float32
    # Masked entries are -inf inside the softmax (every row keeps one valid entry, so no NaN) so
    # that states from which every action is impossible get a uniform policy over valid actions.
    lp = log_softmax_last(jnp.where(pmask, q, -jnp.inf))
    lp = jnp.where(mdp.terminal_mask[:, None], uniform, lp)
    return jnp.where(pmask, lp, V.NEG)


def boundary_values(mdp, boundary: str, dtype) -> Array:
    if boundary == "fixed":
        return jnp.zeros(mdp.num_states, dtype)
    return jnp.where(mdp.terminal_mask, 0.0, V.NEG).astype(dtype)


# --------------------------------------------------------------------------------------------
# Soft value iteration.


@functools.partial(jax.jit, static_argnames=("horizon", "method", "boundary"))
def _soft_finite(mdp, r_sa, discount, *, horizon, method, boundary) -> SoftValues:
    v_T = boundary_values(mdp, boundary, r_sa.dtype)

    def step(v_next, _):
        q, v = soft_backup(mdp, r_sa, v_next, discount, method)
        return v, (q, v)

    _, (q, v) = jax.lax.scan(step, v_T, None, length=horizon, reverse=True)
    log_pi = jax.vmap(lambda qt, vt: log_policy_from(mdp, qt, vt))(q, v)
    v = jnp.concatenate([v, v_T[None]], axis=0)
    return SoftValues(jnp.exp(log_pi), log_pi, q, v)


def _fixed_point_iterate(step, x0, tol, max_iterations):
    """Iterate ``x <- step(x)`` until max|Δx| <= tol·(1 + max|x|) or ``max_iterations``."""

    def cond(c):
        k, _, err = c
        return (err > 0) & (k < max_iterations)

    def body(c):
        k, x, _ = c
        x_new = step(x)
        scale = 1.0 + jnp.max(jnp.abs(jnp.where(jnp.abs(x_new) < 1e29, x_new, 0.0)))
        delta = jnp.max(jnp.abs(x_new - x))
        return k + 1, x_new, jnp.where(delta > tol * scale, delta, 0.0)

    init = (jnp.array(0), x0, jnp.array(jnp.inf, x0.dtype))
    return jax.lax.while_loop(cond, body, init)[1]


def linear_fixed_point_solver(tol, max_iterations):
    """``tangent_solve`` for ``lax.custom_root`` on a residual f(x) = F(x) - x with F a contraction.

    Solves g(x) = (J - I) x = y by iterating x <- J x - y (spectral radius of J ≤ the discount), and
    wraps it in ``lax.custom_linear_solve`` so reverse mode solves the transposed system the same
    way instead of differentiating through a ``while_loop``.
    """

    def iterate(matvec, b):
        return _fixed_point_iterate(lambda x: matvec(x) + x - b, jnp.zeros_like(b), tol, max_iterations)

    def tangent_solve(g, y):
        return jax.lax.custom_linear_solve(g, y, solve=iterate, transpose_solve=iterate)

    return tangent_solve


@functools.partial(jax.jit, static_argnames=("method", "tol", "max_iterations"))
def _soft_infinite(mdp, r_sa, discount, *, method, tol, max_iterations) -> SoftValues:
    def bellman(v):
        return soft_backup(mdp, r_sa, v, discount, method)[1]

    def residual(v):
        return bellman(v) - v

    def solve(f, v0):
        return _fixed_point_iterate(lambda v: f(v) + v, v0, tol, max_iterations)

    v0 = jnp.zeros(mdp.num_states, r_sa.dtype)
    v = jax.lax.custom_root(residual, v0, solve, linear_fixed_point_solver(tol, max_iterations))
    # One more backup so that v = logsumexp(q) exactly and the policy rows sum to 1.
    q, v = soft_backup(mdp, r_sa, v, discount, method)
    log_pi = log_policy_from(mdp, q, v)
    return SoftValues(jnp.exp(log_pi), log_pi, q, v)


def soft_value_iteration(
    mdp,
    reward,
    *,
    horizon: Optional[int],
    discount=1.0,
    method: str = "causal",
    boundary: str = "fixed",
    tol: float = 1e-6,
    max_iterations: int = 10_000,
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
      boundary: ``"fixed"`` (V_T = 0) or ``"goal"`` (paths must end in a terminal state).
      tol, max_iterations: stopping rule of the infinite-horizon iteration (static).

    Returns:
      :class:`SoftValues`.
    """
    check_options(method, boundary, horizon, discount)
    r_sa = reward_to_sa(mdp, reward)
    discount = jnp.asarray(discount, r_sa.dtype)
    if horizon is None:
        return _soft_infinite(mdp, r_sa, discount, method=method, tol=float(tol),
                              max_iterations=int(max_iterations))
    return _soft_finite(mdp, r_sa, discount, horizon=int(horizon), method=method, boundary=boundary)


# --------------------------------------------------------------------------------------------
# Hard value iteration (baselines, expected value difference).


def _hard_backup(mdp, r_sa, v_next, discount):
    q = r_sa + discount * mdp.expected_next(v_next)
    q = jnp.where(mdp.mask & (q > V.IMPOSSIBLE), q, V.NEG)
    v = jnp.where(mdp.terminal_mask, 0.0, q.max(-1))
    return q, v


def _greedy(mdp, q):
    pmask = _policy_mask(mdp)
    a = jnp.argmax(jnp.where(pmask, q, -jnp.inf), axis=-1)
    return jax.nn.one_hot(a, q.shape[-1], dtype=q.dtype)


@functools.partial(jax.jit, static_argnames=("horizon", "boundary", "tol", "max_iterations"))
def _hard(mdp, r_sa, discount, *, horizon, boundary, tol, max_iterations) -> Values:
    if horizon is None:
        v = _fixed_point_iterate(lambda v: _hard_backup(mdp, r_sa, v, discount)[1],
                                 jnp.zeros(mdp.num_states, r_sa.dtype), tol, max_iterations)
        q, _ = _hard_backup(mdp, r_sa, v, discount)
        return Values(_greedy(mdp, q), q, v)
    v_T = boundary_values(mdp, boundary, r_sa.dtype)

    def step(v_next, _):
        q, v = _hard_backup(mdp, r_sa, v_next, discount)
        return v, (q, v)

    _, (q, v) = jax.lax.scan(step, v_T, None, length=horizon, reverse=True)
    policy = jax.vmap(lambda qt: _greedy(mdp, qt))(q)
    return Values(policy, q, jnp.concatenate([v, v_T[None]], axis=0))


def value_iteration(
    mdp,
    reward,
    *,
    horizon: Optional[int],
    discount=1.0,
    boundary: str = "fixed",
    tol: float = 1e-6,
    max_iterations: int = 10_000,
) -> Values:
    """Hard-max value iteration: ``Values(policy, q, v)`` with a one-hot (ties: lowest index) policy.

    Shapes as in :func:`soft_value_iteration`.
    """
    check_options("causal", boundary, horizon, discount)
    r_sa = reward_to_sa(mdp, reward)
    discount = jnp.asarray(discount, r_sa.dtype)
    return _hard(mdp, r_sa, discount, horizon=None if horizon is None else int(horizon),
                 boundary=boundary, tol=float(tol), max_iterations=int(max_iterations))
