"""Explicit-batch kernels' building blocks (mctx style: a batch axis in the arrays, no batching
rule): what :mod:`maxent_jax.batched` and the batched fits (``fit(restarts=)``, ``sweep``) run.

Two kinds of batch:

* **One shared MDP** (rewards, discounts, boundaries, starts batched; the MDP shared): the kernel
  runs once on *batch-innermost* planes, values ``[S, M]`` and action planes ``[A, S, M]`` for a
  batch of M. A successor gather then fetches a contiguous row of M values per index instead of
  one value per (index, batch element), and the MDP's arrays are read once per step for the whole
  batch (:func:`batch_planes`).
* **A stack of sparse MDPs** (their own dynamics): one block-diagonal MDP of M·S states
  (:func:`block_diagonal`) on which the plain kernel runs once.

Everything here is ordinary JAX code: ``jit``, ``grad``, ``jvp``, ``hessian``, ``vmap`` and their
nestings go through it as through the plain kernels. (A ``custom_vmap`` batching rule would pick
these paths under a user's ``jax.vmap`` by itself, but it cuts off forward mode and every
second-order derivative; see docs/api.md, "Transformations".)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from maxent_jax._planes import UNROLL, DensePlanes, Planes, SparsePlanes
from maxent_jax.mdp import TabularMDP, backs_up_per_action

Array = jax.Array


# --------------------------------------------------------------------------------------------
# Batch-innermost planes: the maps of ``mdp.planes()`` on values [S, M] and planes [A, S, M].


def _add_batch_axis(planes) -> None:
    # A trailing length-1 axis on the masks lets soft_backup / _step / log_policy_at broadcast
    # them against [A, S, M] and [S, M] unchanged.
    planes.mask = planes.mask[..., None]
    planes.policy_mask = planes.policy_mask[..., None]
    planes.terminal = planes.terminal[:, None]
    planes.dead_end = planes.dead_end[:, None]


class _SparseBatchPlanes(SparsePlanes):
    def __init__(self, mdp):
        super().__init__(mdp, backs_up_per_action(mdp))
        _add_batch_axis(self)

    # SparsePlanes' maps and continuations on rows of M values: [S, M] -> [A, S, M]
    _take = staticmethod(lambda v, idx: v[idx])

    def _column(self, x):
        return x[..., None]

    def continuation_at(self, v, s, a, method):
        """Shared states ``s``, ``a`` ``[N]``: ``[N, M]``; or each batch element's own, ``[N, M]``
        (element m reads column m of ``v``)."""
        if s.ndim == 1 or self.successors.shape[0] > UNROLL:
            return super().continuation_at(v, s, a, method)
        column = jnp.arange(v.shape[-1])
        return self._continuation(
            v,
            self.successors[:, a, s],
            self.probabilities[:, a, s],
            method,
            lambda v, i: v[i, column],
            column=lambda x: x,
        )

    def push_forward(self, d_as):  # [A, S, M] -> [S, M]
        # A scatter-add of whole rows: M contiguous values per index (0.4 ns per value at S = 4096,
        # M = 64, against 3.5 ns for the per-element scatters of a plain vmap; see
        # benchmarks/HISTORY.md). A gather over predecessor lists would need their longest length
        # as a static shape, which a traced MDP (inside jit, as in fit and sweep) does not give.
        succ, prob = self.successors, self.probabilities
        M = d_as.shape[-1]
        out = jnp.zeros((self.num_states, M), d_as.dtype)
        if succ.shape[0] > UNROLL:
            return out.at[succ.reshape(-1)].add((prob[..., None] * d_as).reshape(-1, M))
        for b in range(succ.shape[0]):
            out = out.at[succ[b].reshape(-1)].add((prob[b][..., None] * d_as).reshape(-1, M))
        return out


class _DenseBatchPlanes(DensePlanes):
    # The batch turns the matrix-vector products into matrix-matrix products (P read once per
    # step for all M); the forward needs no transposed copy of P.
    def __init__(self, mdp):
        super().__init__(mdp, backs_up_per_action(mdp))
        _add_batch_axis(self)

    def expected_next(self, v):
        return jnp.einsum("sat,tm->asm", self.transitions, v)

    continuation_at = Planes.continuation_at  # the plain planes' version takes [S] values

    def log_expected_next(self, log_z):
        # No matrix form: log Σ_t P exp(z_t) per batch column, as the plain planes compute it.
        return jax.vmap(lambda z: DensePlanes.log_expected_next(self, z), in_axes=1, out_axes=2)(log_z)

    def push_forward(self, d_as):
        return jnp.einsum("sat,asm->tm", self.transitions, d_as)


def batch_planes(mdp):
    """``mdp.planes()`` for a batch sharing ``mdp``: maps ``[S, M] -> [A, S, M]`` (backups) and
    ``[A, S, M] -> [S, M]`` (push forward); ``mask`` / ``policy_mask`` ``[A, S, 1]``,
    ``terminal`` / ``dead_end`` ``[S, 1]``."""
    return _DenseBatchPlanes(mdp) if isinstance(mdp, TabularMDP) else _SparseBatchPlanes(mdp)


def innermost(x: Array) -> Array:
    """Move the leading batch axis of ``x`` last: ``[M, ...] -> [..., M]``."""
    return jnp.moveaxis(x, 0, -1)


def outermost(x: Array) -> Array:
    """``[..., M] -> [M, ...]``."""
    return jnp.moveaxis(x, -1, 0)


# --------------------------------------------------------------------------------------------
# Many MDPs: one block-diagonal MDP, or the plain kernel vectorised.


def merge_states(x, batched: bool, axis_size: int):
    """``[M, S, ...] -> [M·S, ...]`` (``x`` ``[S, ...]`` is broadcast to the batch first)."""
    x = x if batched else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))
    return x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])


def per_state(x, batched: bool, num_states: int):
    """A per-element scalar (a discount) ``[M]`` as the per-state ``[M·S]`` of the block-diagonal
    MDP (the backups broadcast it over ``[A, M·S]``); unbatched, unchanged."""
    return jnp.repeat(x, num_states) if batched else x


def split_states(y, axis_size: int, axis: int):
    """The inverse of :func:`merge_states` on axis ``axis`` of ``y``, with the batch moved first:
    ``[..., M·S, ...] -> [M, ..., S, ...]``."""
    y = y.reshape(y.shape[:axis] + (axis_size, -1) + y.shape[axis + 1 :])
    return jnp.moveaxis(y, axis, 0)


def block_diagonal(mdp, flags, axis_size: int):
    """M sparse MDPs of S states (leaves flagged in ``flags`` carry the batch on axis 0) as one
    :class:`SparseMDP` of M·S states: element m's states are m·S .. m·S + S - 1 and its
    successors are offset by m·S, so no path leaves its block.

    Why: under ``jax.vmap`` every per-step gather and scatter of a stack of MDPs is a batched
    gather / scatter, which XLA:CPU runs at 2-3 ns per element with per-step index copies; on
    the block-diagonal MDP they are the single kernel's one-dimensional gathers and scatters,
    with block-local (cache-friendly) indices, and one call runs all M. ``features`` are
    dropped (the kernels take rewards, not features)."""
    M, S = axis_size, mdp.num_states

    def merge(name):
        return None if getattr(mdp, name) is None else merge_states(getattr(mdp, name), bool(getattr(flags, name)), M)

    succ = mdp.successors if flags.successors else jnp.broadcast_to(mdp.successors, (M,) + mdp.successors.shape)
    succ = succ + (jnp.arange(M, dtype=succ.dtype) * S)[:, None, None, None]
    return mdp.replace(
        successors=succ.reshape((M * S,) + succ.shape[2:]),
        probabilities=merge("probabilities"),
        initial=merge("initial"),
        action_mask=merge("action_mask"),
        features=None,
        terminal=merge("terminal"),
    )


def each_column(log_policy_at):
    """``planning.log_policy_at`` on batch planes for per-element indices ``s``, ``a`` ``[N, M]``
    (batch element m reads its own column): the planes are viewed as ``[A, S·M]`` and ``s`` as
    the flat index ``s·M + m``."""

    def at(ops, b, s: Array, a: Array) -> Array:
        A, S, M = b.q.shape
        view = _FlatView(
            jnp.broadcast_to(ops.policy_mask, (A, S, M)).reshape(A, S * M),
            jnp.broadcast_to(ops.terminal, (S, M)).reshape(S * M),
            jnp.broadcast_to(ops.dead_end, (S, M)).reshape(S * M),
        )
        flat = b._replace(q=b.q.reshape(A, S * M), q_max=b.q_max.reshape(S * M), log_total=b.log_total.reshape(S * M))
        return log_policy_at(view, flat, s * M + jnp.arange(M), a)

    return at


class _FlatView:
    def __init__(self, policy_mask, terminal, dead_end):
        self.policy_mask = policy_mask
        self.terminal = terminal
        self.dead_end = dead_end
