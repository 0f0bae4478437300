"""Batched fast paths: what ``jax.vmap`` runs over the planners' kernels.

Two kinds of batch, told apart by the batching rule of each kernel:

* **One shared MDP** (rewards, parameters, learning rates, temperatures, discounts, start
  distributions batched; the MDP unbatched): the kernel runs once on *batch-innermost* planes,
  values ``[S, M]`` and action planes ``[A, S, M]`` for a batch of M. A successor gather then
  fetches a contiguous row of M values per index instead of one value per (index, batch element),
  and the MDP's arrays are read once per step for the whole batch (:func:`batch_planes`).
* **A batch of MDPs** (any MDP leaf batched): sparse MDPs with their own dynamics run the plain
  kernel once on their block-diagonal MDP of M·S states (:func:`block_diagonal`); any other
  batch of MDPs (dense ones, or shared dynamics with batched goals, masks or starts) runs the
  plain kernel vectorised with ``jax.vmap``; the pullbacks take the same two paths.

Users call nothing special: each kernel is wrapped by :func:`shared_mdp_call`, a
``jax.custom_batching.custom_vmap`` whose rule tells the two apart. ``custom_vmap`` has no reverse
mode of its own, so the wrapper is a ``jax.custom_vjp`` whose forward and backward are both
``custom_vmap``'d: the backward is ``jax.vjp`` of the same implementation (plain or batched) that
the forward ran, recomputing the forward pass (no hand-written gradient). Under ``jax.grad``
alone the primal output of the forward is unused and compiled away; ``value_and_grad`` runs the
forward pass twice.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap

from maxent_jax import _validation as V
from maxent_jax.mdp import _UNROLL, SparseMDP, TabularMDP, _DensePlanes, _SparsePlanes, logsumexp_list

Array = jax.Array
tree_map = jax.tree_util.tree_map
tree_leaves = jax.tree_util.tree_leaves


# --------------------------------------------------------------------------------------------
# Batch-innermost planes: the maps of ``mdp.planes()`` on values [S, M] and planes [A, S, M].


def _add_batch_axis(planes) -> None:
    # A trailing length-1 axis on the masks lets soft_backup / _step / log_policy_at broadcast
    # them against [A, S, M] and [S, M] unchanged.
    planes.mask = planes.mask[..., None]
    planes.policy_mask = planes.policy_mask[..., None]
    planes.terminal = planes.terminal[:, None]
    planes.dead_end = planes.dead_end[:, None]


class _SparseBatchPlanes(_SparsePlanes):
    def __init__(self, mdp):
        super().__init__(mdp)
        _add_batch_axis(self)

    def expected_next(self, v):  # [S, M] -> [A, S, M]
        succ, prob = self.successors, self.probabilities
        if succ.shape[0] > _UNROLL:
            return jnp.sum(prob[..., None] * v[succ], axis=0)
        planes = []
        for a in range(succ.shape[1]):
            out = prob[0, a][:, None] * v[succ[0, a]]
            for b in range(1, succ.shape[0]):
                out = out + prob[b, a][:, None] * v[succ[b, a]]
            planes.append(out)
        return jnp.stack(planes)

    def log_expected_next(self, log_z):  # [S, M] -> [A, S, M]
        succ, p = self.successors, self.probabilities
        log_p = jnp.where(p > 0, jnp.log(jnp.where(p > 0, p, 1.0)), V.NEG)[..., None]
        if succ.shape[0] > _UNROLL:
            from maxent_jax.mdp import logsumexp_planes

            return logsumexp_planes(log_p + log_z[succ])
        terms = [log_p[b] + log_z[succ[b]] for b in range(succ.shape[0])]
        return terms[0] if len(terms) == 1 else logsumexp_list(terms)

    def push_forward(self, d_as):  # [A, S, M] -> [S, M]
        # A scatter-add of whole rows: M contiguous values per index (0.4 ns per value at S = 4096,
        # M = 64, against 3.5 ns for the per-element scatters of a plain vmap; see
        # benchmarks/README.md). A gather over predecessor lists would need their longest length
        # as a static shape, which a traced MDP (inside jit, as in fit and sweep) does not give.
        succ, prob = self.successors, self.probabilities
        M = d_as.shape[-1]
        out = jnp.zeros((self.num_states, M), d_as.dtype)
        if succ.shape[0] > _UNROLL:
            return out.at[succ.reshape(-1)].add((prob[..., None] * d_as).reshape(-1, M))
        for b in range(succ.shape[0]):
            out = out.at[succ[b].reshape(-1)].add((prob[b][..., None] * d_as).reshape(-1, M))
        return out


class _DenseBatchPlanes(_DensePlanes):
    # The batch turns the matrix-vector products into matrix-matrix products (P read once per
    # step for all M); the forward needs no transposed copy of P.
    def __init__(self, mdp):
        super().__init__(mdp)
        _add_batch_axis(self)

    def expected_next(self, v):
        return jnp.einsum("sat,tm->asm", self.transitions, v)

    def log_expected_next(self, log_z):
        # No matrix form: log Σ_t P exp(z_t) per batch column, as the plain planes compute it.
        return jax.vmap(lambda z: _DensePlanes.log_expected_next(self, z), in_axes=1, out_axes=2)(log_z)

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


def _vectorised(fn, in_batched, args):
    """``jax.vmap(fn)`` over the leaves flagged in ``in_batched`` (axis 0)."""
    return jax.vmap(fn, in_axes=tree_map(lambda b: 0 if b else None, in_batched))(*args)


def stacks_dynamics(mdp, flags) -> bool:
    """Whether a batch of sparse MDPs has its own dynamics per element (``successors`` or
    ``probabilities`` batched): the case :func:`block_diagonal` serves. A batch that shares the
    dynamics and varies only ``terminal`` (a vmap over goals), the mask or the start stays
    vectorised: a block-diagonal copy would repeat the shared successors M times."""
    return isinstance(mdp, SparseMDP) and bool(flags.successors or flags.probabilities)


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
    y = y.reshape(y.shape[:axis] + (axis_size, -1) + y.shape[axis + 1:])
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
    merge = lambda name: (None if getattr(mdp, name) is None  # noqa: E731
                          else merge_states(getattr(mdp, name), bool(getattr(flags, name)), M))
    succ = mdp.successors if flags.successors else jnp.broadcast_to(mdp.successors, (M,) + mdp.successors.shape)
    succ = succ + (jnp.arange(M, dtype=succ.dtype) * S)[:, None, None, None]
    return mdp.replace(successors=succ.reshape((M * S,) + succ.shape[2:]), probabilities=merge("probabilities"),
                       initial=merge("initial"), action_mask=merge("action_mask"), features=None,
                       terminal=merge("terminal"))


# --------------------------------------------------------------------------------------------
# One shared MDP: chunks of the batch.

# The shared-MDP kernels run the whole batch at once unless one of their stacked [T, A, S, M]
# arrays would pass CHUNK_ELEMENTS elements (1 GiB of float32); then the batch runs in chunks of m
# (a lax.map over chunks), which bounds the kernel's temporaries (its reverse pass's residuals
# above all). Chunks are a memory guard, not a speed-up: one batch is faster at every size
# measured (S = 1,024 to 16,384, M = 64 and 256; benchmarks/README.md), because under one jit
# XLA cancels the public-layout transposes between the backward and forward kernels, which each
# chunk of a lax.map has to do (at S = 4,096, M = 256: 1.9 s as one batch, 4.8 s in chunks of 64).
CHUNK_ELEMENTS = 1 << 28


def chunk_size(item_elements: int, axis_size: int) -> int:
    """The largest divisor m of ``axis_size`` with ``item_elements * m <= CHUNK_ELEMENTS``
    (>= 1), ``item_elements`` being the size of a kernel's largest per-element array (T·S·A)."""
    limit = max(1, CHUNK_ELEMENTS // max(1, item_elements))
    return max(d for d in range(1, axis_size + 1) if axis_size % d == 0 and d <= limit)


def _in_chunks(fn, axis_size: int, m: int, args, ints_batched: bool):
    """``fn(*args)`` on leading-axis batches, as a ``lax.map`` over chunks of ``m``; the floating
    leaves of ``args`` carry the batch, the integer ones when ``ints_batched``."""
    if m >= axis_size:
        return fn(*args)
    n = axis_size // m
    leaves, treedef = jax.tree_util.tree_flatten(args)
    split = [_is_float(x) or ints_batched for x in leaves]
    # float0 leaves (the zero cotangents of boolean outputs such as SoftValues.converged) are
    # not carried through the map: each chunk gets its own zeros.
    zero = [jnp.result_type(x) == jax.dtypes.float0 for x in leaves]

    def piece(x, b, z, it):
        if z:
            return np.zeros((m,) + np.shape(x)[1:], jax.dtypes.float0)
        return next(it) if b else x

    def one(chunk):
        it = iter(chunk)
        return fn(*jax.tree_util.tree_unflatten(treedef, [piece(x, b, z, it) for x, b, z in zip(leaves, split, zero)]))

    out = jax.lax.map(one, [x.reshape((n, m) + x.shape[1:]) for x, b, z in zip(leaves, split, zero) if b and not z])
    return tree_map(lambda y: y.reshape((axis_size,) + y.shape[2:]), out)


# --------------------------------------------------------------------------------------------
# The wrapper.


def _is_float(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def _float_leaves(tree):
    return [x for x in tree_leaves(tree) if _is_float(x)]


def _with_float_leaves(tree, floats):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    it = iter(floats)
    return jax.tree_util.tree_unflatten(treedef, [next(it) if _is_float(x) else x for x in leaves])


def _pullback(fn, args, ct):
    """Cotangents of ``fn(*args)`` w.r.t. the floating leaves of ``args`` (a flat list)."""
    _, vjp = jax.vjp(lambda fl: fn(*_with_float_leaves(args, fl)), _float_leaves(args))
    return vjp(ct)[0]


def _broadcast_args(axis_size, in_batched, args):
    """Every floating leaf of ``args[1:]`` broadcast to the batch (axis 0); the integer leaves
    (demonstrations) too when any of them is batched. Returns the new args and whether the
    integer leaves carry the batch."""

    def bcast(x, b):
        return x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))

    rest, flags = tuple(args[1:]), tuple(in_batched[1:])
    ints_batched = any(b for x, b in zip(tree_leaves(rest), tree_leaves(flags)) if not _is_float(x))
    out = tree_map(lambda x, b: bcast(x, b) if (_is_float(x) or ints_batched) else x, rest, flags)
    return (args[0], *out), ints_batched


def shared_mdp_call(plain, batched, mdp, *args, stacked=None, item_elements=None):
    """``plain(mdp, *args)``, with a batching rule for ``jax.vmap``.

    Under ``vmap`` with ``mdp`` unbatched, ``batched(mdp, *args, demos_batched=...)`` runs instead,
    in chunks (:func:`chunk_size` of ``item_elements``, the size of the kernel's largest array per
    batch element; default S): every floating leaf of ``args`` then has the batch on axis 0
    (broadcast where it was not batched), the integer leaves too when ``demos_batched``; it
    returns ``plain``'s outputs with a leading batch axis. A stack of sparse dynamics
    (:func:`stacks_dynamics`) runs ``stacked(axis_size, in_batched, args)`` when given (an
    equivalent of ``jax.vmap(plain)`` on :func:`block_diagonal`); any other batch of MDPs runs the
    plain kernel vectorised. Gradients (``jax.grad`` inside or outside the ``vmap``) take the same
    paths: the pullback of a stack is ``jax.vjp`` of ``stacked``.
    """

    def runs_stacked(mdp, flags):
        return stacked is not None and stacks_dynamics(mdp, flags)
    item_elements = mdp.num_states if item_elements is None else item_elements

    def rule(axis_size, in_batched, *xs):
        in_batched = tuple(in_batched)
        if runs_stacked(xs[0], in_batched[0]):
            out = stacked(axis_size, in_batched, xs)
        elif any(tree_leaves(in_batched[0])):
            out = _vectorised(plain, in_batched, xs)
        else:
            xs, ints_batched = _broadcast_args(axis_size, in_batched, xs)
            out = _in_chunks(lambda *a: batched(xs[0], *a, demos_batched=ints_batched), axis_size,
                             chunk_size(item_elements, axis_size), xs[1:], ints_batched)
        return out, tree_map(lambda _: True, out)

    @custom_vmap
    def primal(*xs):
        return plain(*xs)

    primal.def_vmap(rule)

    @custom_vmap
    def pullback(xs, ct):
        return _pullback(plain, xs, ct)

    @pullback.def_vmap
    def pullback_rule(axis_size, in_batched, xs, ct):
        xs_b, ct_b = tuple(in_batched[0]), in_batched[1]
        xs = tuple(xs)
        ct = tree_map(lambda c, b: c if b else jnp.broadcast_to(c, (axis_size,) + c.shape), ct, ct_b)
        ct_b = tree_map(lambda _: True, ct_b)
        if runs_stacked(xs[0], xs_b[0]):
            # Every floating leaf broadcast to the batch, so that the block-diagonal kernel's
            # reverse pass gives each element its own cotangent (vmap semantics) for shared
            # leaves too; unused ones are compiled away.
            flags = tree_map(lambda x, b: True if _is_float(x) else b, xs, xs_b)
            bx = tree_map(lambda x, b: x if b or not _is_float(x) else jnp.broadcast_to(x, (axis_size,) + x.shape),
                          xs, xs_b)
            out = _pullback(lambda *a: stacked(axis_size, flags, a), bx, ct)
        elif any(tree_leaves(xs_b[0])):
            out = _vectorised(lambda a, c: _pullback(plain, a, c), (xs_b, ct_b), (xs, ct))
        else:
            bx, ints_batched = _broadcast_args(axis_size, xs_b, xs)
            mdp = xs[0]
            # The arguments' cotangents from the batched kernel (one per batch element, since
            # every floating argument was broadcast); the shared MDP's from the plain one, per
            # element as vmap requires (compiled away unless something differentiates the MDP).
            arg_ct = _in_chunks(
                lambda a, c: _pullback(lambda *b: batched(mdp, *b, demos_batched=ints_batched), a, c),
                axis_size, chunk_size(item_elements, axis_size), (bx[1:], ct), ints_batched)
            arg_axes = tree_map(lambda b: 0 if b else None, xs_b[1:])
            mdp_ct = jax.vmap(lambda a, c: _pullback(lambda m: plain(m, *a), (mdp,), c),
                              in_axes=(arg_axes, 0))(xs[1:], ct)
            out = [*mdp_ct, *arg_ct]
        return out, [True] * len(out)

    @jax.custom_vjp
    def call(*xs):
        return primal(*xs)

    def fwd(*xs):
        return primal(*xs), xs

    def bwd(xs, ct):
        flat = iter(pullback(xs, ct))
        return tuple(tree_map(lambda x: next(flat) if _is_float(x) else None, x) for x in xs)

    call.defvjp(fwd, bwd)
    return call(mdp, *args)


def each_column(log_policy_at):
    """``planning.log_policy_at`` on batch planes for per-element indices ``s``, ``a`` ``[N, M]``
    (batch element m reads its own column): the planes are viewed as ``[A, S·M]`` and ``s`` as
    the flat index ``s·M + m``."""

    def at(ops, b, s: Array, a: Array) -> Array:
        A, S, M = b.q.shape
        view = _FlatView(jnp.broadcast_to(ops.policy_mask, (A, S, M)).reshape(A, S * M),
                         jnp.broadcast_to(ops.terminal, (S, M)).reshape(S * M),
                         jnp.broadcast_to(ops.dead_end, (S, M)).reshape(S * M))
        flat = b._replace(q=b.q.reshape(A, S * M), q_max=b.q_max.reshape(S * M),
                          log_total=b.log_total.reshape(S * M))
        return log_policy_at(view, flat, s * M + jnp.arange(M), a)

    return at


class _FlatView:
    def __init__(self, policy_mask, terminal, dead_end):
        self.policy_mask = policy_mask
        self.terminal = terminal
        self.dead_end = dead_end
