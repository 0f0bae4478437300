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
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import _backup, _kernels, _batching
from maxent_jax import _goals
from maxent_jax import _validation as V
from maxent_jax.mdp import _SparsePlanes, max_exps_and_total

__all__ = ["ConvergenceWarning", "SoftValues", "Values", "soft_value_iteration", "value_iteration"]

Array = jax.Array

METHODS = ("causal", "ziebart2008")
BOUNDARIES = ("fixed", "goal", "shortest_path")


class SoftValues(NamedTuple):
    """Output of :func:`soft_value_iteration`.

    Finite horizon T: ``policy``, ``log_policy``, ``q`` are ``[T, S, A]`` (time-indexed, t = 0..T-1)
    and ``v`` is ``[T + 1, S]`` (row T is the boundary). Infinite horizon: ``[S, A]`` and ``[S]``.
    ``q`` and ``v`` are log-space: for ``ziebart2008`` they are log Z_{s,a} and log Z_s.
    ``converged`` (bool ``[]``, last so that the first four fields unpack as before): False when
    the infinite-horizon iteration stopped at ``max_iterations`` before its error bound reached
    ``tol``; always True for a finite horizon.
    """

    policy: Array
    log_policy: Array
    q: Array
    v: Array
    converged: Array = True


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
            ConvergenceWarning, stacklevel=3)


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
        raise ValueError(f'boundary="{boundary}" needs a goal state: the MDP has no terminal state '
                         '(give it terminal=[S] with at least one True) and no goal was given, so '
                         'every path would be impossible')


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


class Backup(NamedTuple):
    """One soft Bellman backup on action planes: ``q``, ``policy``, ``log_policy`` ``[A, S]``;
    ``v``, ``q_max`` (max of q over the policy's actions) and ``log_total`` (log Σ_a exp(q - q_max))
    ``[S]``, so that log π = (q - q_max) - log_total at non-terminal states."""

    q: Array
    v: Array
    policy: Array
    log_policy: Array
    q_max: Array
    log_total: Array


def backup_inputs(ops, r_as: Array, discount, method: str):
    """The part of a soft backup that is the same at every step, computed once outside a backward
    scan so that the masks and log-probabilities are not read again at every step: the reward
    ``r_as`` ``[A, S]`` plus the discounted constant part of the continuation (log P for one
    successor per action), NEG at impossible actions; a list of A arrays ``[S]`` when
    ``ops.per_action``, else planes ``[A, S]``."""
    offsets = ops.continuation_offsets(method)
    if offsets is not None:
        r_as = r_as + discount * jnp.stack(offsets)
    reward = jnp.where(ops.mask, r_as, V.NEG).astype(r_as.dtype)
    if ops.per_action:
        return [reward[a] for a in range(ops.num_actions)]
    return reward


def _q_values(reward, cont, discount):
    """Q = reward + discount · continuation, NEG where impossible: at masked actions (reward
    NEG) and where the action leads only to impossible values (Q <= IMPOSSIBLE). Per action
    (lists) or on planes (arrays). Only Q <= IMPOSSIBLE is snapped: a NaN (from a NaN or an
    inf - inf in the inputs) stays NaN, as jnp arithmetic would carry it."""
    if not isinstance(reward, list):
        q = reward + discount * cont
        return jnp.where(q <= V.IMPOSSIBLE, V.NEG, q)
    out = []
    for r, c in zip(reward, cont):
        q = r + discount * c
        out.append(jnp.where(q <= V.IMPOSSIBLE, V.NEG, q))
    return out


def _max_exps_and_total(xs):
    """:func:`maxent_jax.mdp.max_exps_and_total` over the actions of ``xs``: a list of per-action
    arrays (exps a list), or planes ``[A, ...]`` (exps planes). m is finite: every state keeps
    one policy action, NEG at worst."""
    if isinstance(xs, list):
        return max_exps_and_total(xs)
    m, exps, total = max_exps_and_total([xs[a] for a in range(xs.shape[0])])
    return m, jnp.stack(exps), total


def soft_backup(ops, r_as: Array, v_next: Array, discount, method: str, v_terminal=0.0,
                inputs=None) -> Backup:
    """One step of the soft Bellman recursion from V_{t+1} ``[S]``, on action planes
    (``ops = mdp.planes()``, ``r_as`` = the reward ``[A, S]``; ``inputs``: its
    :func:`backup_inputs`, computed here when not given).

    V = logsumexp of Q over the valid actions (``v_terminal``, a scalar or ``[S]``, at terminal
    states: they absorb and keep their boundary value); π = softmax of Q over them, uniform at
    terminal states, 0 (log: NEG) on masked actions and at dead ends. V and π share one exp per
    (s, a); under jit whatever the caller does not use is never computed. The work is per action
    (one array ``[S]`` each, see ``Planes.continuations``) when ``ops.per_action`` (large MDPs);
    the planes ``[A, S]`` of Q and π are then stacked only for callers that use them.
    """
    if inputs is None:
        inputs = backup_inputs(ops, r_as, discount, method)
    # Masked entries are -inf inside the softmax: every state keeps one policy action, so m is
    # finite (NEG at worst) and no NaN appears; states from which every action is impossible get
    # a uniform policy over their valid actions.
    cont = ops.continuations(v_next, method) if ops.per_action else ops.continuation_planes(v_next, method)
    q = _q_values(inputs, cont, discount)
    pmask = ops.policy_mask
    if ops.per_action:
        xs = [jnp.where(pmask[a], q_a, -jnp.inf) for a, q_a in enumerate(q)]
    else:
        xs = jnp.where(pmask, q, -jnp.inf)
    m, es, total = _max_exps_and_total(xs)
    x = jnp.stack(xs) if ops.per_action else xs
    q = jnp.stack(q) if ops.per_action else q
    e = jnp.stack(es) if ops.per_action else es
    v, pi, log_pi, log_total = _backup.softmax_policy(x, m, e, total, pmask, ops.terminal, ops.dead_end, v_terminal)
    return Backup(q, v, pi, log_pi, m, log_total)


def soft_value_per_action(ops, inputs, discount, method: str, v_terminal=0.0):
    """``v_next -> soft_backup(ops, ..., v_next, ...).v``, the value of the backup alone, as a
    function whose forward and reverse steps are one native loop each on CPU
    (``maxent_jax/_backup.py``), for a sparse MDP whose backups run per action (``inputs``: its
    :func:`backup_inputs`, one array ``[S]`` per action) or, where the kernels take its sizes on
    CPU, on stacked planes (``inputs`` ``[A, S]``): plain planes (values ``[S]``), or batch
    planes of G columns sharing the reward and the discount (values ``[S, G]``: the destinations
    of a goal chunk, ``inputs`` ``[S, 1]`` each); None where that does not apply (stacked
    planes, a dense MDP, ``ziebart2008`` with several successors per action, a reward or
    discount per column), which keeps ``soft_backup``.

    Why: the backward scans of the likelihood keep only V of each step, and XLA:CPU ran reverse
    mode of the jnp backup as ~17 loops over the states per step (benchmarks/HISTORY.md)."""
    batch = type(ops) is _batching._SparseBatchPlanes
    if not (batch or type(ops) is _SparsePlanes):
        return None
    succ = ops.successors
    causal = method == "causal"
    if not causal and succ.shape[0] != 1:
        return None
    if not ops.per_action and not (_kernels.available()
                                   and _backup.kernels_cover(ops.num_actions, succ.shape[0], method)):
        return None  # the planes' jnp backup, which XLA runs faster than the primitive's jnp lowering
    reward = jnp.stack(inputs) if isinstance(inputs, list) else inputs
    S, dtype = ops.num_states, reward.dtype
    d = jnp.asarray(discount, dtype)
    v_T = jnp.asarray(v_terminal, dtype)
    pmask, terminal = ops.policy_mask, ops.terminal
    if batch:
        if reward.shape[-1] != 1 or d.ndim != 0 or v_T.ndim != 2 or terminal.shape not in ((S, 1), v_T.shape):
            return None
        reward, pmask = reward[..., 0], pmask[..., 0]
        terminal = terminal[:, 0] if terminal.shape[-1] == 1 else terminal
    else:
        if d.ndim > 1 or d.size not in (1, S) or v_T.ndim > 1:
            return None
        v_T = jnp.broadcast_to(v_T, (S,))
    d = jnp.reshape(d, (-1,))
    succ, prob = succ.astype(jnp.int32), ops.probabilities.astype(dtype)

    def value(v_next):
        return _backup.soft_value(v_next, reward, d, v_T, succ, prob, pmask, terminal, causal)

    return value


def soft_policy_step(ops, r_as: Array, discount, method: str, v_terminal):
    """``v_next -> Backup`` of :func:`soft_backup` without ``q_max`` and ``log_total`` (None), with
    V, π and log π from one native loop on CPU (``maxent_jax/_backup.py``, ``soft_policy``) and
    Q from jnp (computed only where the caller uses it), for plain sparse planes (values and
    ``v_terminal`` ``[S]``, the discount a scalar or ``[S]``) of sizes the kernels take, on CPU;
    None elsewhere (batch or dense planes, another backend), which keeps ``soft_backup``. With the
    kernels off or not built the primitive lowers to its jnp definition, the same arithmetic."""
    if type(ops) is not _SparsePlanes:
        return None
    causal = method == "causal"
    succ = ops.successors
    S = ops.num_states
    if not _backup.kernels_cover(ops.num_actions, succ.shape[0], method):
        return None
    d = jnp.asarray(discount, r_as.dtype)
    v_T = jnp.asarray(v_terminal, r_as.dtype)
    if d.ndim > 1 or d.size not in (1, S) or v_T.shape != (S,):
        return None
    inputs = backup_inputs(ops, r_as, discount, method)
    reward = jnp.stack(inputs) if ops.per_action else inputs
    args = (reward, jnp.reshape(d, (-1,)), v_T, succ.astype(jnp.int32), ops.probabilities.astype(r_as.dtype),
            ops.policy_mask, ops.terminal, ops.dead_end)

    def step(v_next):
        v, pi, log_pi = _backup.soft_policy(v_next, *args, causal)
        cont = ops.continuations(v_next, method) if ops.per_action else ops.continuation_planes(v_next, method)
        q = _q_values(inputs, cont, discount)
        return Backup(jnp.stack(q) if ops.per_action else q, v, pi, log_pi, None, None)

    return step


def log_policy_at(ops, b: Backup, s: Array, a: Array) -> Array:
    """``b.log_policy[a, s]`` for index arrays ``s``, ``a`` ``[N]``, without the ``[A, S]`` plane.

    The log-likelihood needs log π only at the demonstrated (s, a); gathering the pieces keeps its
    reverse pass to N-element scatters instead of reductions over every state.
    """
    valid = ops.policy_mask[a, s] & ~ops.dead_end[s]
    n_valid = ops.policy_mask[:, s].sum(0).astype(b.q.dtype)
    lp = (jnp.where(valid, b.q[a, s], -jnp.inf) - b.q_max[s]) - b.log_total[s]
    lp = jnp.where(ops.terminal[s], -jnp.log(n_valid), lp)
    return jnp.where(valid, lp, V.NEG)


def _at_states(x: Array, s: Array) -> Array:
    """``x`` ``[S, ...]`` at the states ``s``: shared states ``[N]`` give ``x[s]``; per-column
    states ``[N, M]`` of batch planes (``x`` ``[S, M]``, or ``[S, 1]`` shared by the batch) give
    ``[N, M]``, column m at ``s[:, m]``."""
    if s.ndim == 1 or x.ndim == 1:
        return x[s]
    return x[s, jnp.arange(s.shape[-1]) if x.shape[-1] != 1 else 0]


def log_policy_from_next(ops, inputs, v_next: Array, discount, s: Array, a: Array,
                         method: str) -> Array:
    """``log_policy_at(ops, soft_backup(...), s, a)``, the backup from ``v_next`` (with
    ``inputs``, its :func:`backup_inputs`), computed at the N states ``s`` only: Q of all A
    actions there from ``v_next``, then their log-softmax.

    Why: a backward scan that scores the demonstrated (s, a) this way keeps nothing of a step
    but V, and XLA:CPU runs the step as one loop over states (the likelihood uses it for
    MDPs whose backups run per action; its program is larger to compile than
    :func:`log_policy_at`'s, which small MDPs keep). Layout-generic: plain planes (``v_next``
    ``[S]``; ``discount`` a scalar or ``[S]``, one per state), batch planes with shared states
    (``v_next`` ``[S, M]``, ``s``, ``a`` ``[N]``, ``discount`` a scalar or ``[M]``; returns
    ``[N, M]``), or batch planes with each element's own states (``s``, ``a`` ``[N, M]``: column
    m of ``v_next`` scored at ``s[:, m]``; ``discount`` a scalar; returns ``[N, M]``)."""
    per_state = jnp.ndim(discount) == 1 and jnp.ndim(v_next) == 1
    d = discount[s] if per_state else discount
    A = ops.num_actions
    reward = inputs if isinstance(inputs, list) else [inputs[k] for k in range(A)]
    q = _q_values([_at_states(r, s) for r in reward],
                  [ops.continuation_at(v_next, s, jnp.full(s.shape, k), method) for k in range(A)], d)
    mask = [_at_states(ops.policy_mask[k], s) for k in range(A)]
    xs = [jnp.where(mask[k], q_k, -jnp.inf) for k, q_k in enumerate(q)]
    m, _, total = _max_exps_and_total(xs)
    q_a, valid = q[0], mask[0]
    expand = lambda x: x.reshape(x.shape + (1,) * (q_a.ndim - a.ndim))  # noqa: E731
    for k in range(1, A):
        q_a = jnp.where(expand(a == k), q[k], q_a)
        valid = jnp.where(expand(a == k), mask[k], valid)
    valid = valid & ~_at_states(ops.dead_end, s)
    n_valid = sum(x.astype(q_a.dtype) for x in mask)
    lp = (jnp.where(valid, q_a, -jnp.inf) - m) - jnp.log(total)
    lp = jnp.where(_at_states(ops.terminal, s), -jnp.log(n_valid), lp)
    return jnp.where(valid, lp, V.NEG)


def _swap(x: Array) -> Array:
    """``[..., A, S]`` planes <-> ``[..., S, A]`` (the public layout)."""
    return jnp.swapaxes(x, -1, -2)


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
    cap = jnp.where(jnp.min(jnp.asarray(discount)) >= 1.0,
                    min(int(max_iterations), int(mdp.num_states) + 1), int(max_iterations))

    def bellman(v):
        return _hard_backup(mdp, r_sa, v, discount, v_goal)[1]

    # The sweeps stop when no value changes: the hard max repeats its arithmetic exactly, and a
    # value that goes from NEG to finite is a change (_fixed_point_iterate's norm ignores entries
    # beyond 1e29, so it would stop after one sweep). The tangent iteration, which computes
    # (J x - x) + x and can wobble in the last bits, stops at _fixed_point_iterate's rounding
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

    return jax.lax.custom_root(lambda v: bellman(v) - v, v_goal, solve,
                               linear_fixed_point_solver(discount, 0.0, cap))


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


def backward_scan(ops, r_as: Array, v_T: Array, discount, *, horizon: int, method: str) -> Backup:
    """The finite-horizon backward pass: :class:`Backup` of every step stacked on a leading
    ``[T]`` axis; terminal states keep ``v_T``. Layout-generic: plain planes (``v``, ``v_T``
    ``[S]``) or batch planes (``[S, M]``)."""

    native = soft_policy_step(ops, r_as, discount, method, v_T)

    def step(v_next, _):
        b = native(v_next) if native is not None else soft_backup(ops, r_as, v_next, discount, method, v_T)
        return b.v, b

    return jax.lax.scan(step, v_T, None, length=horizon, reverse=True)[1]


def _soft_finite_plain(mdp, r_sa, discount, v_T, *, horizon, method) -> SoftValues:
    b = backward_scan(mdp.planes(), r_sa.T, v_T, discount, horizon=horizon, method=method)
    v = jnp.concatenate([b.v, v_T[None]], axis=0)
    return SoftValues(_swap(b.policy), _swap(b.log_policy), _swap(b.q), v, jnp.array(True))


def _soft_finite_batched(mdp, r_sa, discount, v_T, *, horizon, method, demos_batched=False):
    """:func:`_soft_finite_plain` for M rewards ``[M, S, A]``, discounts ``[M]`` and boundaries
    ``[M, S]`` on one MDP, run on batch-innermost planes (``maxent_jax._batching``); outputs with
    a leading ``[M]``."""
    del demos_batched
    M = r_sa.shape[0]
    v_T = _batching.innermost(v_T)
    r_as = jnp.transpose(r_sa, (2, 1, 0))
    b = backward_scan(_batching.batch_planes(mdp), r_as, v_T, discount, horizon=horizon, method=method)
    plane = lambda x: jnp.transpose(x, (3, 0, 2, 1))  # noqa: E731  [T, A, S, M] -> [M, T, S, A]
    v = _batching.outermost(jnp.concatenate([b.v, v_T[None]], axis=0))
    return SoftValues(plane(b.policy), plane(b.log_policy), plane(b.q), v, jnp.ones((M,), bool))


def _soft_finite_stacked(axis_size, in_batched, xs, *, horizon, method):
    """:func:`_soft_finite_plain` for a stack of sparse dynamics, on its block-diagonal MDP
    (``maxent_jax._batching.block_diagonal``): outputs with a leading ``[M]``."""
    mdp, r_sa, discount, v_T = xs
    M, S = axis_size, mdp.num_states
    out = _soft_finite_plain(_batching.block_diagonal(mdp, in_batched[0], M),
                             _batching.merge_states(r_sa, in_batched[1], M),
                             _batching.per_state(discount, in_batched[2], S),
                             _batching.merge_states(v_T, in_batched[3], M), horizon=horizon, method=method)
    split = lambda x: _batching.split_states(x, M, 1)  # noqa: E731  [T, M·S, ...] -> [M, T, S, ...]
    return SoftValues(split(out.policy), split(out.log_policy), split(out.q), split(out.v),
                      jnp.broadcast_to(out.converged, (M,)))


@functools.partial(jax.jit, static_argnames=("horizon", "method", "boundary", "max_iterations"))
def _soft_finite(mdp, r_sa, discount, goal=None, *, horizon, method, boundary,
                 max_iterations=10_000) -> SoftValues:
    mdp, v_T = goal_boundary(mdp, r_sa, discount, boundary, goal, max_iterations=max_iterations)
    return _soft_finite_plain(mdp, r_sa, discount, v_T, horizon=horizon, method=method)


# Below this many ulps of |x| a step is rounding noise: the iteration cannot get closer, so it
# stops there instead of running to max_iterations (float32; float64 reaches tol long before).
_ROUNDING_ULPS = 1


def _norm(x: Array, norm: str) -> Array:
    """Max-norm or 1-norm of ``x``, ignoring impossible entries (|x| >= 1e29, i.e. ``NEG``)."""
    x = jnp.where(jnp.abs(x) < 1e29, x, 0.0)
    return jnp.max(jnp.abs(x)) if norm == "inf" else jnp.sum(jnp.abs(x))


def _fixed_point_iterate(step, x0, discount, tol, max_iterations, norm: str = "inf"):
    """Iterate ``x <- step(x)`` for a ``step`` that contracts by ``discount`` in ``norm``.

    Banach: after a step of size δ = |x_{k+1} - x_k|, |x_{k+1} - x*| <= γ/(1 - γ)·δ. The loop
    stops as soon as that bound is <= ``tol`` (so ``tol`` bounds the error of what is returned),
    or when δ is down to rounding noise (``_ROUNDING_ULPS`` ulps of |x|: the dtype's floor, reached
    in float32 before a small ``tol``), or after ``max_iterations``.

    Args:
      step: ``[n] -> [n]``.
      discount: γ (array, may be traced).
      norm: ``"inf"`` (values: the Bellman operator contracts in the max-norm) or ``"one"``
        (occupancies: d -> d0 + γ P_πᵀ d contracts in the 1-norm).

    Returns:
      ``(x, converged)``, ``converged`` False when ``max_iterations`` stopped it.

    Why not optimistix / lineax: ``optimistix.FixedPointIteration`` stops on the step size
    (|Δy| <= atol + rtol·|y|), the rule that leaves V off by 7.7e-2 at γ = 0.99 (tests/test_planning.py); we would
    still have to derive atol = tol·(1-γ)/γ here, and its implicit adjoint is the same
    custom_root-style linear solve we do with the same contraction. A Newton step (lineax) needs
    the [S, S] Jacobian or a Krylov solve, which does not scale to ``SparseMDP`` graphs of 10^5
    states the way this matrix-free iteration does. Neither package is installed with the project,
    and they would bring equinox, lineax and jaxtyping along.
    """
    eps = jnp.finfo(x0.dtype).eps
    gamma = jnp.asarray(discount, x0.dtype)
    # γ/(1-γ) >= 0; a traced γ = 1 (checked eagerly) would make it inf: then only the
    # rounding floor or max_iterations stop the loop.
    factor = gamma / (1.0 - gamma)

    def cond(c):
        k, _, done = c
        return (~done) & (k < max_iterations)

    def body(c):
        k, x, _ = c
        x_new = step(x)
        delta = _norm(x_new - x, norm)
        floor = _ROUNDING_ULPS * eps * (1.0 + _norm(x_new, norm))
        return k + 1, x_new, (factor * delta <= tol) | (delta <= floor)

    init = (jnp.array(0), x0, jnp.array(False))
    _, x, done = jax.lax.while_loop(cond, body, init)
    return x, done


def _float_flag(out):
    """``(x, flag)`` with the flag as a float: ``custom_root(has_aux=True)`` gives a bool aux a
    bool tangent, which its JVP rule rejects (JAX 0.10); callers test ``flag > 0``."""
    x, flag = out
    return x, flag.astype(x.dtype)


def linear_fixed_point_solver(discount, tol, max_iterations, norm: str = "inf"):
    """``tangent_solve`` for ``lax.custom_root`` on a residual f(x) = F(x) - x with F a
    ``discount``-contraction in ``norm``.

    Solves g(x) = (J - I) x = y by iterating x <- J x - y (|J| <= γ in ``norm``, |Jᵀ| <= γ in the
    dual norm), with the same error bound as :func:`_fixed_point_iterate`, and wraps it in
    ``lax.custom_linear_solve`` so reverse mode solves the transposed system the same way instead
    of differentiating through a ``while_loop``.
    """
    dual = {"inf": "one", "one": "inf"}[norm]

    def iterate(which):
        def solve(matvec, b):
            return _fixed_point_iterate(lambda x: matvec(x) + x - b, jnp.zeros_like(b), discount, tol,
                                        max_iterations, which)[0]
        return solve

    def tangent_solve(g, y):
        return jax.lax.custom_linear_solve(g, y, solve=iterate(norm), transpose_solve=iterate(dual))

    return tangent_solve


@functools.partial(jax.jit, static_argnames=("method", "tol", "max_iterations"))
def _soft_infinite(mdp, r_sa, discount, *, method, tol, max_iterations) -> SoftValues:
    ops = mdp.planes()
    r_as = r_sa.T

    def bellman(v):
        return soft_backup(ops, r_as, v, discount, method).v

    def residual(v):
        return bellman(v) - v

    def solve(f, v0):
        return _float_flag(_fixed_point_iterate(lambda v: f(v) + v, v0, discount, tol, max_iterations))

    v0 = jnp.zeros(mdp.num_states, r_sa.dtype)
    v, converged = jax.lax.custom_root(residual, v0, solve,
                                       linear_fixed_point_solver(discount, tol, max_iterations),
                                       has_aux=True)
    converged = jax.lax.stop_gradient(converged) > 0
    # One more backup so that v = logsumexp(q) exactly and the policy rows sum to 1 (it is a
    # γ-contraction step: its error is at most γ times that of v).
    b = soft_backup(ops, r_as, v, discount, method)
    return SoftValues(_swap(b.policy), _swap(b.log_policy), _swap(b.q), b.v, converged)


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
            return _soft_infinite(with_goal(mdp, g)[0], r_sa, discount, method=method,
                                  tol=float(tol), max_iterations=int(max_iterations))
    else:
        def one(g):
            return _soft_finite(mdp, r_sa, discount, g, horizon=int(horizon), method=method,
                                boundary=boundary, max_iterations=int(max_iterations))
    out = _goals.for_each_goal(one, goal, mdp.num_states, mesh=mesh)
    if horizon is None:
        warn_unconverged(out.converged, "soft_value_iteration", max_iterations, discount)
    return out


# --------------------------------------------------------------------------------------------
# Hard value iteration (baselines, expected value difference).


def _hard_backup(mdp, r_sa, v_next, discount, v_terminal=0.0):
    q = r_sa + discount * mdp.expected_next(v_next)
    q = jnp.where(~mdp.mask | (q <= V.IMPOSSIBLE), V.NEG, q)  # a NaN stays NaN (see _q_values)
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
        v, converged = _fixed_point_iterate(lambda v: _hard_backup(mdp, r_sa, v, discount)[1],
                                            jnp.zeros(mdp.num_states, r_sa.dtype), discount, tol,
                                            max_iterations)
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
    boundary: str = "fixed",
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
        return _hard(mdp, r_sa, discount, g, horizon=None if horizon is None else int(horizon),
                     boundary=boundary, tol=float(tol), max_iterations=int(max_iterations))

    out = _goals.for_each_goal(one, goal, mdp.num_states, mesh=mesh)
    if horizon is None:
        warn_unconverged(out.converged, "value_iteration", max_iterations, discount)
    return out
