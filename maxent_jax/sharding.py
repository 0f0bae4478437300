"""Spread batched IRL work over several devices with ``jax.sharding``.

Everything in maxent-jax is written for one MDP and batched with ``jax.vmap``. This module runs such
a vmap with its batch axis split across the devices of a one-axis ``Mesh``:

* ``batch_mesh(devices=None)``             a 1-D ``Mesh`` over all (or the given) devices.
* ``sharded_vmap(fn, in_axes=..., mesh=)``  ``jit(shard_map(vmap(fn)))``: each device runs the vmap
  on its block of the batch, inputs marked ``None`` in ``in_axes`` are replicated, the batch is
  padded to a multiple of the device count (by repeating its last entry) and the padding removed
  from the outputs. No cross-device communication happens inside: the result equals one device.
* ``shard_batch(tree, mesh)``              ``device_put`` a batched pytree with a ``NamedSharding``
  that splits its leading axis (to keep sweep inputs resident across calls).
* Goal-conditioned passes live in the model: ``soft_value_iteration(..., goal=[G], mesh=)``,
  ``state_visitation(..., goal=, mesh=)`` and ``log_likelihood(..., mesh=)`` with
  ``Demonstrations(goals=)`` split their destinations over a mesh with ``sharded_vmap``.
* ``shard_states(mdp, mesh)`` / ``spatial_order(positions, parts)``: the state axis of one very
  large ``SparseMDP`` split across devices: each device computes the backups and forward steps of
  its own states (on CPU the native kernels on its rows, ``maxent_jax/_spmd.py``; elsewhere XLA's
  SPMD partitioner splits the jnp steps), with one all-gather of the value vector per backup;
  ``spatial_order`` relabels states so that each device holds a spatially compact region of a
  road graph.

On one host with several GPUs, ``jax.devices()`` lists them all and the code is unchanged. On a
multi-host TPU or GPU cluster, call ``jax.distributed.initialize()`` first in every process;
``batch_mesh()`` then spans ``jax.devices()`` of all processes, every process passes the same full
inputs, and every process gets the whole result (see docs/sharding.md; tested with two processes
in tests/test_multiprocess.py).

Testing without accelerators: ``XLA_FLAGS=--xla_force_host_platform_device_count=8`` (set before
``import jax``) makes the CPU appear as 8 devices.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

__all__ = [
    "batch_mesh",
    "shard_batch",
    "pad_batch",
    "sharded_vmap",
    "shard_states",
    "spatial_order",
    "permute_states",
]

AXIS = "batch"


def batch_mesh(devices: Optional[Sequence[Any]] = None, *, axis_name: str = AXIS) -> Mesh:
    """A one-axis ``Mesh`` named ``axis_name`` over ``devices`` (default: ``jax.devices()``)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("batch_mesh: no devices given")
    return Mesh(np.array(devs, dtype=object), (axis_name,))


def _batch_size(tree: Any, where: str) -> int:
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        raise ValueError(f"{where}: batched argument has no array leaves")
    sizes = {int(np.shape(x)[0]) if np.ndim(x) else -1 for x in leaves}
    if -1 in sizes:
        raise ValueError(f"{where}: a batched leaf is a scalar (needs a leading batch axis)")
    if len(sizes) != 1:
        raise ValueError(f"{where}: batched leaves have different leading sizes {sorted(sizes)}")
    return sizes.pop()


def pad_batch(tree: Any, multiple: int) -> tuple:
    """Pad the leading axis of every leaf to a multiple of ``multiple`` by repeating the last entry.

    Returns ``(padded_tree, original_size)``.
    """
    n = _batch_size(tree, "pad_batch")
    if n == 0:
        raise ValueError("pad_batch: empty batch")
    extra = (-n) % multiple
    if extra == 0:
        return tree, n

    def pad(x):
        x = jnp.asarray(x)
        return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)], axis=0)

    return jax.tree_util.tree_map(pad, tree), n


def shard_batch(tree: Any, mesh: Optional[Mesh] = None, *, axis_name: str = AXIS) -> Any:
    """Place ``tree`` on ``mesh`` with its leading axis split over ``axis_name``.

    The leading size must be a multiple of the mesh size (see ``pad_batch``).
    """
    mesh = batch_mesh(axis_name=axis_name) if mesh is None else mesh
    n = _batch_size(tree, "shard_batch")
    k = mesh.shape[axis_name]
    if n % k:
        raise ValueError(f"shard_batch: batch of {n} does not split over {k} devices; pad it with pad_batch first")
    sharding = NamedSharding(mesh, P(axis_name))
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


def _every_process_layout(mesh: Mesh, axis_name: str):
    """(the mesh ``sharded_vmap`` maps over, the mesh axes its batch is split over, the sharding
    of its outputs): ``mesh``, ``axis_name`` and None (its ``P(axis_name)`` blocks) on a mesh of
    one process; on a mesh over several processes (``jax.distributed``), the outputs' batch split
    over each process's own devices and replicated across processes.

    Each device computes its block of the batch without communication; only the outputs are
    all-gathered across processes once, so that every process holds the whole result (as in one
    process, ``np.asarray`` / ``jax.device_get`` / ``sweep``'s table work on every process) while a
    device still holds only ``1 / local_device_count`` of it. Devices are grouped by process in
    mesh order, on a mesh ``("process", axis_name)`` over the same devices that the map runs on
    too (a program's shardings name one mesh; the native kernels' partitioning,
    ``maxent_jax/_spmd.py``, checks that they do). A mesh of several axes, or whose processes hold
    different numbers of devices, replicates its outputs fully.
    """
    devices = list(mesh.devices.flat)
    procs = sorted({d.process_index for d in devices})
    if len(procs) == 1:
        return mesh, axis_name, None
    by_proc = [[d for d in devices if d.process_index == p] for p in procs]
    if len({len(g) for g in by_proc}) != 1 or len(mesh.shape) != 1:
        return mesh, axis_name, NamedSharding(mesh, P())
    grid = Mesh(np.array(by_proc, dtype=object), ("process", axis_name))
    return grid, ("process", axis_name), NamedSharding(grid, P(axis_name))


def _normalise_in_axes(in_axes, nargs: int) -> tuple:
    if isinstance(in_axes, (int, type(None))):
        in_axes = (in_axes,) * nargs
    in_axes = tuple(in_axes)
    if len(in_axes) != nargs:
        raise ValueError(f"sharded_vmap: in_axes has {len(in_axes)} entries for {nargs} arguments")
    for a in in_axes:
        if a not in (0, None):
            raise ValueError(f"sharded_vmap: in_axes entries must be 0 or None, got {a!r}")
    if all(a is None for a in in_axes):
        raise ValueError("sharded_vmap: at least one argument must be batched (in_axes 0)")
    return in_axes


def sharded_vmap(
    fn: Callable,
    *,
    in_axes: Union[int, None, Sequence[Optional[int]]] = 0,
    mesh: Optional[Mesh] = None,
    axis_name: str = AXIS,
    batch_size: Optional[int] = None,
) -> Callable:
    """``jax.vmap(fn, in_axes)`` with the batch split across the devices of ``mesh``.

    Args:
      fn: a function of positional arguments, written for one batch element.
      in_axes: per positional argument, 0 (batched along its leading axis) or None (the same for
        every element; replicated on every device). A single value applies to all arguments.
      mesh: a one-axis mesh (default ``batch_mesh()``: all devices).
      axis_name: the mesh axis to split the batch over.
      batch_size: None (each device runs one vmap over its block) or the number of elements
        each device vmaps at a time (``lax.map(..., batch_size=)`` over its block), which bounds
        the memory of large per-element work.

    Returns:
      A jitted function with the signature of ``jax.vmap(fn, in_axes)``; its outputs have the
      batch as leading axis and live sharded over the mesh. The batch needs no particular size:
      it is padded internally to a multiple of the device count.
    """
    mesh_ = batch_mesh(axis_name=axis_name) if mesh is None else mesh
    if axis_name not in mesh_.shape:
        raise ValueError(f"sharded_vmap: mesh has axes {tuple(mesh_.shape)}, not {axis_name!r}")
    k = mesh_.shape[axis_name]

    @functools.lru_cache(maxsize=None)
    def build(axes: tuple):
        if batch_size is None:
            local = jax.vmap(fn, in_axes=axes)
        else:

            def local(*args):
                def one(batched):
                    it = iter(batched)
                    return fn(*(next(it) if ax == 0 else a for a, ax in zip(args, axes)))

                return jax.lax.map(one, tuple(a for a, ax in zip(args, axes) if ax == 0), batch_size=batch_size)

        run_mesh, split, out_sharding = _every_process_layout(mesh_, axis_name)
        specs = tuple(P(split) if a == 0 else P() for a in axes)
        mapped = jax.shard_map(local, mesh=run_mesh, in_specs=specs, out_specs=P(split), check_vma=False)
        return jax.jit(mapped, out_shardings=out_sharding)

    def wrapper(*args):
        axes = _normalise_in_axes(in_axes, len(args))
        batched = [a for a, ax in zip(args, axes) if ax == 0]
        sizes = {_batch_size(a, "sharded_vmap") for a in batched}
        if len(sizes) != 1:
            raise ValueError(f"sharded_vmap: batched arguments have different sizes {sorted(sizes)}")
        padded = []
        for a, ax in zip(args, axes):
            padded.append(pad_batch(a, k)[0] if ax == 0 else a)
        n = sizes.pop()
        out = build(axes)(*padded)
        if n % k:
            out = jax.tree_util.tree_map(lambda x: x[:n], out)
        return out

    wrapper.__wrapped__ = fn
    return wrapper


# ----------------------------------------------------------------------------------------------
# the state axis of one large graph


def spatial_order(positions, parts: int) -> np.ndarray:
    """A permutation of states that groups them into ``parts`` spatially compact blocks.

    Recursive coordinate bisection: split the point set at the median of its wider coordinate,
    recursively, until there are ``parts`` blocks (``parts`` a power of two); states are listed
    block by block. With ``permute_states`` and ``shard_states`` each device then holds one
    region of the road graph, so most successors of its states are its own.

    Args:
      positions: ``[S, 2]`` coordinates.
      parts: number of blocks, a power of two (e.g. the device count).

    Returns:
      int ``[S]`` permutation ``order``: new state ``i`` is old state ``order[i]``.
    """
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 2 or not np.all(np.isfinite(pos)):
        raise ValueError(f"spatial_order: positions must be finite [S, 2], got {pos.shape}")
    if parts < 1 or parts & (parts - 1):
        raise ValueError(f"spatial_order: parts must be a power of two, got {parts}")

    def split(idx, k):
        if k == 1 or idx.size <= 1:
            return [idx]
        p = pos[idx]
        axis = int(np.argmax(p.max(0) - p.min(0)))
        order = idx[np.argsort(p[:, axis], kind="stable")]
        half = order.size // 2
        return split(order[:half], k // 2) + split(order[half:], k // 2)

    return np.concatenate(split(np.arange(pos.shape[0]), parts))


def permute_states(mdp, order):
    """Relabel the states of a ``SparseMDP``: new state ``i`` is old state ``order[i]``.

    Returns ``(new_mdp, inverse)`` where ``inverse[old] = new``.
    """
    order = np.asarray(order)
    S = mdp.num_states
    if order.shape != (S,) or not np.array_equal(np.sort(order), np.arange(S)):
        raise ValueError(f"permute_states: order must be a permutation of range({S})")
    inverse = np.empty(S, dtype=np.int64)
    inverse[order] = np.arange(S)
    inv = jnp.asarray(inverse, dtype=jnp.int32)
    o = jnp.asarray(order)

    def rows(x):
        return None if x is None else jnp.asarray(x)[o]

    new = mdp.replace(
        successors=inv[jnp.asarray(mdp.successors)[o]],
        probabilities=rows(mdp.probabilities),
        initial=rows(mdp.initial),
        action_mask=rows(mdp.action_mask),
        features=rows(mdp.features),
        terminal=rows(mdp.terminal),
    )
    return new, inverse


def shard_states(mdp, mesh: Optional[Mesh] = None, *, axis_name: str = AXIS):
    """Place a ``SparseMDP``'s per-state arrays split along the state axis over ``mesh``.

    ``S`` must be a multiple of the device count. Jitted planners, visitation and the likelihood
    run on the result unchanged, each device on its own ``S / n`` states: the ``[S]`` value vector
    is all-gathered once per backup, and the rows that the reverse step and the forward push
    scatter into are reduce-scattered back to ``[S / n]``. On CPU the native kernels run on each
    device's rows (``maxent_jax/_spmd.py``); where they cannot (docs/sharding.md lists the cases)
    the jnp steps run and XLA's SPMD partitioner splits them.
    """
    mesh = batch_mesh(axis_name=axis_name) if mesh is None else mesh
    k = mesh.shape[axis_name]
    S = mdp.num_states
    if S % k:
        raise ValueError(f"shard_states: {S} states do not split over {k} devices")
    sharding = NamedSharding(mesh, P(axis_name))
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), mdp)
