"""The soft Bellman engine behind :mod:`maxent_jax.planning`: one backup on action planes, the
finite-horizon backward scan and the infinite-horizon fixed point, in plain and explicit-batch
layouts (:mod:`maxent_jax.batched`). No input checks: the public functions run them first.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from maxent_jax import _backup, _batching, _kernels
from maxent_jax import _validation as V
from maxent_jax._fixed_point import fixed_point_iterate, float_flag, linear_fixed_point_solver
from maxent_jax._planes import SparsePlanes, max_exps_and_total

Array = jax.Array


class SoftValues(NamedTuple):
    """Output of :func:`~maxent_jax.soft_value_iteration`.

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


def soft_backup(ops, r_as: Array, v_next: Array, discount, method: str, v_terminal=0.0, inputs=None) -> Backup:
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
    if not (batch or type(ops) is SparsePlanes):
        return None
    succ = ops.successors
    causal = method == "causal"
    if not causal and succ.shape[0] != 1:
        return None
    if not ops.per_action and not (
        _kernels.available() and _backup.kernels_cover(ops.num_actions, succ.shape[0], method)
    ):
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
    if type(ops) is not SparsePlanes:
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
    args = (
        reward,
        jnp.reshape(d, (-1,)),
        v_T,
        succ.astype(jnp.int32),
        ops.probabilities.astype(r_as.dtype),
        ops.policy_mask,
        ops.terminal,
        ops.dead_end,
    )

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


def log_policy_from_next(ops, inputs, v_next: Array, discount, s: Array, a: Array, method: str) -> Array:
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
    q = _q_values(
        [_at_states(r, s) for r in reward],
        [ops.continuation_at(v_next, s, jnp.full(s.shape, k), method) for k in range(A)],
        d,
    )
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


def backward_scan(ops, r_as: Array, v_T: Array, discount, *, horizon: int, method: str) -> Backup:
    """The finite-horizon backward pass: :class:`Backup` of every step stacked on a leading
    ``[T]`` axis; terminal states keep ``v_T``. Layout-generic: plain planes (``v``, ``v_T``
    ``[S]``) or batch planes (``[S, M]``)."""

    native = soft_policy_step(ops, r_as, discount, method, v_T)

    def step(v_next, _):
        b = native(v_next) if native is not None else soft_backup(ops, r_as, v_next, discount, method, v_T)
        return b.v, b

    return jax.lax.scan(step, v_T, None, length=horizon, reverse=True)[1]


def soft_finite_plain(mdp, r_sa, discount, v_T, *, horizon, method) -> SoftValues:
    b = backward_scan(mdp.planes(), r_sa.T, v_T, discount, horizon=horizon, method=method)
    v = jnp.concatenate([b.v, v_T[None]], axis=0)
    return SoftValues(_swap(b.policy), _swap(b.log_policy), _swap(b.q), v, jnp.array(True))


def soft_finite_batched(mdp, r_sa, discount, v_T, *, horizon, method, demos_batched=False):
    """:func:`soft_finite_plain` for M rewards ``[M, S, A]``, discounts ``[M]`` and boundaries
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


def soft_finite_stacked(axis_size, in_batched, xs, *, horizon, method):
    """:func:`soft_finite_plain` for a stack of sparse dynamics, on its block-diagonal MDP
    (``maxent_jax._batching.block_diagonal``): outputs with a leading ``[M]``."""
    mdp, r_sa, discount, v_T = xs
    M, S = axis_size, mdp.num_states
    out = soft_finite_plain(
        _batching.block_diagonal(mdp, in_batched[0], M),
        _batching.merge_states(r_sa, in_batched[1], M),
        _batching.per_state(discount, in_batched[2], S),
        _batching.merge_states(v_T, in_batched[3], M),
        horizon=horizon,
        method=method,
    )
    split = lambda x: _batching.split_states(x, M, 1)  # noqa: E731  [T, M·S, ...] -> [M, T, S, ...]
    return SoftValues(
        split(out.policy), split(out.log_policy), split(out.q), split(out.v), jnp.broadcast_to(out.converged, (M,))
    )


@functools.partial(jax.jit, static_argnames=("method", "tol", "max_iterations"))
def soft_infinite(mdp, r_sa, discount, *, method, tol, max_iterations) -> SoftValues:
    ops = mdp.planes()
    r_as = r_sa.T

    def bellman(v):
        return soft_backup(ops, r_as, v, discount, method).v

    def residual(v):
        return bellman(v) - v

    def solve(f, v0):
        return float_flag(fixed_point_iterate(lambda v: f(v) + v, v0, discount, tol, max_iterations))

    v0 = jnp.zeros(mdp.num_states, r_sa.dtype)
    v, converged = jax.lax.custom_root(
        residual, v0, solve, linear_fixed_point_solver(discount, tol, max_iterations), has_aux=True
    )
    converged = jax.lax.stop_gradient(converged) > 0
    # One more backup so that v = logsumexp(q) exactly and the policy rows sum to 1 (it is a
    # γ-contraction step: its error is at most γ times that of v).
    b = soft_backup(ops, r_as, v, discount, method)
    return SoftValues(_swap(b.policy), _swap(b.log_policy), _swap(b.q), b.v, converged)
