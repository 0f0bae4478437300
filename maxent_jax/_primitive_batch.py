"""The batch of the native kernels' primitives (``maxent_jax/_backup.py``, ``maxent_jax/_push.py``).

Each primitive takes a static ``batch``: () for one call, else one flag per operand, True where
the operand has a leading batch axis of N (shared by the N elements where False); the outputs
then have a leading axis of N. Their batching rules build it (:func:`batch_operands`), and their
CPU lowerings pass it to the kernels as a bit mask (:func:`batch_mask`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import _kernels


def flags(batch, n):
    """One flag per operand (``()``: none batched)."""
    return tuple(batch) if batch else (False,) * n


def element(aval, batched):
    """The abstract value of one batch element of an operand."""
    return jax.core.ShapedArray(aval.shape[1:], aval.dtype) if batched else aval


def native_lowering_on(ctx) -> bool:
    """Whether a CPU lowering may call a native kernel: the kernels on, and the program not being
    exported (an exported program carries no custom call, so it runs wherever jax does)."""
    lowering_enabled = getattr(_kernels, "lowering_enabled", None)
    if lowering_enabled is not None:
        return lowering_enabled(ctx)
    params = getattr(ctx.module_context, "lowering_parameters", None)
    return _kernels.enabled() and not getattr(params, "for_export", False)


def batch_mask(flags) -> np.int32:
    """The kernels' ``batched`` attribute: bit i set where operand i has the leading batch axis."""
    return np.int32(sum(1 << i for i, b in enumerate(flags) if b))


def batch_operands(args, dims, batch):
    """The operands of a primitive call that ``jax.vmap`` batches on ``dims`` (None: unbatched),
    for a call with its own ``batch`` flags (see above): every batched operand's batch on axis 0,
    folded with the call's batch (axis 0 too) into one axis of N_vmap · N_call where the call is
    already batched (an operand batched in only one of the two is broadcast to both). Returns the
    operands, their flags, and the map from one batched output to the output with the vmap's
    batch on axis 0."""
    old = flags(batch, len(args))
    size = next(a.shape[d] for a, d in zip(args, dims) if d is not None)
    if not any(old):
        moved = [a if d is None else jnp.moveaxis(a, d, 0) for a, d in zip(args, dims)]
        return moved, tuple(d is not None for d in dims), lambda out: out
    inner = next(a.shape[1 if d == 0 else 0] for a, d, b in zip(args, dims, old) if b)
    out_args = []
    for a, d, b in zip(args, dims, old):
        if d is None and not b:
            out_args.append(a)
            continue
        if d is not None:
            a = jnp.moveaxis(a, d, 0)  # [size, inner, ...] (both batches) or [size, ...]
            if not b:
                a = jnp.broadcast_to(a[:, None], (size, inner) + a.shape[1:])
        else:
            a = jnp.broadcast_to(a[None], (size,) + a.shape)
        out_args.append(a.reshape((size * inner,) + a.shape[2:]))
    out_flags = tuple((d is not None) or b for d, b in zip(dims, old))
    return out_args, out_flags, lambda out: out.reshape((size, inner) + out.shape[1:])
