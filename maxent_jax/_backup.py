"""One soft Bellman backup on a sparse MDP as native CPU loops: its value with a native reverse
mode (the likelihood's step), and its value and policy (soft_value_iteration's step).

``soft_value`` computes V_t from V_{t+1} as the jnp code of ``planning.soft_backup`` does, as a
``jax.custom_jvp`` over three primitives that run as one native loop over the states each on CPU
(``maxent_jax/_kernels/soft_backup.cc``):

- ``backup_value(v_next, reward, ...)`` ``[S]``: V_t itself;
- ``backup_jvp(dv_next, dreward; v_next, reward, ...)`` ``[S]``: its JVP in V_{t+1} and the reward,
  Σ_a π_a (dr_a + d · dc_a); linear in its first two arguments;
- ``backup_vjp(ct; v_next, reward, ...)`` ``(ct_v_next [S], ct_reward [A, S])``: its transpose, the
  step of reverse mode (one loop where XLA:CPU ran the jnp form as ~17).

``soft_policy`` (a fourth primitive, values ``[S]`` only) returns V_t, π_t and log π_t
``[A, S]`` as ``planning.soft_backup`` does; only its primal is native, and it computes only the
outputs a program reads (below).

The native loops run in chunks of states on XLA's CPU threads (the reverse step in two, the second
into a scratch cotangent that the lowering adds as a third output).

``backup_jvp`` and ``backup_vjp`` are each other's transpose. Their batching (``vmap``) rules run
the kernels on the batch (below). For the second order (``hessian``, ``jacfwd`` of ``grad``), the
JVPs of ``backup_value`` and ``backup_vjp`` keep the native kernels for their primal and compute
their tangents on kernels too: ``backup_jvp``, and ``backup_vjp_tangent`` (a fifth primitive,
the reverse step's tangent, on K tangent columns at once: ``hessian``'s); the other JVPs
differentiate the jnp definitions (:func:`plain_soft_value`, ``jax.jvp`` / ``jax.vjp`` of it). Those definitions are also
the primitives' lowering wherever the kernels do not run (other backends, a dtype other than float32 /
float64, more than 8 actions or 16 successors, ``MAXENT_JAX_NATIVE=0``, no compiler) and the
reference that tests/test_backup.py checks the kernels against. The tangents in the discount, the
probabilities and the boundary values are jnp's (rarely asked for; a ``SymbolicZero`` costs
nothing).

Arguments, shared by all three: ``v_next`` ``[S]``, or ``[S, G]`` for G columns (destinations)
sharing the MDP and the reward, which the kernels run G values at a time per state (one row of G
per successor gather); ``reward`` ``[A, S]`` (NEG at masked actions, log P added for
``ziebart2008``, as ``planning.backup_inputs`` builds it); ``discount`` ``[1]`` or ``[S]``;
``succ`` int32 / ``prob`` ``[B, A, S]``; ``pmask`` bool ``[A, S]`` (the policy's actions);
``terminal`` bool ``[S]`` or shaped as ``v_next``; ``v_terminal`` and the cotangent shaped as
``v_next``; ``causal`` (static): the continuation Σ_b p_b V_{t+1}(s'_b), else V_{t+1}(s'_0)
(``ziebart2008`` with one successor per action). The reward's cotangent is ``[A, S]``, summed over
the columns.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir
from jax.interpreters import partial_eval as pe

from maxent_jax import _kernels, _spmd
from maxent_jax._primitive_batch import batch_mask, batch_operands, native_lowering_on
from maxent_jax._primitive_batch import element as _element
from maxent_jax._primitive_batch import flags as _flags
from maxent_jax import _validation as V
from maxent_jax._push import _push_p, push_rows, take_rows
from maxent_jax.mdp import SparseMDP, backs_up_per_action, max_exps_and_total

Array = jax.Array

MAX_ACTIONS, MAX_SUCCESSORS = 8, 16  # soft_backup.cc: A a template argument, B a loop bound


def _softmax_terms(v_next, reward, discount, succ, prob, pmask, *, causal):
    """The backup's softmax arguments x_a, one per action, shaped as ``v_next``: Q_a where the
    policy may take a (NEG where Q_a <= IMPOSSIBLE), -inf elsewhere (jnp)."""
    B, A, _ = succ.shape
    # [S, G] values (a batch of G columns sharing the MDP and the reward): the per-state arrays
    # broadcast along the columns
    col = (lambda x: x[:, None]) if v_next.ndim == 2 else (lambda x: x)
    xs = []
    for a in range(A):
        if causal:
            c = col(prob[0, a]) * take_rows(v_next, succ[0, a])
            for b in range(1, B):
                c = c + col(prob[b, a]) * take_rows(v_next, succ[b, a])
        else:
            c = take_rows(v_next, succ[0, a])
        q = col(reward[a]) + col(discount) * c
        xs.append(jnp.where(col(pmask[a]), jnp.where(q <= V.IMPOSSIBLE, V.NEG, q), -jnp.inf))
    return xs


def plain_soft_value(v_next, reward, discount, succ, prob, pmask, terminal, *, causal):
    """log Σ_a exp(Q_a) at non-terminal states, 0 at terminal ones, shaped as ``v_next`` (jnp)."""
    m, _, total = max_exps_and_total(_softmax_terms(v_next, reward, discount, succ, prob, pmask, causal=causal))
    return jnp.where(_like(terminal, v_next), 0.0, m + jnp.log(total)).astype(v_next.dtype)


def softmax_policy(x, m, e, total, pmask, terminal, dead_end, v_terminal):
    """V, π and log π of a backup from its softmax over the actions (``x`` and ``e`` = exp(x - m)
    ``[A, S, ...]``, ``m`` and ``total`` ``[S, ...]``; any layout that broadcasts): V = m + log Σ,
    ``v_terminal`` at terminal states; π = softmax(x), uniform over the policy's actions at
    terminal states, 0 (log: NEG) off them and at dead ends. Returns (V, π, log π, log Σ)."""
    log_total = jnp.log(total)
    v = jnp.where(terminal, v_terminal, m + log_total)
    n_valid = pmask.sum(0).astype(x.dtype)
    pi = jnp.where(terminal, jnp.where(pmask, 1.0 / n_valid, 0.0), e / total)
    # (x - m) - log Σ: the log_softmax form keeps its precision when |q| is large in float32.
    log_pi = jnp.where(terminal, -jnp.log(n_valid), (x - m) - log_total)
    live = pmask & ~dead_end
    return v, jnp.where(live, pi, 0.0), jnp.where(live, log_pi, V.NEG), log_total


def plain_soft_policy(
    v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, dead_end, *, causal, keep=(True, True)
):
    """[V ``[S]``, π ``[A, S]``, log π ``[A, S]``] of one backup from V_{t+1} ``[S]``, as
    ``planning.soft_backup`` computes them (jnp); ``dead_end`` bool ``[S]``. ``keep``: whether π
    and log π are among the outputs (V always is)."""
    xs = _softmax_terms(v_next, reward, discount, succ, prob, pmask, causal=causal)
    m, es, total = max_exps_and_total(xs)
    v, pi, log_pi, _ = softmax_policy(jnp.stack(xs), m, jnp.stack(es), total, pmask, terminal, dead_end, v_terminal)
    return [x.astype(v_next.dtype) for x, k in zip((v, pi, log_pi), (True, *keep)) if k]


def _like(terminal, v):
    """``terminal`` ``[S]`` or shaped as ``v``, broadcastable against ``v``."""
    return terminal if terminal.ndim == v.ndim else terminal.reshape(terminal.shape + (1,) * (v.ndim - 1))


def _plain_jvp(dv_next, dreward, v_next, reward, discount, succ, prob, pmask, terminal, *, causal):
    f = lambda v, r: plain_soft_value(v, r, discount, succ, prob, pmask, terminal, causal=causal)  # noqa: E731
    return jax.jvp(f, (v_next, reward), (dv_next, dreward))[1]


def _plain_vjp(ct, v_next, reward, discount, succ, prob, pmask, terminal, *, causal):
    f = lambda v, r: plain_soft_value(v, r, discount, succ, prob, pmask, terminal, causal=causal)  # noqa: E731
    return list(jax.vjp(f, v_next, reward)[1](ct))


# Batches. Every primitive here takes a static ``batch``: () for one backup, else one flag per
# operand, True where the operand has a leading batch axis of N (shared by the N elements where
# False); the outputs then have a leading axis of N. The batching rules build it: a vmapped
# operand's batch moves to axis 0 (where a scan's carry already has it), the kernels run the N
# elements in one call (each as an unbatched call computes it, bit for bit), and the outputs
# stay batched on axis 0 for the next step. Nested vmaps fold into one batch axis.


def _prefix(flags, avals, args):
    """``avals`` (one element's outputs) with the batch's leading axis where ``flags`` has one."""
    n = next((a.shape[0] for a, b in zip(args, flags) if b), None)
    return [a if n is None else jax.core.ShapedArray((n,) + a.shape, a.dtype) for a in avals]


def _with_batch(plain):
    """``plain`` (one backup's jnp definition) on a batch: ``jax.vmap`` over the flagged operands."""

    def f(*args, batch=(), **params):
        if not any(batch):
            return plain(*args, **params)
        return jax.vmap(functools.partial(plain, **params), in_axes=tuple(0 if b else None for b in batch))(*args)

    return f


def _rows_out(v, succ):
    """One element's V_t: ``[S]`` or ``[S, G]`` (S = the successors' states) for values ``[R]`` /
    ``[R, G]`` (R = S but where the states are one shard of a larger MDP's)."""
    return jax.core.ShapedArray((succ.shape[-1],) + v.shape[1:], v.dtype)


def _jvp_abstract_eval(dv, dr, v, r, discount, succ, *rest, causal, batch=()):
    args = (dv, dr, v, r, discount, succ, *rest)
    b = _flags(batch, len(args))
    return _prefix(b, [_rows_out(_element(v, b[2]), _element(succ, b[5]))], args)[0]


def _vjp_abstract_eval(ct, v, r, *rest, causal, batch=()):
    args = (ct, v, r, *rest)
    b = _flags(batch, len(args))
    return _prefix(b, [_element(v, b[1]), _element(r, b[2])], args)


_jvp_p = Primitive("maxent_soft_backup_jvp")
_vjp_p = Primitive("maxent_soft_backup_vjp")
_vjp_p.multiple_results = True
_jvp_p.def_impl(_with_batch(_plain_jvp))
_vjp_p.def_impl(_with_batch(_plain_vjp))
_jvp_p.def_abstract_eval(_jvp_abstract_eval)
_vjp_p.def_abstract_eval(_vjp_abstract_eval)
mlir.register_lowering(_jvp_p, mlir.lower_fun(_with_batch(_plain_jvp), multiple_results=False))
_plain_vjp_lowering = mlir.lower_fun(_with_batch(_plain_vjp), multiple_results=True)
mlir.register_lowering(_vjp_p, _plain_vjp_lowering)


def kernels_cover(num_actions: int, num_successors: int, method: str) -> bool:
    """Whether the native kernels take backups of these sizes: at most 8 actions and 16
    successors (one for ``ziebart2008``), on a CPU backend. Whether they are on and built is
    decided when a program is lowered."""
    return (
        jax.default_backend() == "cpu"
        and num_actions <= MAX_ACTIONS
        and (num_successors <= MAX_SUCCESSORS if method == "causal" else num_successors == 1)
    )


def runs_natively(mdp, method: str) -> bool:
    """Whether the likelihood's backups of ``mdp`` run on the native kernels here: a SparseMDP
    whose backups run per action, of sizes :func:`kernels_cover` takes, the kernels on and a
    compiler found."""
    return (
        isinstance(mdp, SparseMDP)
        and backs_up_per_action(mdp)
        and _kernels.available()
        and kernels_cover(mdp.num_actions, mdp.successors.shape[-1], method)
    )


def _plain_value(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, *, causal):
    v = plain_soft_value(v_next, reward, discount, succ, prob, pmask, terminal, causal=causal)
    return jnp.where(_like(terminal, v), v_terminal, v)


def _value_abstract_eval(v, r, discount, v_terminal, succ, *rest, causal, batch=()):
    args = (v, r, discount, v_terminal, succ, *rest)
    b = _flags(batch, len(args))
    return _prefix(b, [_rows_out(_element(v, b[0]), _element(succ, b[4]))], args)[0]


_value_p = Primitive("maxent_soft_backup_value")
_value_p.def_impl(_with_batch(_plain_value))
_value_p.def_abstract_eval(_value_abstract_eval)
_plain_value_lowering = mlir.lower_fun(_with_batch(_plain_value), multiple_results=False)
mlir.register_lowering(_value_p, _plain_value_lowering)


def kernel_runs(v_next, reward, discount, succ, prob, pmask, terminal, *, causal, more=()) -> bool:
    """Whether the native kernels cover these (abstract) arguments of one batch element
    (``more``: the other arguments shaped as V_t, the cotangent or the boundary)."""
    B, A, S = succ.shape
    dtype = np.dtype(v_next.dtype)
    out = (S,) + v_next.shape[1:]
    return (
        dtype in (np.float32, np.float64)
        and A <= MAX_ACTIONS
        and (B <= MAX_SUCCESSORS if causal else B == 1)
        and np.dtype(succ.dtype) == np.int32
        and all(np.dtype(x.dtype) == dtype for x in (reward, discount, prob, *more))
        and v_next.ndim in (1, 2)
        and v_next.shape[0] >= 1
        and terminal.shape in ((S,), out)
        and all(x.shape == out for x in more)
        and reward.shape == pmask.shape == (A, S)
        and prob.shape == succ.shape
        and discount.shape in ((1,), (S,))
    )


def _native_lowering(kind, plain_lowering, split):
    """The CPU lowering of a primitive: the kernel ``kind`` where it runs, else ``plain_lowering``;
    ``split(avals)`` (one batch element's) -> (the backup's arguments, the other ones shaped as
    V_t), or None where the kernel does not take these shapes."""

    def lowering(ctx, *args, causal, batch=(), **params):
        flags = _flags(batch, len(args))
        parts = split([_element(a, f) for a, f in zip(ctx.avals_in, flags)])
        if parts is not None and native_lowering_on(ctx) and kernel_runs(*parts[0], causal=causal, more=parts[1]):
            targets = _kernels.targets()
            if targets is not None:
                sharded = _spmd.lower_sharded(
                    ctx, kind, args, dict(causal=causal, batch=batch, **params), plain_lowering
                )
                if sharded is not None:
                    return sharded
                dtype = "f32" if np.dtype(ctx.avals_in[0].dtype) == np.float32 else "f64"
                attrs = dict(causal=np.int32(causal), threads=np.int32(_kernels.threads()), batched=batch_mask(flags))
                if kind == "policy":
                    return _policy_kernel_lowering(targets[kind, dtype], ctx, args, attrs, parts[0], **params)
                if kind == "vjp":
                    return _vjp_kernel_lowering(targets[kind, dtype], ctx, args, attrs, parts[0], causal=causal)
                return jax.ffi.ffi_lowering(targets[kind, dtype])(ctx, *args, **attrs)
        elif any(flags) and native_lowering_on(ctx):
            warn_batch_falls_off(kind, ctx.avals_in)
        return plain_lowering(ctx, *args, causal=causal, batch=batch, **params)

    return lowering


_WARNED_BATCHES = set()


def warn_batch_falls_off(kind: str, avals) -> None:
    """One warning per kernel and process where a vmapped call runs the jnp definition although
    the kernels are on (shapes or dtypes the kernel does not take; docs/api.md, "Batching")."""
    if kind in _WARNED_BATCHES:
        return
    _WARNED_BATCHES.add(kind)
    shapes = ", ".join(f"{a.dtype}{list(a.shape)}" for a in avals)
    _kernels._warn(
        f"maxent_jax: a vmapped {kind} step of these operands ({shapes}) runs XLA's jnp definition, "
        "not the native kernel, which does not take them (docs/api.md, 'Batching')"
    )


# The reverse step runs in two chunks of states (on two threads where XLA has them) from this
# much work on: the second chunk scatters into a scratch copy of the cotangent, which costs
# R·G writes and adds.
_VJP_CHUNKED_MIN_UPDATES = 65_536
_VJP_CHUNKED_MIN_VALUES = 16_384


def _vjp_kernel_lowering(target, ctx, args, attrs, backup, *, causal):
    # Large backups run in two chunks of states (`split`), the second scattering into scratch:
    # the kernel's third buffer, shaped as v_next for one backup, else [0] (in a batch each
    # element allocates its own, the elements running on the threads).
    v, succ = backup[0], backup[3]  # one element's
    B, A, S = succ.shape
    n = S * int(np.prod(v.shape[1:], dtype=np.int64))
    two = n >= _VJP_CHUNKED_MIN_VALUES and n * A * (B if causal else 1) >= _VJP_CHUNKED_MIN_UPDATES
    scratch = v.size if two and int(attrs["batched"]) == 0 else 0
    avals = list(ctx.avals_out) + [jax.core.ShapedArray((scratch,), v.dtype)]
    outs = jax.ffi.ffi_lowering(target)(ctx.replace(avals_out=avals), *args, split=np.int32(two), **attrs)
    return list(outs[:2])


def _policy_kernel_lowering(target, ctx, args, attrs, backup, *, keep):
    # The kernel always returns three buffers: an output the program does not use (``keep``) is
    # a [0] one, which the kernel leaves alone.
    v = ctx.avals_out[0]
    lead = v.shape[:1] if v.ndim == 2 else ()  # [N, S] in a batch
    r = backup[1].shape
    avals = [v] + [jax.core.ShapedArray(lead + r if k else (0,), v.dtype) for k in keep]
    outs = jax.ffi.ffi_lowering(target)(ctx.replace(avals_out=avals), *args, **attrs)
    return [outs[0]] + [o for o, k in zip(outs[1:], keep) if k]


# The step of soft_value_iteration's backward pass on a sparse MDP: V, π and log π (the
# continuation gathers of every action, their softmax and the policy in one native loop over the
# states, run in chunks on XLA's threads, where XLA:CPU ran a gather fusion and ~10 elementwise
# ones per step). Only its primal runs natively: its JVP (so reverse mode too) is jnp's, primal
# included, which keeps the derivatives of soft_value_iteration what they were.
_policy_p = Primitive("maxent_soft_backup_policy")
_policy_p.multiple_results = True
_policy_p.def_impl(_with_batch(plain_soft_policy))


def _policy_abstract_eval(v, r, discount, v_terminal, succ, *rest, causal, keep, batch=()):
    del causal
    args = (v, r, discount, v_terminal, succ, *rest)
    b = _flags(batch, len(args))
    one = [_rows_out(_element(v, b[0]), _element(succ, b[4]))]
    one += [jax.core.ShapedArray(_element(r, b[1]).shape, v.dtype) for k in keep if k]
    return _prefix(b, one, args)


_policy_p.def_abstract_eval(_policy_abstract_eval)
_plain_policy_lowering = mlir.lower_fun(_with_batch(plain_soft_policy), multiple_results=True)
mlir.register_lowering(_policy_p, _plain_policy_lowering)


def soft_policy(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, dead_end, causal):
    """(V_t ``[S]``, π_t ``[A, S]``, log π_t ``[A, S]``) from V_{t+1} ``[R]`` (see the module's
    docstring for the arguments; ``v_terminal`` ``[S]``, ``dead_end`` bool ``[S]``). Where a
    program uses only some of them, the kernel computes only those (:func:`_policy_dce`)."""
    return _policy_p.bind(
        v_next,
        reward,
        discount,
        v_terminal,
        succ,
        prob,
        pmask,
        terminal,
        dead_end,
        causal=causal,
        keep=(True, True),
        batch=(),
    )


def _policy_dce(used_outputs, eqn):
    """Dead-code elimination of ``soft_policy``'s outputs (jit runs it on every program before
    lowering): π or log π that nothing reads leaves the equation (V stays, the scan's carry), so
    the kernel skips it (at S = 4096, A = 4, B = 4: -17 % of the kernel's time without log π,
    -32 % with V alone, in a standalone C++ loop; benchmarks/native_ab.py --outputs)."""
    if not any(used_outputs):
        return [False] * len(eqn.invars), None
    keep, used, present = eqn.params["keep"], iter(used_outputs[1:]), iter(eqn.outvars[1:])
    now = tuple(k and next(used) for k in keep)  # (π, log π) still computed
    outvars = [eqn.outvars[0]]
    for k, n in zip(keep, now):
        if k:
            o = next(present)
            if n:
                outvars.append(o)
    params = dict(eqn.params, keep=now)
    new = (
        eqn.replace(params=params, outvars=outvars)
        if hasattr(eqn, "replace")
        else eqn._replace(params=params, outvars=outvars)
    )
    return [True] * len(eqn.invars), new


if hasattr(pe, "dce_rules"):  # older JAX: no rule, every output computed
    pe.dce_rules[_policy_p] = _policy_dce


# value(v_next, reward, discount, v_terminal, succ, ...); vjp(ct, v_next, reward, discount, succ, ...);
# policy(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, dead_end)
mlir.register_lowering(
    _value_p, _native_lowering("value", _plain_value_lowering, lambda a: ((*a[:3], *a[4:]), (a[3],))), platform="cpu"
)
mlir.register_lowering(
    _policy_p,
    _native_lowering(
        "policy",
        _plain_policy_lowering,
        lambda a: ((*a[:3], *a[4:8]), (a[3],)) if a[0].ndim == 1 and a[8].shape == a[3].shape else None,
    ),
    platform="cpu",
)
mlir.register_lowering(_vjp_p, _native_lowering("vjp", _plain_vjp_lowering, lambda a: (a[1:], (a[0],))), platform="cpu")
_spmd.register(value=_value_p, policy=_policy_p, vjp=_vjp_p)  # under SPMD the lowerings partition the kernels


def _unbatch(ct, batched, out_batched):
    """A cotangent computed per batch element, for an operand the batch shares: its sum."""
    return ct.sum(0) if out_batched and not batched else ct


def _jvp_transpose(ct, dv_next, dreward, v_next, reward, *rest, causal, batch=()):
    if any(ad.is_undefined_primal(x) for x in (v_next, reward, *rest)):
        raise ValueError("backup_jvp is linear in its tangents only")
    b = _flags(batch, 4 + len(rest))
    out_b = any(b)
    ct = ad.instantiate_zeros(ct)
    ct_v, ct_r = _vjp_p.bind(ct, v_next, reward, *rest, causal=causal, batch=(True, *b[2:]) if out_b else ())
    return (
        _unbatch(ct_v, b[0], out_b) if ad.is_undefined_primal(dv_next) else None,
        _unbatch(ct_r, b[1], out_b) if ad.is_undefined_primal(dreward) else None,
        None,
        None,
        *([None] * len(rest)),
    )


def _vjp_transpose(cts, ct, v_next, reward, *rest, causal, batch=()):
    if any(ad.is_undefined_primal(x) for x in (v_next, reward, *rest)):
        raise ValueError("backup_vjp is linear in its cotangent only")
    b = _flags(batch, 3 + len(rest))
    out_b = any(b)
    c_v, c_r = (ad.instantiate_zeros(c) for c in cts)
    t = _jvp_p.bind(c_v, c_r, v_next, reward, *rest, causal=causal, batch=(True, True, *b[1:]) if out_b else ())
    return (_unbatch(t, b[0], out_b), None, None, *([None] * len(rest)))


ad.primitive_transposes[_jvp_p] = _jvp_transpose
ad.primitive_transposes[_vjp_p] = _vjp_transpose


def _differentiable(x):
    return jnp.issubdtype(x.dtype, jnp.inexact)


def _jvp_of(plain):
    """A JVP rule that differentiates the primitive's jnp definition (second-order derivatives)."""

    def rule(primals, tangents, **params):
        idx = [i for i, x in enumerate(primals) if _differentiable(x)]

        def f(*xs):
            args = list(primals)
            for i, x in zip(idx, xs):
                args[i] = x
            return plain(*args, **params)

        ts = [ad.instantiate_zeros(tangents[i]) for i in idx]
        return jax.jvp(f, [primals[i] for i in idx], ts)

    return rule


# Second order. Forward over reverse (``hessian``, ``jacfwd(grad)``) differentiates the reverse
# pass: the primal backups there are ``backup_value`` primitives (``soft_value``'s own JVP rule
# was applied when the first derivative was taken) and the reverse steps ``backup_vjp``. Both get
# JVP rules that keep the native kernels for their primal and compute the tangent from the
# kernels' primitives and a few elementwise ops; the other primitives, and tangents in the
# discount or the probabilities (rare), differentiate their jnp definitions.


def _value_jvp(primals, tangents, *, causal, batch=()):
    """``backup_value``'s JVP: the native backup, and ``backup_jvp`` on the tangents in V_{t+1}
    and the reward, plus the boundary's tangent at terminal states."""
    v_next, reward, discount, v_terminal, succ, prob, pmask, terminal = primals
    dv_next, dreward, ddiscount, dv_terminal, _, dprob, _, _ = tangents
    if type(ddiscount) is not ad.Zero or type(dprob) is not ad.Zero:
        return _value_jvp_of_plain(primals, tangents, causal=causal, batch=batch)
    out = _value_p.bind(*primals, causal=causal, batch=batch)
    b = _flags(batch, len(primals))
    jvp_batch = (b[0], b[1], b[0], b[1], b[2], b[4], b[5], b[6], b[7]) if any(b) else ()
    tangent = _jvp_p.bind(
        ad.instantiate_zeros(dv_next),
        ad.instantiate_zeros(dreward),
        v_next,
        reward,
        discount,
        succ,
        prob,
        pmask,
        terminal,
        causal=causal,
        batch=jvp_batch,
    )
    if type(dv_terminal) is not ad.Zero:
        at_terminal = lambda term, dvt: jnp.where(_like(term, dvt), dvt, 0.0)  # noqa: E731
        if b[3] or b[7]:
            at_terminal = jax.vmap(at_terminal, in_axes=(0 if b[7] else None, 0 if b[3] else None))
        tangent = tangent + at_terminal(terminal, dv_terminal)
    return out, tangent.astype(out.dtype)


def _vjp_tangent(
    ct, v_next, reward, discount, succ, prob, pmask, terminal, dct, dv_next, dreward, *, causal, batch_last=False
):
    """The tangent of one reverse step's outputs (ct_v_next, ct_reward) in its cotangent, V_{t+1}
    and the reward.

    With π_a the backup's policy, dQ_a = dr_a + d · Σ_b w_b dV_{t+1}(s'_b) where the action is
    live (the policy's, Q_a above IMPOSSIBLE; else 0) and dV = Σ_a π_a dQ_a, the reverse step
    g_a = ct · π_a has the tangent dg_a = π_a (dct + ct (dQ_a - dV)) at non-terminal states;
    ct_reward's tangent is dg (summed over the columns) and ct_v_next's is dg pushed back along
    the successors, d · w_b · dg_a into s'_b, by the push kernel, where the jnp form of the same
    derivative (``jax.jvp`` of ``jax.vjp`` of the backup) scatters once per successor slot and
    action. Values ``[R]`` or ``[R, G]`` (columns); ``batch_last``: the trailing axis of values
    ``[R, N]`` and of a reward ``[A, S, N]`` is a batch (not summed), and ct_v_next's tangent
    comes back ``[N, R]``."""
    B, A, _ = succ.shape
    nb = B if causal else 1
    # [A, S] arrays against values [A, S, G] (G columns, or a trailing batch)
    col = (lambda x: x[..., None]) if v_next.ndim == 2 else (lambda x: x)
    vs, dvs = take_rows(v_next, succ[:nb]), take_rows(dv_next, succ[:nb])  # [nb, A, S, (G)]
    c, dc = vs[0], dvs[0]
    if causal:
        c, dc = col(prob[0]) * c, col(prob[0]) * dc
        for b in range(1, nb):
            c, dc = c + col(prob[b]) * vs[b], dc + col(prob[b]) * dvs[b]
    d = col(discount)
    q = (reward if reward.ndim == 3 else col(reward)) + d * c  # [A, S, (G)]
    clamped, pm = q <= V.IMPOSSIBLE, col(pmask)
    live = pm & ~clamped
    x = jnp.where(pm, jnp.where(clamped, V.NEG, q), -jnp.inf)
    # the reductions over the actions as A - 1 elementwise ops, as max_exps_and_total does them, on
    # the stacked [A, ...] array: splitting it into max_exps_and_total's list and stacking the
    # exponentials back cost ~20% of a single Hessian (3.5 s against 4.3 s, S = 4096)
    m = x[0]
    for a in range(1, A):
        m = jnp.maximum(m, x[a])
    e = jnp.exp(x - jax.lax.stop_gradient(m))
    total = e[0]
    for a in range(1, A):
        total = total + e[a]
    pi = e / total
    dq = jnp.where(live, (dreward if dreward.ndim == 3 else col(dreward)) + d * dc, 0.0)
    pdq = pi * dq
    dv = pdq[0]
    for a in range(1, A):
        dv = dv + pdq[a]
    nonterminal = ~_like(terminal, ct)
    g, dg0 = jnp.where(nonterminal, ct, 0.0), jnp.where(nonterminal, dct, 0.0)
    dgs = jnp.where(live, pi * (dg0 + g * (dq - dv)), 0.0)  # [A, S, (G)]
    d_ct_reward = dgs.sum(-1) if dgs.ndim == 3 and not batch_last else dgs
    weights = prob[:nb] if causal else jnp.ones_like(prob[:1])
    if dgs.ndim == 2:
        d_ct_v = push_rows(dgs * d, weights, succ[:nb], v_next.shape[0])
    else:  # a trailing axis (columns, or the batch): the push kernel's batch of [A, S] pushes over it
        d_ct_v = _push_p.bind(
            jnp.moveaxis(dgs * d, -1, 0), weights, succ[:nb], num_rows=v_next.shape[0], batch=(True, False, False)
        )  # [G or N, R]
        if not batch_last:
            d_ct_v = d_ct_v.T
    return d_ct_v.astype(v_next.dtype), d_ct_reward.astype(reward.dtype)


# The reverse step's tangent on the native kernel (``MjSoftBackupVjpTangent*``): the primitive
# ``backup_vjp_tangent(ct, v_next, reward, discount, succ, prob, pmask, terminal, dct, dv_next,
# dreward)`` -> (d ct_v_next, d ct_reward), :func:`_vjp_tangent` for one element. Its static
# ``cols`` (True once a ``jax.vmap`` batches only the tangents: ``jacfwd``'s and ``hessian``'s
# columns) gives the three tangents and both outputs an axis of K columns after the batch's
# (``[N, K, ...]``), which share the element's primal step: the kernel computes a state's softmax
# once for all K columns, where the jnp form under two ``vmap``s recomputes and re-lays it out per
# column. Values ``[R]`` only (destinations' ``[R, G]`` keep the jnp form); under SPMD sharding and
# for ``jax.export`` it lowers the jnp form (which XLA's partitioner splits).
def _plain_tangent(ct, v_next, reward, discount, succ, prob, pmask, terminal, dct, dv_next, dreward, *, causal, cols):
    f = functools.partial(_vjp_tangent, causal=causal)
    if cols:
        f = jax.vmap(f, in_axes=(None,) * 8 + (0, 0, 0))
    return list(f(ct, v_next, reward, discount, succ, prob, pmask, terminal, dct, dv_next, dreward))


def _tangent_abstract_eval(*args, causal, cols, batch=()):
    del causal
    b = _flags(batch, len(args))
    v, r, dct = _element(args[1], b[1]), _element(args[2], b[2]), _element(args[8], b[8])
    lead = dct.shape[:1] if cols else ()
    return _prefix(
        b, [jax.core.ShapedArray(lead + v.shape, v.dtype), jax.core.ShapedArray(lead + r.shape, r.dtype)], args
    )


_tangent_p = Primitive("maxent_soft_backup_vjp_tangent")
_tangent_p.multiple_results = True
_tangent_p.def_impl(_with_batch(_plain_tangent))
_tangent_p.def_abstract_eval(_tangent_abstract_eval)
_plain_tangent_lowering = mlir.lower_fun(_with_batch(_plain_tangent), multiple_results=True)
mlir.register_lowering(_tangent_p, _plain_tangent_lowering)


def _tangent_lowering_cpu(ctx, *args, causal, cols, batch=()):
    flags = _flags(batch, len(args))
    el = [_element(a, f) for a, f in zip(ctx.avals_in, flags)]
    ct, v, r, discount, succ, prob, pmask, terminal, dct, dv, dr = el
    k = dct.shape[0] if cols else 1
    lead = (k,) if cols else ()
    if (
        native_lowering_on(ctx)
        and _spmd.mode(ctx) == "local"
        and v.ndim == 1
        and kernel_runs(v, r, discount, succ, prob, pmask, terminal, causal=causal, more=(ct,))
        and dct.shape == lead + ct.shape
        and dv.shape == lead + v.shape
        and dr.shape == lead + r.shape
        and all(x.dtype == v.dtype for x in (dct, dv, dr))
    ):
        targets = _kernels.targets()
        if targets is not None:
            dtype = "f32" if np.dtype(v.dtype) == np.float32 else "f64"
            attrs = dict(causal=np.int32(causal), threads=np.int32(_kernels.threads()), batched=batch_mask(flags))
            return jax.ffi.ffi_lowering(targets["tangent", dtype])(ctx, *args, **attrs)
    return _plain_tangent_lowering(ctx, *args, causal=causal, cols=cols, batch=batch)


mlir.register_lowering(_tangent_p, _tangent_lowering_cpu, platform="cpu")


def _tangent_batch(args, dims, *, causal, cols, batch=()):
    """``backup_vjp_tangent`` under ``jax.vmap``: a vmap of the tangents alone (the primal step
    shared) becomes the columns' axis, placed after the call's batch; any other one the call's
    batch (:func:`batch_operands`)."""
    if cols or any(d is not None for d in dims[:8]):
        args, flags, unfold = batch_operands(args, dims, batch)
        out = _tangent_p.bind(*args, causal=causal, cols=cols, batch=flags)
        return [unfold(o) for o in out], [0, 0]
    b = _flags(batch, len(args))
    at = 1 if any(b) else 0  # the columns' axis: after the call's batch
    k = next(a.shape[d] for a, d in zip(args, dims) if d is not None)
    moved = list(args[:8])
    for a, d, flagged in zip(args[8:], dims[8:], b[8:]):
        if d is None:
            # a tangent the vmap does not batch: the same for every column
            a = jnp.broadcast_to(
                jnp.expand_dims(a, 1 if flagged else 0), a.shape[:1] + (k,) + a.shape[1:] if flagged else (k,) + a.shape
            )
        else:
            a = jnp.moveaxis(a, d, 1 if flagged else 0)
        moved.append(a)
    out = _tangent_p.bind(*moved, causal=causal, cols=True, batch=batch)
    return out, [at, at]


batching.primitive_batchers[_tangent_p] = _tangent_batch


def _tangent_transpose(cts, *args, causal, cols, batch=()):
    primals, tangents = args[:8], args[8:]
    if any(ad.is_undefined_primal(x) for x in primals):
        raise ValueError("backup_vjp_tangent is linear in its tangents only")
    undefined = [ad.is_undefined_primal(t) for t in tangents]
    f = _with_batch(_plain_tangent)

    def linear(*ts):
        it = iter(ts)
        full = [next(it) if u else t for t, u in zip(tangents, undefined)]
        return f(*primals, *full, causal=causal, cols=cols, batch=batch)

    avals = [t.aval for t, u in zip(tangents, undefined) if u]
    cts = [ad.instantiate_zeros(c) for c in cts]
    out = iter(jax.linear_transpose(linear, *avals)(cts))
    return (*([None] * 8), *(next(out) if u else None for u in undefined))


ad.primitive_transposes[_tangent_p] = _tangent_transpose
ad.primitive_jvps[_tangent_p] = _jvp_of(_with_batch(_plain_tangent))


def _vjp_jvp(primals, tangents, *, causal, batch=()):
    """``backup_vjp``'s JVP: the native reverse step for the primal and :func:`_vjp_tangent` for
    the tangent, batched as the call is."""
    ct, v_next, reward, discount, succ, prob, pmask, terminal = primals
    dct, dv_next, dreward, ddiscount, _, dprob, _, _ = tangents
    if type(ddiscount) is not ad.Zero or type(dprob) is not ad.Zero:
        return _vjp_jvp_of_plain(primals, tangents, causal=causal, batch=batch)
    out = _vjp_p.bind(*primals, causal=causal, batch=batch)
    args = (*primals, *(ad.instantiate_zeros(t) for t in (dct, dv_next, dreward)))
    b = _flags(batch, len(primals))
    el = [_element(getattr(x, "aval", x), f) for x, f in zip(primals, b)]
    if _kernels.enabled() and el[1].ndim == 1 and kernel_runs(*el[1:], causal=causal, more=(el[0],)):
        # the native tangent kernel (the lowering falls back to the jnp form where it cannot run)
        return out, _tangent_p.bind(*args, causal=causal, cols=False, batch=(*b, *b[:3]) if any(b) else ())
    if any(b) and not any(b[3:]) and v_next.ndim - b[1] == 1:
        # values and rewards batched on one MDP: the batch as the trailing axis, where each
        # successor's gather reads a contiguous row of N values and the push kernel runs the N
        # pushes in one call; the batch's operands move there once per step
        last = lambda x, flagged: jnp.moveaxis(x, 0, -1) if flagged else x  # noqa: E731
        n = next(x.shape[0] for x, flagged in zip(args[:3], b[:3]) if flagged)
        ct, v_next, reward = (last(x, flagged) for x, flagged in zip(args[:3], b[:3]))
        dct, dv_next, dreward = (last(x, flagged) for x, flagged in zip(args[8:], b[:3]))
        ct, v_next, dct, dv_next = (
            jnp.broadcast_to(x if x.ndim == 2 else x[:, None], x.shape[:1] + (n,)) for x in (ct, v_next, dct, dv_next)
        )
        d_ct_v, d_ct_r = _vjp_tangent(
            ct, v_next, reward, *args[3:8], dct, dv_next, dreward, causal=causal, batch_last=True
        )
        if d_ct_r.ndim == 2:
            d_ct_r = jnp.broadcast_to(d_ct_r[..., None], d_ct_r.shape + (n,))
        return out, [d_ct_v, jnp.moveaxis(d_ct_r, -1, 0)]
    f = functools.partial(_vjp_tangent, causal=causal)
    if any(b):
        f = jax.vmap(f, in_axes=tuple(0 if x else None for x in (*b, *b[:3])))
    return out, list(f(*args))


_value_jvp_of_plain = _jvp_of(_with_batch(_plain_value))
_vjp_jvp_of_plain = _jvp_of(_with_batch(_plain_vjp))
ad.primitive_jvps[_value_p] = _value_jvp
ad.primitive_jvps[_policy_p] = _jvp_of(_with_batch(plain_soft_policy))
ad.primitive_jvps[_jvp_p] = _jvp_of(_with_batch(_plain_jvp))
ad.primitive_jvps[_vjp_p] = _vjp_jvp


def _batch_rule(prim):
    """The batching rule of a backup primitive: the same primitive on the batch (see
    :func:`batch_operands`), which its CPU lowering runs on the native kernels in one call."""

    def rule(args, dims, *, batch=(), **params):
        args, flags, unfold = batch_operands(args, dims, batch)
        out = prim.bind(*args, batch=flags, **params)
        if prim.multiple_results:
            return [unfold(o) for o in out], [0] * len(out)
        return unfold(out), 0

    return rule


for _p in (_value_p, _policy_p, _jvp_p, _vjp_p):
    batching.primitive_batchers[_p] = _batch_rule(_p)


@functools.partial(jax.custom_jvp, nondiff_argnums=(8,))
def soft_value(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, causal):
    """V_t ``[S]`` from V_{t+1}: the boundary ``v_terminal`` ``[S]`` at terminal states, else
    log Σ_a exp(Q_a) (see the module's docstring for the arguments)."""
    return _value_p.bind(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, causal=causal, batch=())


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def _soft_value_jvp(causal, primals, tangents):
    v_next, reward, discount, v_terminal, succ, prob, pmask, terminal = primals
    dv_next, dreward, ddiscount, dv_terminal, _, dprob, _, _ = tangents
    out = soft_value(*primals, causal)
    terms = []
    if not (_is_zero(dv_next) and _is_zero(dreward)):
        dv_next = jnp.zeros_like(v_next) if _is_zero(dv_next) else dv_next
        dreward = jnp.zeros_like(reward) if _is_zero(dreward) else dreward
        terms.append(
            _jvp_p.bind(
                dv_next, dreward, v_next, reward, discount, succ, prob, pmask, terminal, causal=causal, batch=()
            )
        )
    if not (_is_zero(ddiscount) and _is_zero(dprob)):
        f = lambda d, p: plain_soft_value(v_next, reward, d, succ, p, pmask, terminal, causal=causal)  # noqa: E731
        terms.append(
            jax.jvp(
                f,
                (discount, prob),
                (
                    jnp.zeros_like(discount) if _is_zero(ddiscount) else ddiscount,
                    jnp.zeros_like(prob) if _is_zero(dprob) else dprob,
                ),
            )[1]
        )
    if not _is_zero(dv_terminal):
        terms.append(jnp.where(_like(terminal, dv_terminal), dv_terminal, 0.0))
    if not terms:
        return out, jnp.zeros_like(out)
    tangent = terms[0]
    for t in terms[1:]:
        tangent = tangent + t
    return out, tangent.astype(out.dtype)


soft_value.defjvp(_soft_value_jvp, symbolic_zeros=True)
