"""The sparse forward step, Σ_b ``zeros[S].at[succ[b]].add(prob[b] * x)``, as a JAX primitive.

Why a primitive: under ``jax.vmap`` JAX's own scatter rule turns a scatter-add whose operand is
batched and whose indices are not into a scatter of M·N scalar updates with two-dimensional
indices, which XLA:CPU runs one update at a time: at S = 4096, M = 64 the vmapped forward pass
took 7.2 s against 0.62 s for a loop of single calls (benchmarks/batched.py). This primitive's
batching rule instead moves the batch of ``x`` last and scatter-adds contiguous rows of M values
per index (the layout of the explicit-batch kernels in ``maxent_jax/_batching.py``).

It is bilinear in ``(x, prob)`` and comes with a JVP rule (itself, on each tangent), a transpose
rule (gathers: Σ_b prob[b] · ct[succ[b]] for ``x``, x · ct[succ[b]] for ``prob``) and a batching
rule, so ``jit``, ``grad``, ``jvp``, ``vjp``, ``linearize``, ``hessian``, ``vmap`` and their
nestings all go through it (tests/test_push.py against the plain ``jnp`` scatter).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from maxent_jax import _kernels, _spmd
from maxent_jax._primitive_batch import batch_mask, batch_operands, native_lowering_on
from maxent_jax._primitive_batch import element as _element
from maxent_jax._primitive_batch import flags as _flags

Array = jax.Array


def push_rows(x: Array, prob: Array, succ: Array, num_rows: int | None = None) -> Array:
    """Σ_b ``zeros([R, *tail]).at[succ[b]].add(prob[b] * x)``: mass ``x`` ``[A, S, *tail]`` pushed
    along successor slots ``succ`` (int) and ``prob`` ``[B, A, S]`` into R = ``num_rows`` rows
    (default S; another R where the S states are one shard of a larger MDP's); returns
    ``[R, *tail]``. Indices follow XLA's scatter: a negative one counts from the end, one still
    outside ``[0, R)`` adds nothing."""
    return _push_p.bind(x, prob, succ, num_rows=int(succ.shape[-1] if num_rows is None else num_rows), batch=())


def _expand(p: Array, x: Array) -> Array:
    """``p`` ``[A, S]`` with trailing unit axes to broadcast against ``x`` ``[A, S, *tail]``."""
    return p.reshape(p.shape + (1,) * (x.ndim - 2))


def plain_push(x, prob, succ, *, num_rows):
    """The same computation in ``jnp`` (the primitive's implementation and its reference)."""
    tail = x.shape[2:]
    # One scatter-add of all B·A·S updates, computed in one elementwise pass: per successor slot,
    # XLA:CPU recomputed the mass x in each slot's update (4 passes at B = 4).
    updates = (prob.reshape(prob.shape + (1,) * (x.ndim - 2)) * x[None]).reshape((-1,) + tail)
    return jnp.zeros((num_rows,) + tail, x.dtype).at[succ.reshape(-1)].add(updates)


def plain_push_batch(x, prob, succ, *, num_rows, batch=()):
    """:func:`plain_push` on a batch (``batch``: one flag per operand, as in
    ``maxent_jax._backup``). With the dynamics shared the batch goes last, one contiguous row of
    N values per index: JAX's own scatter rule would make N·M scalar updates of two-dimensional
    indices, which XLA:CPU runs one update at a time."""
    if not any(batch):
        return plain_push(x, prob, succ, num_rows=num_rows)
    bx, bp, bs = batch
    if not (bp or bs):
        return jnp.moveaxis(plain_push(jnp.moveaxis(x, 0, -1), prob, succ, num_rows=num_rows), -1, 0)
    return jax.vmap(
        lambda a, p, i: plain_push(a, p, i, num_rows=num_rows), in_axes=tuple(0 if b else None for b in batch)
    )(x, prob, succ)


def _push_abstract_eval(x, prob, succ, *, num_rows, batch=()):
    bx = bool(batch) and batch[0]
    n = next((a.shape[0] for a, b in zip((x, prob, succ), batch) if b), None)
    tail = x.shape[3:] if bx else x.shape[2:]
    return jax.core.ShapedArray(((n,) if n is not None else ()) + (num_rows,) + tail, x.dtype)


_push_p = Primitive("maxent_push_rows")
_push_p.def_impl(plain_push_batch)
_push_p.def_abstract_eval(_push_abstract_eval)
_plain_push_lowering = mlir.lower_fun(plain_push_batch, multiple_results=False)
mlir.register_lowering(_push_p, _plain_push_lowering)


def _push_lowering_cpu(ctx, x, prob, succ, *, num_rows, batch=()):
    # On CPU, one native loop (maxent_jax/_kernels) where XLA:CPU computed the updates in one
    # loop and scattered them in another: in XLA's order of additions, or, from 65,536 updates
    # (and 16 R) on, in chunks of that order on XLA's threads, each into its own [R], added in
    # order. A batch's elements run on XLA's threads, each as an unbatched call.
    flags = _flags(batch, 3)
    ax, ap, asucc = (_element(a, f) for a, f in zip(ctx.avals_in, flags))
    dtype = np.dtype(ax.dtype)
    if (
        native_lowering_on(ctx)
        and ax.ndim == 2
        and dtype in (np.float32, np.float64)
        and np.dtype(ap.dtype) == dtype
        and np.dtype(asucc.dtype) == np.int32
        and ap.shape == asucc.shape
        and ax.shape == asucc.shape[1:]
        and num_rows >= 1
    ):
        targets = _kernels.targets()
        if targets is not None:
            sharded = _spmd.lower_sharded(
                ctx, "push", (x, prob, succ), {"num_rows": num_rows, "batch": batch}, _plain_push_lowering
            )
            if sharded is not None:
                return sharded
            return jax.ffi.ffi_lowering(targets["push", "f32" if dtype == np.float32 else "f64"])(
                ctx, x, prob, succ, threads=np.int32(_kernels.threads()), batched=batch_mask(flags)
            )
    return _plain_push_lowering(ctx, x, prob, succ, num_rows=num_rows, batch=batch)


mlir.register_lowering(_push_p, _push_lowering_cpu, platform="cpu")
_spmd.register(push=_push_p)  # under SPMD the lowering partitions the kernel


def _jvp(primals, tangents, *, num_rows, batch=()):
    x, prob, succ = primals
    tx, tp, _ = tangents
    push = lambda a, p: _push_p.bind(a, p, succ, num_rows=num_rows, batch=batch)  # noqa: E731
    out = push(x, prob)
    terms = []
    if type(tx) is not ad.Zero:
        terms.append(push(tx, prob))
    if type(tp) is not ad.Zero:
        terms.append(push(x, tp))
    if not terms:
        return out, ad.Zero.from_primal_value(out)
    return out, terms[0] if len(terms) == 1 else terms[0] + terms[1]


def _cotangent(ct, known, succ, want_x):
    """One element's transpose: the cotangent of x (``known`` = prob) or of prob (``known`` = x)."""
    gathered = [take_rows(ct, succ[b]) for b in range(succ.shape[0])]  # each [A, S, *tail]
    if want_x:
        ct_x = None
        for b, g in enumerate(gathered):
            term = _expand(known[b], g) * g
            ct_x = term if ct_x is None else ct_x + term
        return ct_x
    A, S = known.shape[:2]
    return jnp.stack([jnp.sum((known * g).reshape(A, S, -1), axis=-1) for g in gathered])


def _transpose(ct, x, prob, succ, *, num_rows, batch=()):
    if ad.is_undefined_primal(succ) or (ad.is_undefined_primal(x) and ad.is_undefined_primal(prob)):
        raise ValueError("push_rows is bilinear in (x, prob): one of them must be known to transpose it")
    want_x = ad.is_undefined_primal(x)
    if type(ct) is ad.Zero:
        return (ad.Zero(x.aval) if want_x else None, None if want_x else ad.Zero(prob.aval), None)
    known, target = (prob, x) if want_x else (x, prob)
    if any(batch):
        # the transpose on each element (its gathers under vmap); for an operand the batch
        # shares, the sum of the elements' cotangents
        bx, bp, bs = batch
        kb, tb = (bp, bx) if want_x else (bx, bp)
        res = jax.vmap(lambda c, k, i: _cotangent(c, k, i, want_x), in_axes=(0, 0 if kb else None, 0 if bs else None))(
            ct, known, succ
        )
        res = res if tb else res.sum(0)
    else:
        res = _cotangent(ct, known, succ, want_x)
    res = res.astype(target.aval.dtype)
    return (res, None, None) if want_x else (None, res, None)


def _batch(args, dims, *, num_rows, batch=()):
    # The same primitive on the batch (on axis 0, as the forward scan's carry has it), which the
    # CPU lowering runs in one native call.
    args, flags, unfold = batch_operands(args, dims, batch)
    return unfold(_push_p.bind(*args, num_rows=num_rows, batch=flags)), 0


ad.primitive_jvps[_push_p] = _jvp
ad.primitive_transposes[_push_p] = _transpose
batching.primitive_batchers[_push_p] = _batch


# --------------------------------------------------------------------------------------------
# The backups' gather v[idx] and its transpose, the scatter-add of rows, as a pair of primitives
# for the same reason: reverse mode turns every gather of the backward pass into a scatter-add,
# which JAX's batching rule makes one scalar update at a time (the vmapped gradient at S = 4096,
# M = 64 took 10.8 s against 1.6 s for the loop).


def take_rows(v: Array, idx: Array) -> Array:
    """``v[idx]``: ``v`` ``[R, *tail]``, int ``idx`` ``[*I]`` -> ``[*I, *tail]``."""
    return _take_p.bind(v, idx)


def add_rows(x: Array, idx: Array, num_rows: int) -> Array:
    """``zeros([num_rows, *tail]).at[idx].add(x)``: ``x`` ``[*I, *tail]``, int ``idx`` ``[*I]``."""
    return _add_p.bind(x, idx, num_rows=int(num_rows))


def plain_take(v, idx):
    return v[idx]


def plain_add(x, idx, *, num_rows):
    tail = x.shape[idx.ndim :]
    return jnp.zeros((num_rows,) + tail, x.dtype).at[idx.reshape(-1)].add(x.reshape((-1,) + tail))


_take_p = Primitive("maxent_take_rows")
_take_p.def_impl(plain_take)
_take_p.def_abstract_eval(lambda v, idx: jax.core.ShapedArray(idx.shape + v.shape[1:], v.dtype))
mlir.register_lowering(_take_p, mlir.lower_fun(plain_take, multiple_results=False))

_add_p = Primitive("maxent_add_rows")
_add_p.def_impl(plain_add)
_add_p.def_abstract_eval(lambda x, idx, *, num_rows: jax.core.ShapedArray((num_rows,) + x.shape[idx.ndim :], x.dtype))
mlir.register_lowering(_add_p, mlir.lower_fun(plain_add, multiple_results=False))


def _take_jvp(primals, tangents):
    v, idx = primals
    out = take_rows(v, idx)
    t = tangents[0]
    return out, (ad.Zero.from_primal_value(out) if type(t) is ad.Zero else take_rows(t, idx))


def _add_jvp(primals, tangents, *, num_rows):
    x, idx = primals
    out = add_rows(x, idx, num_rows)
    t = tangents[0]
    return out, (ad.Zero.from_primal_value(out) if type(t) is ad.Zero else add_rows(t, idx, num_rows))


def _take_transpose(ct, v, idx):
    if type(ct) is ad.Zero:
        return ad.Zero(v.aval), None
    return add_rows(ct, idx, v.aval.shape[0]), None


def _add_transpose(ct, x, idx, *, num_rows):
    if type(ct) is ad.Zero:
        return ad.Zero(x.aval), None
    return take_rows(ct, idx), None


def _take_batch(args, dims):
    v, idx = args
    bv, bi = dims
    if bi is None:
        out = take_rows(jnp.moveaxis(v, bv, -1), idx)
        return out, out.ndim - 1
    return jax.vmap(plain_take, in_axes=(bv, bi))(v, idx), 0


def _add_batch(args, dims, *, num_rows):
    x, idx = args
    bx, bi = dims
    if bi is None:
        out = add_rows(jnp.moveaxis(x, bx, -1), idx, num_rows)
        return out, out.ndim - 1
    return jax.vmap(lambda a, i: plain_add(a, i, num_rows=num_rows), in_axes=(bx, bi))(x, idx), 0


ad.primitive_jvps[_take_p] = _take_jvp
ad.primitive_jvps[_add_p] = _add_jvp
ad.primitive_transposes[_take_p] = _take_transpose
ad.primitive_transposes[_add_p] = _add_transpose
batching.primitive_batchers[_take_p] = _take_batch
batching.primitive_batchers[_add_p] = _add_batch
