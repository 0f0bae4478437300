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

``backup_jvp`` and ``backup_vjp`` are each other's transpose. The JVP (second order: ``hessian``,
``jacfwd`` of ``grad``) and batching (``vmap``) rules of all three differentiate or vmap their jnp
definitions (:func:`plain_soft_value`, ``jax.jvp`` / ``jax.vjp`` of it); those definitions are also
their lowering wherever the kernels do not run (other backends, a dtype other than float32 /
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

from maxent_jax import _kernels
from maxent_jax import _validation as V
from maxent_jax._push import take_rows
from maxent_jax.mdp import SparseMDP, backs_up_per_action, max_exps_and_total

Array = jax.Array

MAX_ACTIONS, MAX_SUCCESSORS = 8, 16  # soft_backup.cc: A a template argument, B a loop bound


def _softmax_terms(v_next, reward, discount, succ, prob, pmask, *, causal):
    """The backup's softmax arguments x_a, one per action, shaped as ``v_next``: Q_a where the
    policy may take a (NEG where Q_a <= IMPOSSIBLE), -inf elsewhere (jnp)."""
    B, A, _ = succ.shape
    # [S, G] values (a batch of G columns sharing the MDP and the reward): the per-state arrays
    # broadcast along the columns
    col = (lambda x: x[:, None]) if v_next.ndim == 2 else (lambda x: x)  # noqa: E731
    xs = []
    for a in range(A):
        if causal:
            c = col(prob[0, a]) * take_rows(v_next, succ[0, a])
            for b in range(1, B):
                c = c + col(prob[b, a]) * take_rows(v_next, succ[b, a])
        else:
            c = take_rows(v_next, succ[0, a])
        q = col(reward[a]) + col(discount) * c
        xs.append(jnp.where(col(pmask[a]), jnp.where(q > V.IMPOSSIBLE, q, V.NEG), -jnp.inf))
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


def plain_soft_policy(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, dead_end, *, causal,
                      keep=(True, True)):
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


_jvp_p = Primitive("maxent_soft_backup_jvp")
_vjp_p = Primitive("maxent_soft_backup_vjp")
_vjp_p.multiple_results = True
_jvp_p.def_impl(_plain_jvp)
_vjp_p.def_impl(_plain_vjp)
_jvp_p.def_abstract_eval(lambda dv, dr, v, *_, causal: jax.core.ShapedArray(v.shape, v.dtype))
_vjp_p.def_abstract_eval(lambda ct, v, r, *_, causal: [jax.core.ShapedArray(v.shape, v.dtype),
                                                       jax.core.ShapedArray(r.shape, r.dtype)])
mlir.register_lowering(_jvp_p, mlir.lower_fun(_plain_jvp, multiple_results=False))
_plain_vjp_lowering = mlir.lower_fun(_plain_vjp, multiple_results=True)
mlir.register_lowering(_vjp_p, _plain_vjp_lowering)


def kernels_cover(num_actions: int, num_successors: int, method: str) -> bool:
    """Whether the native kernels take backups of these sizes: at most 8 actions and 16
    successors (one for ``ziebart2008``), on a CPU backend. Whether they are on and built is
    decided when a program is lowered."""
    return (jax.default_backend() == "cpu" and num_actions <= MAX_ACTIONS
            and (num_successors <= MAX_SUCCESSORS if method == "causal" else num_successors == 1))


def runs_natively(mdp, method: str) -> bool:
    """Whether the likelihood's backups of ``mdp`` run on the native kernels here: a SparseMDP
    whose backups run per action, of sizes :func:`kernels_cover` takes, the kernels on and a
    compiler found."""
    return (isinstance(mdp, SparseMDP) and backs_up_per_action(mdp) and _kernels.available()
            and kernels_cover(mdp.num_actions, mdp.successors.shape[-1], method))


def _plain_value(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, *, causal):
    v = plain_soft_value(v_next, reward, discount, succ, prob, pmask, terminal, causal=causal)
    return jnp.where(_like(terminal, v), v_terminal, v)


_value_p = Primitive("maxent_soft_backup_value")
_value_p.def_impl(_plain_value)
_value_p.def_abstract_eval(lambda v, *_, causal: jax.core.ShapedArray(v.shape, v.dtype))
_plain_value_lowering = mlir.lower_fun(_plain_value, multiple_results=False)
mlir.register_lowering(_value_p, _plain_value_lowering)


def kernel_runs(v_next, reward, discount, succ, prob, pmask, terminal, *, causal, more=()) -> bool:
    """Whether the native kernels cover these (abstract) arguments (``more``: the other arguments
    shaped as ``v_next``, the cotangent or the boundary)."""
    B, A, S = succ.shape
    dtype = np.dtype(v_next.dtype)
    return (_kernels.enabled() and dtype in (np.float32, np.float64) and A <= MAX_ACTIONS
            and (B <= MAX_SUCCESSORS if causal else B == 1) and np.dtype(succ.dtype) == np.int32
            and all(np.dtype(x.dtype) == dtype for x in (reward, discount, prob, *more))
            and v_next.shape[:1] == (S,) and v_next.ndim <= 2 and terminal.shape in ((S,), v_next.shape)
            and all(x.shape == v_next.shape for x in more)
            and reward.shape == pmask.shape == (A, S) and prob.shape == succ.shape
            and discount.shape in ((1,), (S,)))


def _native_lowering(kind, plain_lowering, split):
    """The CPU lowering of a primitive: the kernel ``kind`` where it runs, else ``plain_lowering``;
    ``split(avals)`` -> (the backup's arguments, the other ones shaped as ``v_next``), or None
    where the kernel does not take these shapes."""

    def lowering(ctx, *args, causal, **params):
        parts = split(ctx.avals_in)
        if parts is not None and kernel_runs(*parts[0], causal=causal, more=parts[1]):
            targets = _kernels.targets()
            if targets is not None:
                dtype = "f32" if np.dtype(ctx.avals_in[0].dtype) == np.float32 else "f64"
                if kind == "policy":
                    return _policy_kernel_lowering(targets[kind, dtype], ctx, args, causal=causal, **params)
                if kind == "vjp":
                    return _vjp_kernel_lowering(targets[kind, dtype], ctx, args, causal=causal)
                return jax.ffi.ffi_lowering(targets[kind, dtype])(ctx, *args, causal=np.int32(causal),
                                                                  threads=np.int32(_kernels.threads()))
        return plain_lowering(ctx, *args, causal=causal, **params)

    return lowering


# The reverse step runs in two chunks of states (on two threads where XLA has them) from this
# much work on: the second chunk scatters into a scratch copy of the cotangent, which costs
# S·G writes and adds.
_VJP_CHUNKED_MIN_UPDATES = 65_536
_VJP_CHUNKED_MIN_VALUES = 16_384


def _vjp_kernel_lowering(target, ctx, args, *, causal):
    # The kernel's third buffer is its scratch: shaped as v_next where it runs in two chunks, else [0].
    v = ctx.avals_in[1]
    B, A, _ = ctx.avals_in[4].shape  # succ
    two = v.size >= _VJP_CHUNKED_MIN_VALUES and v.size * A * (B if causal else 1) >= _VJP_CHUNKED_MIN_UPDATES
    avals = list(ctx.avals_out) + [jax.core.ShapedArray((v.size if two else 0,), v.dtype)]
    outs = jax.ffi.ffi_lowering(target)(ctx.replace(avals_out=avals), *args, causal=np.int32(causal),
                                        threads=np.int32(_kernels.threads()))
    return list(outs[:2])


def _policy_kernel_lowering(target, ctx, args, *, causal, keep):
    # The kernel always returns three buffers: an output the program does not use (``keep``) is
    # a [0] one, which the kernel leaves alone.
    v, r = ctx.avals_in[:2]
    avals = [v] + [jax.core.ShapedArray(r.shape if k else (0,), v.dtype) for k in keep]
    outs = jax.ffi.ffi_lowering(target)(ctx.replace(avals_out=avals), *args, causal=np.int32(causal),
                                        threads=np.int32(_kernels.threads()))
    return [outs[0]] + [o for o, k in zip(outs[1:], keep) if k]


# The step of soft_value_iteration's backward pass on a sparse MDP: V, π and log π (the
# continuation gathers of every action, their softmax and the policy in one native loop over the
# states, run in chunks on XLA's threads, where XLA:CPU ran a gather fusion and ~10 elementwise
# ones per step). Only its primal runs natively: its JVP (so reverse mode too) is jnp's, primal
# included, which keeps the derivatives of soft_value_iteration what they were.
_policy_p = Primitive("maxent_soft_backup_policy")
_policy_p.multiple_results = True
_policy_p.def_impl(plain_soft_policy)


def _policy_abstract_eval(v, r, *_, causal, keep):
    del causal
    return [jax.core.ShapedArray(v.shape, v.dtype)] + [jax.core.ShapedArray(r.shape, v.dtype) for k in keep if k]


_policy_p.def_abstract_eval(_policy_abstract_eval)
_plain_policy_lowering = mlir.lower_fun(plain_soft_policy, multiple_results=True)
mlir.register_lowering(_policy_p, _plain_policy_lowering)


def soft_policy(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, dead_end, causal):
    """(V_t ``[S]``, π_t ``[A, S]``, log π_t ``[A, S]``) from V_{t+1} ``[S]`` (see the module's
    docstring for the arguments; ``v_terminal`` ``[S]``, ``dead_end`` bool ``[S]``). Where a
    program uses only some of them, the kernel computes only those (:func:`_policy_dce`)."""
    return _policy_p.bind(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, dead_end,
                          causal=causal, keep=(True, True))


def _policy_dce(used_outputs, eqn):
    """Dead-code elimination of ``soft_policy``'s outputs (jit runs it on every program before
    lowering): π or log π that nothing reads leaves the equation (V stays, the scan's carry), so
    the kernel skips it. At S = 4096, A = 4, B = 4 that is -17 % of the kernel's time without
    log π and -32 % with V alone in a standalone C++ loop; in soft_value_iteration itself ~10 %
    for V alone and within the noise for π (benchmarks page, round 8)."""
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
    new = eqn.replace(params=params, outvars=outvars) if hasattr(eqn, "replace") else eqn._replace(
        params=params, outvars=outvars)
    return [True] * len(eqn.invars), new


if hasattr(pe, "dce_rules"):  # older JAX: no rule, every output computed
    pe.dce_rules[_policy_p] = _policy_dce


# value(v_next, reward, discount, v_terminal, succ, ...); vjp(ct, v_next, reward, discount, succ, ...);
# policy(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, dead_end)
mlir.register_lowering(_value_p, _native_lowering(
    "value", _plain_value_lowering, lambda a: ((*a[:3], *a[4:]), (a[3],))), platform="cpu")
mlir.register_lowering(_policy_p, _native_lowering(
    "policy", _plain_policy_lowering,
    lambda a: ((*a[:3], *a[4:8]), (a[3],)) if a[0].ndim == 1 and a[8].shape == a[0].shape else None),
    platform="cpu")
mlir.register_lowering(_vjp_p, _native_lowering(
    "vjp", _plain_vjp_lowering, lambda a: (a[1:], (a[0],))), platform="cpu")


def _jvp_transpose(ct, dv_next, dreward, v_next, reward, *rest, causal):
    if any(ad.is_undefined_primal(x) for x in (v_next, reward, *rest)):
        raise ValueError("backup_jvp is linear in its tangents only")
    ct = ad.instantiate_zeros(ct)
    ct_v, ct_r = _vjp_p.bind(ct, v_next, reward, *rest, causal=causal)
    return (ct_v if ad.is_undefined_primal(dv_next) else None,
            ct_r if ad.is_undefined_primal(dreward) else None, None, None, *([None] * len(rest)))


def _vjp_transpose(cts, ct, v_next, reward, *rest, causal):
    if any(ad.is_undefined_primal(x) for x in (v_next, reward, *rest)):
        raise ValueError("backup_vjp is linear in its cotangent only")
    c_v, c_r = (ad.instantiate_zeros(c) for c in cts)
    return (_jvp_p.bind(c_v, c_r, v_next, reward, *rest, causal=causal), None, None, *([None] * len(rest)))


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


ad.primitive_jvps[_value_p] = _jvp_of(_plain_value)
ad.primitive_jvps[_policy_p] = _jvp_of(plain_soft_policy)
ad.primitive_jvps[_jvp_p] = _jvp_of(_plain_jvp)
ad.primitive_jvps[_vjp_p] = _jvp_of(_plain_vjp)


def _batch_of(plain, multiple_results):
    def rule(args, dims, **params):
        out = jax.vmap(functools.partial(plain, **params), in_axes=tuple(dims))(*args)
        return (out, [0] * len(out)) if multiple_results else (out, 0)

    return rule


batching.primitive_batchers[_value_p] = _batch_of(_plain_value, False)
batching.primitive_batchers[_policy_p] = _batch_of(plain_soft_policy, True)
batching.primitive_batchers[_jvp_p] = _batch_of(_plain_jvp, False)
batching.primitive_batchers[_vjp_p] = _batch_of(_plain_vjp, True)


@functools.partial(jax.custom_jvp, nondiff_argnums=(8,))
def soft_value(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, causal):
    """V_t ``[S]`` from V_{t+1}: the boundary ``v_terminal`` ``[S]`` at terminal states, else
    log Σ_a exp(Q_a) (see the module's docstring for the arguments)."""
    return _value_p.bind(v_next, reward, discount, v_terminal, succ, prob, pmask, terminal, causal=causal)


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
        terms.append(_jvp_p.bind(dv_next, dreward, v_next, reward, discount, succ, prob, pmask, terminal,
                                 causal=causal))
    if not (_is_zero(ddiscount) and _is_zero(dprob)):
        f = lambda d, p: plain_soft_value(v_next, reward, d, succ, p, pmask, terminal, causal=causal)  # noqa: E731
        terms.append(jax.jvp(f, (discount, prob), (jnp.zeros_like(discount) if _is_zero(ddiscount) else ddiscount,
                                                   jnp.zeros_like(prob) if _is_zero(dprob) else dprob))[1])
    if not _is_zero(dv_terminal):
        terms.append(jnp.where(_like(terminal, dv_terminal), dv_terminal, 0.0))
    if not terms:
        return out, jnp.zeros_like(out)
    tangent = terms[0]
    for t in terms[1:]:
        tangent = tangent + t
    return out, tangent.astype(out.dtype)


soft_value.defjvp(_soft_value_jvp, symbolic_zeros=True)
