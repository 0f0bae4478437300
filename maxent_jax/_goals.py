"""Per-destination passes: checking ``goal=`` arguments, grouping trajectories by goal, and
mapping a per-goal function over goals in bounded chunks (or over the devices of a mesh).

The per-goal work is always a function of small per-goal arrays (a goal index and the
trajectories that go there) with the MDP and the reward closed over, unbatched: a vmap over
goals then batches only those small arrays.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np


Array = jax.Array


def check_goals(goal, num_states: int, name: str = "goal"):
    """``goal`` as int32: a scalar, or ``[G]``; range-checked when concrete."""
    if isinstance(goal, jax.core.Tracer):
        if goal.ndim > 1 or not jnp.issubdtype(goal.dtype, jnp.integer):
            raise ValueError(f"{name} must be an int or an int [G] array, got {goal.dtype} {goal.shape}")
        return goal.astype(jnp.int32)
    g = np.asarray(goal)
    if g.ndim > 1 or (g.ndim == 1 and g.size == 0) or g.dtype == bool or g.dtype.kind not in "iu":
        raise ValueError(f"{name} must be an int or a non-empty int [G] array, got {g.dtype} {g.shape}")
    bad = (g < 0) | (g >= num_states)
    if bad.any():
        i = int(np.argmax(bad.reshape(-1)))
        where = f" (entry {i})" if g.ndim else ""
        raise ValueError(f"{name} {int(g.reshape(-1)[i])}{where} is out of range [0, {num_states})")
    return jnp.asarray(g, jnp.int32)


# Goals per chunk for goal_batch_size="auto". A chunk of several goals runs as one pass on
# batch-innermost planes (likelihood._finite_log_probs_goals: one row of G values per successor
# gather, each goal's trajectories scored at their own states). Where the native CPU kernels run
# that pass (maxent_jax/_backup.py: a sparse MDP whose backups run per action), a chunk of 8 goals
# is one kernel call per step that reads the MDP once for all 8, 8 float32 values per vector
# register: gradient step, 8 goals, CPU time (one process, alternating; benchmarks/HISTORY.md):
# 20k segments 0.516 s one at a time, 0.332 s in one chunk; 300k 9.04 s against 6.07 s. With
# XLA's jnp backup instead (the kernels off, or smaller MDPs), a chunk costs about what one goal at
# a time does at 20,000 segments and more at 300k, where the [S, G] arrays no longer fit the cache
# (benchmarks/HISTORY.md: at 300k 18.6 s one at a time, 20.8 s in chunks of 2, 23.0 s in one chunk of 8): there
# CPU runs goals one at a time. Accelerators take chunks of 8: a guess, not measured (no
# accelerator was lent to time it).
AUTO_BATCH_NATIVE = 8
AUTO_BATCH = {"cpu": 1}
AUTO_BATCH_OTHER = 8


def resolve_batch_size(goal_batch_size, native: bool = False):
    """``goal_batch_size`` as a positive int or None; ``"auto"`` by the default backend, and on CPU
    by ``native``: whether the native kernels run the MDP's backups."""
    if goal_batch_size == "auto":
        backend = jax.default_backend()
        if backend == "cpu" and native:
            return AUTO_BATCH_NATIVE
        return AUTO_BATCH.get(backend, AUTO_BATCH_OTHER)
    if goal_batch_size is not None and (
        isinstance(goal_batch_size, bool) or not isinstance(goal_batch_size, int) or goal_batch_size < 1
    ):
        raise ValueError(f'goal_batch_size must be "auto", a positive int or None, got {goal_batch_size!r}')
    return goal_batch_size


def map_goals(fn: Callable, xs, *, batch_size: Optional[int] = None, mesh=None):
    """``fn`` over the leading ``[G]`` axis of the pytree ``xs``: ``lax.map`` in vmapped chunks of
    ``batch_size`` goals (None: one vmap over all), or split over ``mesh`` (each device maps its
    block the same way)."""
    if mesh is not None:
        from maxent_jax.sharding import sharded_vmap

        return sharded_vmap(fn, in_axes=0, mesh=mesh, batch_size=batch_size)(xs)
    if batch_size is None:
        return jax.vmap(fn)(xs)
    if batch_size == 1:
        # lax.map with batch_size vmaps fn over chunks even of one goal: each pass would run on
        # [S, 1] batch layouts, and the native soft-backup kernel (maxent_jax/_backup.py) on none
        return jax.lax.map(fn, xs)
    return jax.lax.map(fn, xs, batch_size=batch_size)


def for_each_goal(one: Callable, goal, num_states: int, *, mesh=None, batch_size=None):
    """``one(None)``, ``one(goal)`` for an int, or ``one`` mapped over int ``[G]`` goals."""
    if goal is None:
        if mesh is not None:
            raise ValueError("mesh= splits goals over devices: it needs goal= [G]")
        return one(None)
    g = check_goals(goal, num_states)
    if g.ndim == 0:
        return one(g)
    return map_goals(one, g, batch_size=batch_size, mesh=mesh)


class GoalGroups(NamedTuple):
    """Trajectories grouped by destination (built on the host by :func:`group_by_goal`).

    goals: int ``[G]`` distinct destinations; members: int ``[G, M]`` trajectory indices of each
    (M = the most trajectories sharing one goal; padding repeats index 0); valid: bool ``[G, M]``.
    """

    goals: Array
    members: Array
    valid: Array


def group_by_goal(goals) -> GoalGroups:
    g = np.asarray(goals)
    unique, inverse = np.unique(g, return_inverse=True)
    counts = np.bincount(inverse, minlength=unique.size)
    M = int(counts.max())
    order = np.argsort(inverse, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(g.size) - np.repeat(starts, counts)
    members = np.zeros((unique.size, M), np.int32)
    valid = np.zeros((unique.size, M), bool)
    members[inverse[order], slot] = order
    valid[inverse[order], slot] = True
    return GoalGroups(jnp.asarray(unique, jnp.int32), jnp.asarray(members), jnp.asarray(valid))


def scatter_to_trajectories(groups: GoalGroups, values: Array, num_trajectories: int) -> Array:
    """``[G, M]`` per-group values back to ``[N]`` trajectory order."""
    out = jnp.zeros(num_trajectories, values.dtype)
    return out.at[groups.members.reshape(-1)].add(jnp.where(groups.valid, values, 0.0).reshape(-1))
