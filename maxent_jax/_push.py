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

from maxent_jax import _kernels

Array = jax.Array


def push_rows(x: Array, prob: Array, succ: Array) -> Array:
    """Σ_b ``zeros([S, *tail]).at[succ[b]].add(prob[b] * x)``: mass ``x`` ``[A, S, *tail]`` pushed
    along successor slots ``succ`` (int) and ``prob`` ``[B, A, S]``; returns ``[S, *tail]``."""
    return _push_p.bind(x, prob, succ)


def _expand(p: Array, x: Array) -> Array:
    """``p`` ``[A, S]`` with trailing unit axes to broadcast against ``x`` ``[A, S, *tail]``."""
    return p.reshape(p.shape + (1,) * (x.ndim - 2))


def plain_push(x, prob, succ):
    """The same computation in ``jnp`` (the primitive's implementation and its reference)."""
    S = succ.shape[-1]
    tail = x.shape[2:]
    # One scatter-add of all B·A·S updates, computed in one elementwise pass: per successor slot,
    # XLA:CPU recomputed the mass x in each slot's update (4 passes at B = 4).
    updates = (prob.reshape(prob.shape + (1,) * (x.ndim - 2)) * x[None]).reshape((-1,) + tail)
    return jnp.zeros((S,) + tail, x.dtype).at[succ.reshape(-1)].add(updates)


_push_p = Primitive("maxent_push_rows")
_push_p.def_impl(plain_push)
_push_p.def_abstract_eval(lambda x, prob, succ: jax.core.ShapedArray((succ.shape[-1],) + x.shape[2:], x.dtype))
_plain_push_lowering = mlir.lower_fun(plain_push, multiple_results=False)
mlir.register_lowering(_push_p, _plain_push_lowering)


def _push_lowering_cpu(ctx, x, prob, succ):
    # On CPU, one native loop (maxent_jax/_kernels) where XLA:CPU computed the updates in one
    # loop and scattered them in another: in XLA's order of additions, or, from 65,536 updates
    # (and 16 S) on, in chunks of that order on XLA's threads, each into its own [S], added in order.
    ax, ap, asucc = ctx.avals_in
    dtype = np.dtype(ax.dtype)
    if (_kernels.enabled() and ax.ndim == 2 and dtype in (np.float32, np.float64) and np.dtype(ap.dtype) == dtype
            and np.dtype(asucc.dtype) == np.int32 and ap.shape == asucc.shape and ax.shape == asucc.shape[1:]):
        targets = _kernels.targets()
        if targets is not None:
            return jax.ffi.ffi_lowering(targets["push", "f32" if dtype == np.float32 else "f64"])(
                ctx, x, prob, succ, threads=np.int32(_kernels.threads()))
    return _plain_push_lowering(ctx, x, prob, succ)


mlir.register_lowering(_push_p, _push_lowering_cpu, platform="cpu")


def _jvp(primals, tangents):
    x, prob, succ = primals
    tx, tp, _ = tangents
    out = push_rows(x, prob, succ)
    terms = []
    if type(tx) is not ad.Zero:
        terms.append(push_rows(tx, prob, succ))
    if type(tp) is not ad.Zero:
        terms.append(push_rows(x, tp, succ))
    if not terms:
        return out, ad.Zero.from_primal_value(out)
    return out, terms[0] if len(terms) == 1 else terms[0] + terms[1]


def _transpose(ct, x, prob, succ):
    if ad.is_undefined_primal(succ) or (ad.is_undefined_primal(x) and ad.is_undefined_primal(prob)):
        raise ValueError("push_rows is bilinear in (x, prob): one of them must be known to transpose it")
    if type(ct) is ad.Zero:
        return (ad.Zero(x.aval) if ad.is_undefined_primal(x) else None,
                ad.Zero(prob.aval) if ad.is_undefined_primal(prob) else None, None)
    gathered = [take_rows(ct, succ[b]) for b in range(succ.shape[0])]  # each [A, S, *tail]
    if ad.is_undefined_primal(x):
        ct_x = None
        for b, g in enumerate(gathered):
            term = _expand(prob[b], g) * g
            ct_x = term if ct_x is None else ct_x + term
        return ct_x, None, None
    A, S = x.shape[:2]
    ct_p = jnp.stack([jnp.sum((x * g).reshape(A, S, -1), axis=-1) for g in gathered])
    return None, ct_p.astype(prob.aval.dtype), None


def _batch(args, dims):
    x, prob, succ = args
    bx, bp, bs = dims
    if bp is None and bs is None:
        # Shared dynamics: the batch goes last, one contiguous row of M values per index.
        out = push_rows(jnp.moveaxis(x, bx, -1), prob, succ)
        return out, out.ndim - 1
    size = next(a.shape[d] for a, d in zip(args, dims) if d is not None)
    x, prob, succ = (jnp.moveaxis(a, d, 0) if d is not None else jnp.broadcast_to(a, (size,) + a.shape)
                     for a, d in zip(args, dims))
    return jax.vmap(plain_push)(x, prob, succ), 0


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
    tail = x.shape[idx.ndim:]
    return jnp.zeros((num_rows,) + tail, x.dtype).at[idx.reshape(-1)].add(x.reshape((-1,) + tail))


_take_p = Primitive("maxent_take_rows")
_take_p.def_impl(plain_take)
_take_p.def_abstract_eval(lambda v, idx: jax.core.ShapedArray(idx.shape + v.shape[1:], v.dtype))
mlir.register_lowering(_take_p, mlir.lower_fun(plain_take, multiple_results=False))

_add_p = Primitive("maxent_add_rows")
_add_p.def_impl(plain_add)
_add_p.def_abstract_eval(
    lambda x, idx, *, num_rows: jax.core.ShapedArray((num_rows,) + x.shape[idx.ndim:], x.dtype))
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
