"""The forward (visitation) pass behind :mod:`maxent_jax.visitation`: one step of state mass
under a policy on action planes, and the finite-horizon scan in plain, explicit-batch
(:mod:`maxent_jax.batched`) and stacked layouts. No input checks: the public functions run them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from maxent_jax import _batching
from maxent_jax.mdp import TabularMDP

Array = jax.Array


def decisions(ops, d: Array, pi_as: Array) -> Array:
    """State-action mass ``[A, S]`` of the decisions taken from state mass ``d`` ``[S]``
    (action planes, ``ops = mdp.planes()``); none at terminal states (as d · 0, so that a NaN
    mass stays NaN)."""
    return d * jnp.where(ops.terminal, 0.0, pi_as)


def step_forward(ops, d: Array, pi_as: Array):
    """One step from state mass ``d``: ``(d_next, d_as)``, the :func:`decisions` pushed through
    the dynamics plus the mass that stays at terminal states."""
    d_as = decisions(ops, d, pi_as)
    return ops.push_forward(d_as) + jnp.where(ops.terminal, d, 0.0), d_as


# Dense MDPs up to this size get a transposed copy of P for the forward pass (see
# TabularMDP.planes): it pays from a few steps on and doubles the memory while the pass runs.
FORWARD_COPY_MAX_BYTES = 2**30
FORWARD_COPY_MIN_STEPS = 4


def forward_scan(ops, pi_as: Array, d0: Array, out=lambda d: d):
    """The finite-horizon forward pass under ``pi_as`` ``[T, A, S, ...]``: (D ``[T + 1, ...]``,
    state-action mass ``[T, A, S, ...]``), each step's D stored as ``out(d)``. Layout-generic:
    plain or batch planes."""

    def step(d, pi_t):
        d_next, d_as = step_forward(ops, d, pi_t)
        return d_next, (out(d), d_as)

    d_T, (d, d_as) = jax.lax.scan(step, d0, pi_as)
    return jnp.concatenate([d, out(d_T)[None]], axis=0), d_as


def forward_plain(mdp, policy, d0):
    """``(D [T + 1, S], state-action mass [T, S, A])`` under ``policy`` ``[T, S, A]`` from ``d0``."""
    copy = (
        isinstance(mdp, TabularMDP)
        and policy.shape[0] >= FORWARD_COPY_MIN_STEPS
        and mdp.transitions.size * mdp.transitions.dtype.itemsize <= FORWARD_COPY_MAX_BYTES
    )
    # The loop runs on action planes [A, S]; under one jit the two transposes cancel against those
    # of soft_value_iteration.
    d, d_as = forward_scan(mdp.planes(forward_copy=copy), jnp.swapaxes(policy, -1, -2), d0.astype(policy.dtype))
    return d, jnp.swapaxes(d_as, -1, -2)


def forward_batched(mdp, policy, d0, *, demos_batched=False):
    """:func:`forward_plain` for M policies ``[M, T, S, A]`` and starts ``[M, S]`` on one MDP, on
    batch-innermost planes (``maxent_jax._batching``); outputs with a leading ``[M]``."""
    del demos_batched
    pi_as = jnp.transpose(policy, (1, 3, 2, 0))  # [T, A, S, M]
    # D is stored per step as [M, S] (a transpose of cache-sized rows): one transpose of the
    # whole [T + 1, S, M] afterwards ran at ~40 ns per element (a cache miss each).
    d, d_as = forward_scan(
        _batching.batch_planes(mdp), pi_as, _batching.innermost(d0).astype(policy.dtype), out=jnp.transpose
    )
    return jnp.swapaxes(d, 0, 1), jnp.transpose(d_as, (3, 0, 2, 1))


def forward_stacked(axis_size, in_batched, xs):
    """:func:`forward_plain` for a stack of sparse dynamics, on its block-diagonal MDP
    (``maxent_jax._batching.block_diagonal``): outputs with a leading ``[M]``."""
    mdp, policy, d0 = xs
    flags = in_batched
    M = axis_size
    # [M, T, S, A] -> [T, M·S, A]: a copy of contiguous [S, A] blocks.
    pol = policy if flags[1] else jnp.broadcast_to(policy, (M,) + policy.shape)
    pol = jnp.moveaxis(pol, 0, 1).reshape((pol.shape[1], -1, pol.shape[-1]))
    d, d_as = forward_plain(_batching.block_diagonal(mdp, flags[0], M), pol, _batching.merge_states(d0, flags[2], M))
    return _batching.split_states(d, M, 1), _batching.split_states(d_as, M, 1)
