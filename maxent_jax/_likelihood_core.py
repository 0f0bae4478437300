"""The log-likelihood's backward passes over demonstrations, behind :mod:`maxent_jax.likelihood`
and :mod:`maxent_jax.batched`: log π_t(a_t | s_t) gathered inside the backward scan (plain,
explicit-batch and stacked layouts), its rematerialisation, and the demonstrations prepared for
a horizon. No option checks: the public functions run them first.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from maxent_jax import _batching
from maxent_jax._soft_values import (
    backup_inputs,
    log_policy_at,
    log_policy_from_next,
    soft_backup,
    soft_value_per_action,
)
from maxent_jax.demonstrations import Demonstrations

Array = jax.Array


def prepare(mdp, demos: Demonstrations, horizon: Optional[int], receding: bool = False):
    """``demos`` checked against ``mdp`` and padded (or cut) to ``horizon`` actions; with
    ``receding`` checked only, as trajectories may be longer than the planning horizon."""
    if not isinstance(demos, Demonstrations):
        raise ValueError(f"demos must be a maxent_jax.Demonstrations, got {type(demos).__name__}")
    if receding:
        # RHIP re-plans at every step: trajectories may be longer than the planning horizon.
        return demos.validate(mdp, horizon=None)
    demos.validate(mdp, horizon=horizon)
    if horizon is not None and demos.horizon < horizon:
        demos = demos.pad_to(horizon)
    elif horizon is not None and demos.horizon > horizon:
        # validate() checked that no trajectory is longer than the horizon: cut the padding.
        demos = demos.replace(states=demos.states[:, : horizon + 1], actions=demos.actions[:, :horizon])
    return demos


def reverse_scan(step, init, xs, *, length: int, every: Optional[int]):
    """``lax.scan(step, init, xs, length=length, reverse=True)``, rematerialised every ``every``
    steps (None: plain). ``xs`` is a pytree with leading time axis ``[length]`` or None.

    The last ``length mod every`` steps (the first ones processed) run as one checkpointed scan,
    the rest as an outer scan over segments of ``every`` steps whose body is a checkpointed inner
    scan; ``every=1`` is one scan of the checkpointed step (reverse mode keeps the carry of every
    step and recomputes the step). The outputs are those of the plain scan.
    """
    if length == 0:  # RHIP with H = 1: no backup before the first-step policy
        if xs is not None:
            raise ValueError("reverse_scan: length 0 with inputs")
        return init, None
    if every is None or every >= length:
        if every is None:
            return jax.lax.scan(step, init, xs, length=length, reverse=True)
        return jax.checkpoint(lambda c, x: jax.lax.scan(step, c, x, length=length, reverse=True))(init, xs)
    if every == 1:
        # Segments of one step: the plain scan of the checkpointed step. prevent_cse=False: the
        # scan already keeps XLA from merging the recomputation with the forward pass (JAX's
        # advice for a checkpoint inside a scan); 5 % less CPU at 300k, one destination.
        return jax.lax.scan(jax.checkpoint(step, prevent_cse=False), init, xs, length=length, reverse=True)
    n_seg, tail = divmod(length, every)
    head = n_seg * every
    split = lambda lo, hi: jax.tree_util.tree_map(lambda x: x[lo:hi], xs)  # noqa: E731
    carry, ys_tail = init, None
    if tail:
        carry, ys_tail = jax.checkpoint(lambda c, x: jax.lax.scan(step, c, x, length=tail, reverse=True))(
            carry, split(head, length)
        )

    @jax.checkpoint
    def segment(c, x):
        return jax.lax.scan(step, c, x, length=every, reverse=True)

    seg_xs = jax.tree_util.tree_map(lambda x: x[:head].reshape((n_seg, every) + x.shape[1:]), xs)
    if xs is None:
        carry, ys = jax.lax.scan(lambda c, _: segment(c, None), carry, None, length=n_seg, reverse=True)
    else:
        carry, ys = jax.lax.scan(segment, carry, seg_xs, reverse=True)
    ys = jax.tree_util.tree_map(lambda y: y.reshape((head,) + y.shape[2:]), ys)
    if tail:
        ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), ys, ys_tail)
    return carry, ys


def log_probs_scan(ops, r_as, v_T, discount, xs, *, horizon, method, every, policy_at=None):
    """log π_t(a_t|s_t) of every step ``[T, N, ...]``, gathered inside the backward scan over
    ``xs = (s_t, a_t, mask_t)``, each ``[T, N, ...]``, rematerialised in segments of ``every``
    steps (:func:`reverse_scan`). Layout-generic: plain or batch planes.

    ``policy_at=None``: states ``[N]`` (shared by a batch), scored from V_{t+1} at those states
    (:func:`~maxent_jax.planning.log_policy_from_next`) for MDPs whose backups run per action
    (there also per-element states ``[N, M]`` of batch planes), else from the step's backup
    (:func:`~maxent_jax.planning.log_policy_at`). Else ``policy_at(ops, backup, s, a)`` (batch
    planes with per-element states, ``_batching.each_column(log_policy_at)``)."""
    inputs = backup_inputs(ops, r_as, discount, method)
    # the native backup takes the shared reward as it is: before the broadcast below
    value = soft_value_per_action(ops, inputs, discount, method, v_T) if policy_at is None else None
    if ops.per_action:
        # A reward shared by a batch ([S, 1] per action, the goals') enters the scan broadcast to
        # the values' [S, M]: reverse mode then accumulates its cotangent per element and sums
        # it over the batch once, after the scan, instead of reducing [S, M] -> [S, 1] at every
        # step (a library reduction kernel on XLA:CPU, ~7 ms per action per step at 300k, M = 8).
        inputs = [jnp.broadcast_to(r, jnp.broadcast_shapes(r.shape, v_T.shape)) for r in inputs]

    def step(v_next, x):
        s_t, a_t, m_t = x
        if policy_at is None and (ops.per_action or value is not None):
            # the step's value alone: the native backup where it applies, and the log-policy at
            # the demonstrated states from V_{t+1}
            lp = log_policy_from_next(ops, inputs, v_next, discount, s_t, a_t, method)
            v = (
                soft_backup(ops, r_as, v_next, discount, method, v_T, inputs=inputs).v
                if value is None
                else value(v_next)
            )
        else:
            b = soft_backup(ops, r_as, v_next, discount, method, v_T, inputs=inputs)
            lp, v = (policy_at or log_policy_at)(ops, b, s_t, a_t), b.v
        return v, jnp.where(m_t, lp, 0.0)

    return reverse_scan(step, v_T, xs, length=horizon, every=every)[1]


def finite_log_probs_plain(mdp, r_sa, discount, v_T, states, actions, step_mask, *, horizon, method, every):
    """Σ_t log π_t(a_t|s_t) per trajectory ``[N]``, gathering inside the backward scan.

    Gathering per step keeps memory at O(S·A + N) per step instead of materialising the
    ``[T, S, A]`` policy.
    """
    xs = (states[:, :horizon].T, actions.T, step_mask.T)
    lp = log_probs_scan(mdp.planes(), r_sa.T, v_T, discount, xs, horizon=horizon, method=method, every=every)
    return lp.sum(0)


def finite_log_probs_batched(
    mdp, r_sa, discount, v_T, states, actions, step_mask, *, horizon, method, every, demos_batched
):
    """:func:`finite_log_probs_plain` for M rewards ``[M, S, A]`` (discounts ``[M]``, boundaries
    ``[M, S]``; the demonstrations shared, or ``[M, N, ...]`` when ``demos_batched``) on one MDP:
    ``[M, N]``."""
    v_T = _batching.innermost(v_T)
    r_as = jnp.transpose(r_sa, (2, 1, 0))
    if demos_batched:
        xs = (
            jnp.transpose(states[:, :, :horizon], (2, 1, 0)),
            jnp.transpose(actions, (2, 1, 0)),
            jnp.transpose(step_mask, (2, 1, 0)),
        )
        at = _batching.each_column(log_policy_at)
    else:
        xs = (states[:, :horizon].T, actions.T, step_mask.T[..., None])
        at = None  # the shared states scored as the plain pass scores them
    lp = log_probs_scan(
        _batching.batch_planes(mdp), r_as, v_T, discount, xs, horizon=horizon, method=method, every=every, policy_at=at
    )
    return lp.sum(0).T


def finite_log_probs_stacked(axis_size, in_batched, xs, *, horizon, method, every):
    """:func:`finite_log_probs_plain` for a stack of sparse dynamics, on its block-diagonal MDP
    (``maxent_jax._batching.block_diagonal``; trajectory n of element m becomes trajectory
    m·N + n, its states offset by m·S): ``[M, N]``."""
    mdp, r_sa, discount, v_T, states, actions, step_mask = xs
    flags = in_batched
    M, S = axis_size, mdp.num_states
    demo = lambda x, b: _batching.merge_states(x, b, M)  # noqa: E731  [M, N, ...] -> [M·N, ...]
    states = states if flags[4] else jnp.broadcast_to(states, (M,) + states.shape)
    states = states + (jnp.arange(M, dtype=states.dtype) * S)[:, None, None]
    lp = finite_log_probs_plain(
        _batching.block_diagonal(mdp, flags[0], M),
        _batching.merge_states(r_sa, flags[1], M),
        _batching.per_state(discount, flags[2], S),
        _batching.merge_states(v_T, flags[3], M),
        demo(states, True),
        demo(actions, flags[5]),
        demo(step_mask, flags[6]),
        horizon=horizon,
        method=method,
        every=every,
    )
    return lp.reshape(M, -1)
