"""The native kernels under SPMD sharding: each device runs them on its own rows of states.

The kernels are XLA custom calls, which XLA's SPMD partitioner cannot split: left alone it
all-gathers every operand and runs the whole backup on every device. Where a program is
partitioned over several devices (``jit`` over sharded inputs, ``maxent_jax.sharding.shard_states``)
the CPU lowering of each kernel primitive (``maxent_jax/_backup.py``, ``maxent_jax/_push.py``)
instead lowers :func:`lower_sharded`: a ``jax.experimental.custom_partitioning`` call whose per-device
body binds the same primitive on local blocks:

- the per-state arrays (reward, successors, probabilities, masks, boundary values, the
  cotangent) stay split along the state axis: each device takes its rows ``[S / n]``, whose
  successor indices are global rows of the value vector;
- the value vector ``v_next`` is gathered whole, one all-gather of ``[S]`` (``[S, G]``,
  ``[N, S]``) per backup, which the partitioner inserts;
- outputs scattered into rows of ``v_next`` (the reverse step's ``ct_v_next``, the forward push)
  are each device's partial sums over its own states, reduce-scattered back to ``[S / n]`` rows;
- a column axis of ``v_next`` (destinations) or a batch axis (the primitives' ``batch``, from
  ``jax.vmap``) sharded over other mesh axes stays split; the reward's cotangent, a sum over
  the columns, is summed over theirs.

Inside ``shard_map`` with every mesh axis manual (``sharded_vmap``: goal sharding) the program is
already per device and the kernel lowers as on one device. Where a program cannot be partitioned
this way (a ``shard_map`` with only some axes manual, shardings without a named mesh) the
primitive lowers its jnp definition, which XLA's partitioner splits: :func:`mode` says which. A
program lowered for ``jax.export`` lowers the jnp definitions before this module is asked
(``_primitive_batch.native_lowering_on``).

The partition rule reads the shardings the partitioner proposes: the state axis is split over
the mesh axes that split the state dimension of the first per-state operand (then of the
results) that has one, as far as they divide S; the columns likewise. Every other dimension
(actions, successor slots) is replicated.
"""

from __future__ import annotations

import re

import jax
from jax._src import dispatch, sharding_impls
from jax.experimental.custom_partitioning import custom_partitioning
from jax.interpreters import mlir
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

# Roles of an array's dimensions: "s" a state (the rows of the per-state arrays), "r" a row of
# the value vector (global indices), "g<k>" a trailing column axis of a value-shaped array,
# "a" / "b" actions and successor slots, "o" the one entry of a scalar discount.
_NEED_REPLICATION = ("a", "b", "o")


_PRIMITIVES = {}  # kind ("value", "vjp", "policy", "push") -> the kernel's primitive


def register(**prims) -> None:
    """Record the kernel primitives by kind (``value=``, ``vjp=``, ``policy=``, ``push=``: what
    the per-device bodies bind) and mark them as needing the devices when lowered (their
    lowering may emit a ``custom_partitioning`` call, which needs the device assignment and the
    mesh). JAX then also requires one mesh for all of a program's shardings, and refuses
    ``jax.export`` with shardings on an ``AbstractMesh`` of a program that uses them
    (docs/sharding.md)."""
    _PRIMITIVES.update(prims)
    dispatch.prim_requires_devices_during_lowering.update(prims.values())


def mode(ctx) -> str:
    """How a kernel primitive lowers in ``ctx``: ``"local"`` (one device, or per device inside
    ``shard_map`` / ``pmap``: the kernel itself), ``"partition"`` (an SPMD program over several
    devices with a named mesh: :func:`lower_sharded`) or ``"plain"`` (SPMD that this module cannot
    partition: the jnp definition, split by XLA)."""
    ax = ctx.module_context.axis_context
    if isinstance(ax, sharding_impls.ShardingContext):
        if ax.num_devices <= 1:
            return "local"
        return "partition" if ax.device_assignment is not None and ax.abstract_mesh is not None else "plain"
    if isinstance(ax, sharding_impls.SPMDAxisContext):
        if set(ax.manual_axes) == set(ax.mesh.axis_names):
            return "local"
        return "plain"
    return "local"


# --------------------------------------------------------------------------------------------
# roles of each primitive's operands and results


def _value_like(aval, first):
    return (first,) + tuple(f"g{k}" for k in range(aval.ndim - 1))


def _discount(aval, S):
    return ("s",) if aval.shape == (S,) and S != 1 else ("o",)


def _terminal(aval, S):
    return ("s",) if aval.shape == (S,) else _value_like(aval, "s")


def _element(aval, batched):
    return jax.core.ShapedArray(aval.shape[1:], aval.dtype) if batched else aval


def _roles(kind, avals, params):
    """(operand roles, result roles, results partial over the state axis, results partial over
    the columns) for one primitive's abstract operands; None where the layout is not one this
    module knows (the caller then lowers the jnp definition). Under a ``batch`` (one flag per
    operand: a leading batch axis, the primitives' own batching) the flagged operands and every
    result lead with a batch dimension "n", which stays as the partitioner splits it."""
    flags = tuple(params.get("batch") or ()) or (False,) * len(avals)
    if len(flags) != len(avals):
        return None
    one = _element_roles(kind, [_element(a, f) for a, f in zip(avals, flags)], params)
    if one is None or not any(flags):
        return one
    ins, outs, partial_s, partial_g = one
    return ([("n", *r) if f else r for r, f in zip(ins, flags)], [("n", *r) for r in outs], partial_s, partial_g)


def _element_roles(kind, avals, params):
    if kind == "push":
        x, prob, succ = avals
        if x.ndim < 2 or prob.shape != succ.shape or x.shape[:2] != succ.shape[1:]:
            return None
        tail = tuple(f"g{k}" for k in range(x.ndim - 2))
        return ([("a", "s", *tail), ("b", "a", "s"), ("b", "a", "s")], [("r", *tail)], (0,), ())
    v, r, d, succ, prob, pmask, term = (avals[1], *avals[2:]) if kind == "vjp" else (*avals[:3], *avals[4:8])
    _, A, S = succ.shape
    if r.shape != (A, S) or pmask.shape != (A, S) or prob.shape != succ.shape or v.ndim < 1:
        return None
    mdp = [("a", "s"), _discount(d, S)]
    state = [("b", "a", "s"), ("b", "a", "s"), ("a", "s"), _terminal(term, S)]
    vrow, vstate = _value_like(v, "r"), _value_like(v, "s")
    if kind == "value":
        return ([vrow, *mdp, vstate, *state], [vstate], (), ())
    if kind == "policy":
        keep = params.get("keep", (True, True))
        outs = [vstate] + [("a", "s") for k in keep if k]
        return ([vrow, *mdp, vstate, *state, ("s",)], outs, (), ())
    # vjp: ct_v_next, partial over the states, and ct_reward, summed over the columns
    return ([vstate, vrow, *mdp, *state], [vrow, ("a", "s")], (0,), (1,))


def _rule(in_roles, out_roles):
    """The Shardy sharding rule: one factor per role (rows "r" of the value vector a factor of
    their own, so that its sharding does not pass to the states')."""
    rule = ", ".join(" ".join(r) for r in in_roles) + " -> " + ", ".join(" ".join(r) for r in out_roles)
    used = list(dict.fromkeys(f for roles in (*in_roles, *out_roles) for f in roles))  # Shardy's factor order
    return rule, tuple(f for f in used if f in _NEED_REPLICATION)


# --------------------------------------------------------------------------------------------
# the per-device bodies


def _local(kind, params):
    """The computation on one device's blocks (the value vector whole, every per-state array its
    own rows, successor indices global; ``rows``: the value vector's): the primitive itself, whose
    lowering there is the kernel's."""
    prim = _PRIMITIVES[kind]

    def call(*args, rows):
        out = prim.bind(*args, **(dict(params, num_rows=rows) if kind == "push" else params))
        return list(out) if prim.multiple_results else [out]

    return call


def _spec_axes(sharding, dim):
    """The mesh axes that split dimension ``dim`` of an operand's proposed sharding (a tuple)."""
    if not isinstance(sharding, NamedSharding):
        return ()
    spec = tuple(sharding.spec) + (None,) * dim
    entry = spec[dim]
    if entry is None:
        return ()
    return tuple(entry) if isinstance(entry, tuple) else (entry,)


def _dividing(axes, size, mesh, taken=()):
    """The longest prefix of ``axes`` (less those ``taken``) whose mesh sizes divide ``size``."""
    out, n = [], 1
    for a in axes:
        if a in taken or size % (n * mesh.shape[a]):
            break
        out.append(a)
        n *= mesh.shape[a]
    return tuple(out)


def _pick(role, shapes, roles, size, mesh, taken=()):
    for shape, rs in zip(shapes, roles):
        if role in rs:
            axes = _dividing(_spec_axes(shape.sharding, rs.index(role)), size, mesh, taken)
            if axes:
                return axes
    return ()


def _partition_fn(kind, params, rows, in_roles, out_roles, partial_s, partial_g):
    local = _local(kind, params)

    def partition(mesh, arg_shapes, result_shape):
        results = result_shape if isinstance(result_shape, (list, tuple)) else [result_shape]
        shapes, roles = [*arg_shapes, *results], [*in_roles, *out_roles]
        # the state axis: from the MDP's arrays first (successors and probabilities), then the rest
        order = sorted(range(len(shapes)), key=lambda i: "b" not in roles[i])
        size = {}
        for shape, rs in zip(shapes, roles):
            for d, role in enumerate(rs):
                size.setdefault(role, shape.shape[d])
        xs = _pick("s", [shapes[i] for i in order], [roles[i] for i in order], size["s"], mesh)
        axes = {"s": xs, "r": ()}
        taken = set(xs)
        for role in sorted(k for k in size if k == "n" or k.startswith("g")):  # batch, columns
            axes[role] = _pick(role, shapes, roles, size[role], mesh, taken)
            taken |= set(axes[role])

        def sharding(rs, out):
            # a result's rows "r" are the states' (reduce-scattered); an operand's are whole
            spec = [(axes["s"] if role == "r" and out else axes.get(role, ())) or None for role in rs]
            return NamedSharding(mesh, P(*[a[0] if a and len(a) == 1 else a for a in spec]))

        arg_shardings = tuple(sharding(rs, False) for rs in in_roles)
        out_shardings = [sharding(rs, True) for rs in out_roles]
        cols = tuple(a for k, v in axes.items() if k.startswith("g") for a in v)

        def lower_fn(*args):
            outs = local(*args, rows=rows)
            for i in partial_s:
                if xs:
                    outs[i] = jax.lax.psum_scatter(outs[i], xs, scatter_dimension=out_roles[i].index("r"), tiled=True)
            for i in partial_g:
                if cols:
                    outs[i] = jax.lax.psum(outs[i], cols)
            return tuple(outs)

        result = tuple(out_shardings) if isinstance(result_shape, (list, tuple)) else out_shardings[0]
        return mesh, lower_fn, result, arg_shardings

    return partition


def _global(kind, params, rows):
    """The primitive on the global arrays: the custom call's body wherever it is not partitioned
    (one device, or every mesh axis manual), where the primitive lowers as on one device."""
    local = _local(kind, params)
    return lambda *args: tuple(local(*args, rows=rows))


def _states(avals, roles):
    return next(a.shape[rs.index("s")] for a, rs in zip(avals, roles) if "s" in rs)


def lower_sharded(ctx, kind, args, params, plain):
    """The lowering of kernel primitive ``kind`` (``"value"``, ``"vjp"``, ``"policy"``, ``"push"``)
    with ``params`` where ``ctx`` is an SPMD program over several devices, or None where the
    kernel lowers as on one device (:func:`mode` ``"local"``). ``plain``: the primitive's jnp
    lowering, which runs where this module cannot partition the call (XLA's partitioner then
    splits it): :func:`mode` ``"plain"``, an operand layout it does not know, or S or the value
    vector's rows not a multiple of the device count (where they are, every group of mesh axes
    divides them)."""
    how = mode(ctx)
    if how == "local":
        return None
    roles = _roles(kind, ctx.avals_in, params)
    if how == "plain" or roles is None:
        return plain(ctx, *args, **params)
    in_roles, out_roles, partial_s, partial_g = roles
    # the value vector's rows: those the push scatters into, or v_next's
    rows = (
        params["num_rows"]
        if kind == "push"
        else next(a.shape[rs.index("r")] for a, rs in zip(ctx.avals_in, in_roles) if "r" in rs)
    )
    n = ctx.module_context.axis_context.num_devices
    if _states(ctx.avals_in, in_roles) % n or rows % n:
        return plain(ctx, *args, **params)
    cp = custom_partitioning(_global(kind, params, rows))
    rule, replicated = _rule(in_roles, out_roles)
    cp.def_partition(
        partition=_partition_fn(kind, params, rows, in_roles, out_roles, partial_s, partial_g),
        sharding_rule=rule,
        need_replication_factors=replicated,
    )
    return mlir.lower_fun(lambda *a: list(cp(*a)), multiple_results=True)(ctx, *args)


# --------------------------------------------------------------------------------------------
# reading a compiled program (``jax.jit(f).lower(...).compile().as_text()``): where the kernels ran

_SHAPE = re.compile(r"\b(pred|s32|f32|f64)\[([0-9,]*)\]")
_KERNEL = re.compile(
    r"=\s*(\(.*?\)|\S+)\s+custom-call\(.*custom_call_target=\"(Mj\w+)\""
    r".*?operand_layout_constraints=\{(.*?)\},\s*[a-z_]+="
)
_COLLECTIVE = re.compile(
    r"=\s*(\(.*?\)|\S+)\s+(all-gather|all-reduce|reduce-scatter|all-to-all|"
    r"collective-permute)(?:-start)?\("
)


def _shapes(text):
    return [(t, tuple(int(d) for d in s.split(",") if d)) for t, s in _SHAPE.findall(text)]


def kernel_calls(hlo: str):
    """[(target, result shapes, operand shapes)] of the native kernels' custom calls in a compiled
    per-device program; shapes as (dtype, dims), e.g. ("f32", (4, 512))."""
    out = []
    for line in hlo.splitlines():
        m = _KERNEL.search(line)
        if m:
            out.append((m.group(2), _shapes(m.group(1)), _shapes(m.group(3))))
    return out


def collectives(hlo: str):
    """[(op, result shapes)] of the cross-device collectives in a compiled per-device program."""
    out = []
    for line in hlo.splitlines():
        m = _COLLECTIVE.search(line)
        if m:
            out.append((m.group(2), _shapes(m.group(1))))
    return out
