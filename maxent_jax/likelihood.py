"""The demonstrations' log-likelihood under the maximum-entropy policy of a reward.

Its gradient is ``jax.grad`` of this function: the reverse-mode pass through the backward
``lax.scan`` is itself a forward visitation pass, so no hand-written gradient is needed. For
deterministic dynamics the gradient equals empirical minus expected feature counts (Ziebart
2008); for stochastic dynamics it differs from them by a zero-mean term from the dynamics' noise
(see ``tests/test_likelihood.py``).

Memory of reverse mode: the backward scan's residuals are O(S·A·K) per step (K successors per
action). By default (``checkpoint_every="auto"``) small passes store every step (T·S·A·K times
the number of goals or batched rewards <= 2^20 elements), and larger ones are rematerialised in
segments of ~√T steps (an outer scan over segments whose body is a ``jax.checkpoint``-ed inner
scan): reverse mode stores one value vector ``[S]`` per segment and the residuals of one segment
at a time, for one extra backward pass of compute. On MDPs whose backups run per action (large
ones), "auto" instead checkpoints each step on its own while the values of all steps fit
(``AUTO_STORE_VALUES_ELEMENTS``): reverse mode stores V of every step and recomputes each step's
backup. ``checkpoint_every=None`` stores everything. With per-trajectory goals the goals are
processed ``goal_batch_size`` at a time (a ``lax.map`` over chunks), which bounds the memory of
the passes in flight.
"""

from __future__ import annotations

import functools
import math
from typing import Literal, Optional

import jax
import jax.numpy as jnp

from maxent_jax import _backup, _batching
from maxent_jax import _goals
from maxent_jax._likelihood_core import finite_log_probs_plain, log_probs_scan, prepare, reverse_scan
from maxent_jax._soft_values import (
    backup_inputs,
    log_policy_at,
    log_policy_from_next,
    soft_backup,
    soft_infinite,
    soft_value_per_action,
)
from maxent_jax.demonstrations import Demonstrations
from maxent_jax.mdp import TabularMDP, backs_up_per_action
from maxent_jax.planning import (
    check_goal_boundary,
    check_options,
    goal_boundary,
    reward_to_sa,
    warn_unconverged,
    with_goal,
)

__all__ = ["log_likelihood", "trajectory_log_probs"]

Array = jax.Array


# "auto" stores every step when a pass's per-step residuals, summed over the horizon, stay under
# this many elements (T·S·A·K for K successors per action, dense K = 1: its backup is a matvec;
# 2^20 float32 = 4 MiB per stored array). Below it, rematerialisation buys nothing worth its cost:
# the checkpointed segments are an extra backward pass of compute and about twice the compiled
# program (benchmarks/compile_times.py, a 25-state gridworld at T = 10: jax.grad of log_likelihood
# compiles in 1.81 s rematerialised, 0.84 s stored; jax.hessian 2.69 s vs 1.36 s). Above it,
# segments of ⌈√T⌉ bound memory by O(√T·S·A·K) (the 300k city: T·S·A·K ≈ 1.3e8, segments of 13
# steps).
AUTO_STORE_ELEMENTS = 1 << 20

# For MDPs whose backups run per action (large ones, ``mdp.backs_up_per_action``), "auto" stores
# only V_{t+1} of every step and recomputes each step's backup in reverse mode (``every=1``: each
# step checkpointed on its own) while the values of all steps, T·S per pass, stay under this many
# elements (1.5 GiB in float32); above it, segments of ⌈√T⌉. Per step, XLA:CPU then runs the
# recomputed backup and its transpose from one stored [S] vector, where a segment's rematerialised
# forward writes and reads back ~9 arrays [S] per step; and the program compiles faster (one scan
# instead of the segments' two). The 300k city against segments (benchmarks/routing_ab.py;
# benchmarks/HISTORY.md): the first step 35-43 % shorter for one destination and up to
# 32 % for 8; the step's CPU within the timing noise; for 8 destinations peak RSS
# 1.2 -> 2.45 GiB.
AUTO_STORE_VALUES_ELEMENTS = 400_000_000


def step_elements(mdp) -> int:
    """S·A·K: the size of one step's backup (K successors per action; 1 for a dense MDP)."""
    k = mdp.num_successors if hasattr(mdp, "successors") else 1
    return int(mdp.num_states) * int(mdp.num_actions) * int(k)


def segment_length(horizon: int, checkpoint_every, mdp=None, *, batch: int = 1) -> Optional[int]:
    """Steps per rematerialised segment: an int, None (no remat), or for ``"auto"`` None when
    ``horizon·S·A·K·batch <= AUTO_STORE_ELEMENTS`` (``mdp`` given; ``batch``: the passes whose
    residuals reverse mode keeps at once: the rewards of a batch, every goal of a map over
    goals), else 1 for an MDP whose backups run per action when ``horizon·S·batch <=
    AUTO_STORE_VALUES_ELEMENTS``, else ⌈√T⌉."""
    if checkpoint_every is None:
        return None
    if checkpoint_every == "auto":
        if mdp is not None and horizon * step_elements(mdp) * batch <= AUTO_STORE_ELEMENTS:
            return None
        if (
            mdp is not None
            and backs_up_per_action(mdp)
            and horizon * int(mdp.num_states) * batch <= AUTO_STORE_VALUES_ELEMENTS
        ):
            return 1
        return max(1, math.isqrt(max(horizon - 1, 0)) + 1)
    if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) or checkpoint_every < 1:
        raise ValueError(f'checkpoint_every must be "auto", a positive int or None, got {checkpoint_every!r}')
    return checkpoint_every


def _one_goal_log_probs(
    mdp,
    r_sa,
    discount,
    goal,
    states,
    actions,
    step_mask,
    v_T=None,
    *,
    horizon,
    method,
    boundary,
    receding,
    every,
    max_iterations,
):
    """``(Σ_t log π(a_t | s_t) [M], True)`` of M trajectories toward one goal (None: the MDP's
    terminal states). ``states`` ``[M, T + 1]``, ``actions`` / ``step_mask`` ``[M, T]``;
    ``v_T`` ``[S]``: the goal's boundary values when already computed (else computed here).

    Finite horizon, not receding: log π_t is gathered inside the backward scan, so the
    ``[T, S, A]`` policy is never stored (memory O(S·A + M) per step). Receding (RHIP): the
    H-step backup runs without gathering and every step of every trajectory is scored by its
    first-step policy π^(H).
    """
    if v_T is None:
        mdp, v_T = goal_boundary(mdp, r_sa, discount, boundary, goal, max_iterations=max_iterations)
    else:
        mdp = with_goal(mdp, goal)[0]
    if receding:
        ops = mdp.planes()
        r_as = r_sa.T
        inputs = backup_inputs(ops, r_as, discount, method)

        value = soft_value_per_action(ops, inputs, discount, method, v_T)

        def backup(v_next, _):
            if value is not None:
                return value(v_next), None
            return soft_backup(ops, r_as, v_next, discount, method, v_T, inputs=inputs).v, None

        v_1, _ = reverse_scan(backup, v_T, None, length=horizon - 1, every=every)
        s, a = states[:, :-1], actions
        s, a = s.reshape(-1), a.reshape(-1)
        if ops.per_action:
            lp = log_policy_from_next(ops, inputs, v_1, discount, s, a, method)
        else:
            lp = log_policy_at(ops, soft_backup(ops, r_as, v_1, discount, method, v_T, inputs=inputs), s, a)
        lp = lp.reshape(states[:, :-1].shape)
        return jnp.where(step_mask, lp, 0.0).sum(-1), jnp.array(True)
    lp = finite_log_probs_plain(
        mdp, r_sa, discount, v_T, states, actions, step_mask, horizon=horizon, method=method, every=every
    )
    return lp, jnp.array(True)


def goal_planes(mdp, goals: Array):
    """Batch-innermost planes (:func:`maxent_jax._batching.batch_planes`) for the destinations
    ``goals`` int ``[G]`` on one MDP: column g has ``goals[g]`` added to the terminal states (as
    :func:`~maxent_jax.planning.with_goal` does for one goal), so ``terminal`` / ``dead_end`` are
    ``[S, G]``; the masks stay shared (``[A, S, 1]``)."""
    ops = _batching.batch_planes(mdp)
    is_goal = jnp.arange(mdp.num_states)[:, None] == goals[None, :]
    # From the planes' masks, which enter behind mdp.opaque: the MDP's own arrays are constants
    # when a caller's jit closes over it, and XLA would fold this reduction over them while
    # compiling (routing_scale.py --closed: "Constant folding ... reduce_or pred[301790]").
    has_action = ops.mask.any(0)  # [S, 1]
    ops.terminal = ops.terminal | is_goal
    ops.dead_end = ~has_action & ~ops.terminal
    return ops


def _finite_log_probs_goals(mdp, r_sa, discount, goals, v_T, states, actions, step_mask, *, horizon, method, every):
    """:func:`_one_goal_log_probs` (finite horizon, not receding) for G destinations at once:
    ``goals`` ``[G]``, ``v_T`` ``[G, S]`` their boundaries, ``states`` ``[G, M, T + 1]``,
    ``actions`` / ``step_mask`` ``[G, M, T]`` the trajectories of each; returns ``[G, M]``.

    One pass on batch-innermost planes (values ``[S, G]``, planes ``[A, S, G]``): each successor
    gather fetches a contiguous row of G values and the MDP's arrays (successors, masks, the
    shared reward) are read once per step for all G goals, where a ``jax.vmap`` of the per-goal
    pass keeps the goal axis first and re-lays it out around every gather.
    """
    ops = goal_planes(mdp, goals)
    xs = (
        jnp.transpose(states[:, :, :horizon], (2, 1, 0)),
        jnp.transpose(actions, (2, 1, 0)),
        jnp.transpose(step_mask, (2, 1, 0)),
    )
    # Per action on a sparse MDP, each goal's trajectories are scored from V_{t+1} at their own
    # states (log_policy_from_next on per-column states); on planes, and on a dense MDP (whose
    # continuation at a few states is a row of P times V, per goal), from the step's backup.
    per_column = ops.per_action and not isinstance(mdp, TabularMDP)
    at = None if per_column else _batching.each_column(log_policy_at)
    lp = log_probs_scan(
        ops,
        r_sa.T[..., None],
        _batching.innermost(v_T),
        discount,
        xs,
        horizon=horizon,
        method=method,
        every=every,
        policy_at=at,
    )
    return lp.sum(0).T


def _map_goal_chunks(fn, xs, batch_size: int):
    """``fn`` over ``[chunk]``-leading slices of the pytree ``xs`` (leading ``[G]``), chunks of
    ``batch_size`` (the last one padded by repeating goal 0, its outputs dropped), as a
    ``lax.map`` over chunks: ``[G, ...]`` outputs."""
    G = jax.tree_util.tree_leaves(xs)[0].shape[0]
    n = -(-G // batch_size)
    pad = n * batch_size - G
    padded = jax.tree_util.tree_map(
        lambda x: jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])]) if pad else x, xs
    )
    chunks = jax.tree_util.tree_map(lambda x: x.reshape((n, batch_size) + x.shape[1:]), padded)
    out = fn(jax.tree_util.tree_map(lambda x: x[0], chunks)) if n == 1 else jax.lax.map(fn, chunks)
    if n == 1:
        out = jax.tree_util.tree_map(lambda y: y[None], out)
    return jax.tree_util.tree_map(lambda y: y.reshape((n * batch_size,) + y.shape[2:])[:G], out)


def _infinite_log_probs(
    mdp, r_sa, discount, goal, states, actions, step_mask, v_T=None, *, method, tol, max_iterations
):
    del v_T  # a finite-horizon boundary
    sv = soft_infinite(with_goal(mdp, goal)[0], r_sa, discount, method=method, tol=tol, max_iterations=max_iterations)
    lp = sv.log_policy[states[:, :-1], actions]
    return jnp.where(step_mask, lp, 0.0).sum(-1), sv.converged


@functools.partial(
    jax.jit,
    static_argnames=(
        "horizon",
        "method",
        "boundary",
        "receding",
        "checkpoint_every",
        "goal_batch_size",
        "mesh",
        "tol",
        "max_iterations",
    ),
)
def log_probs(
    mdp,
    r_sa,
    discount,
    demos: Demonstrations,
    groups,
    *,
    horizon,
    method,
    boundary,
    receding=False,
    checkpoint_every="auto",
    goal_batch_size=1,
    mesh=None,
    tol=1e-6,
    max_iterations=10_000,
) -> Array:
    """``([N] log-probabilities, converged)`` of prepared demonstrations (see
    :func:`trajectory_log_probs`; ``converged`` is the infinite-horizon solver's flag, True for a
    finite horizon); ``groups``: :func:`goal_groups` of ``demos`` (None without goals).
    Traceable: ``fit`` calls it inside its jitted loop."""
    if horizon is None:
        one = functools.partial(_infinite_log_probs, method=method, tol=tol, max_iterations=max_iterations)
    else:
        one = functools.partial(
            _one_goal_log_probs,
            horizon=horizon,
            method=method,
            boundary=boundary,
            receding=receding,
            # reverse mode of the map over goals keeps the residuals of
            # every goal, so all G count against the budget
            every=segment_length(horizon, checkpoint_every, mdp, batch=1 if groups is None else groups.goals.shape[0]),
            max_iterations=max_iterations,
        )
    if groups is None:
        return one(mdp, r_sa, discount, None, demos.states, demos.actions, demos.step_mask)

    v_T = None
    if horizon is not None and boundary == "shortest_path":
        # The best-path boundaries of all goals first, vmapped, outside the lax.map over goals:
        # reverse mode of a lax.scan keeps no custom_jvp / custom_root rule in its forward
        # (primal) part, so a solve inside the map made second-order reverse mode (hessian,
        # jacrev of grad) reach its while_loop. [G, S] values cost little next to the passes.
        v_T = jax.vmap(lambda g: goal_boundary(mdp, r_sa, discount, boundary, g, max_iterations=max_iterations)[1])(
            groups.goals
        )

    if horizon is not None and not receding and mesh is None and goal_batch_size != 1:
        # Several goals per pass: one batch-innermost pass per chunk of goals.
        if v_T is None:
            v_T = jax.vmap(lambda g: goal_boundary(mdp, r_sa, discount, boundary, g)[1])(groups.goals)
        G = groups.goals.shape[0]
        every = segment_length(horizon, checkpoint_every, mdp, batch=G)  # every chunk's residuals are kept

        def chunk(x):
            goals, members, valid, v_goal = x
            return _finite_log_probs_goals(
                mdp,
                r_sa,
                discount,
                goals,
                v_goal,
                demos.states[members],
                demos.actions[members],
                demos.step_mask[members] & valid[..., None],
                horizon=horizon,
                method=method,
                every=every,
            )

        lp = _map_goal_chunks(chunk, (*groups, v_T), G if goal_batch_size is None else goal_batch_size)
        return _goals.scatter_to_trajectories(groups, lp, demos.num_trajectories), jnp.array(True)

    def per_goal(x):
        goal, members, valid, v_goal = x
        return one(
            mdp,
            r_sa,
            discount,
            goal,
            demos.states[members],
            demos.actions[members],
            demos.step_mask[members] & valid[:, None],
            v_goal,
        )

    lp, converged = _goals.map_goals(per_goal, (*groups, v_T), batch_size=goal_batch_size, mesh=mesh)
    return _goals.scatter_to_trajectories(groups, lp, demos.num_trajectories), jnp.all(converged)


def goal_groups(demos: Demonstrations):
    """:class:`~maxent_jax._goals.GoalGroups` of ``demos.goals`` (None without goals); needs
    concrete goals (the grouping sizes the arrays)."""
    if demos.goals is None:
        return None
    if isinstance(demos.goals, jax.core.Tracer):
        raise ValueError(
            "Demonstrations.goals must be concrete (not traced) to group trajectories "
            "by goal: call log_likelihood / fit outside jit and vmap"
        )
    return _goals.group_by_goal(demos.goals)


def check_likelihood_options(method, boundary, horizon, discount, receding, goal_batch_size, mdp=None):
    """The options' checks; returns ``goal_batch_size`` resolved (see ``_goals``; ``mdp``: whether
    the native kernels run its backups decides ``"auto"`` on CPU)."""
    check_options(method, boundary, horizon, discount)
    if receding and horizon is None:
        raise ValueError("receding=True needs a finite planning horizon")
    if not isinstance(receding, bool):
        raise ValueError(f"receding must be True or False, got {receding!r}")
    native = mdp is not None and _backup.runs_natively(mdp, method)
    return _goals.resolve_batch_size(goal_batch_size, native=native)


def trajectory_log_probs(
    mdp,
    reward,
    demos: Demonstrations,
    *,
    horizon: Optional[int],
    discount=1.0,
    method: Literal["causal", "ziebart2008"] = "causal",
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    receding: bool = False,
    tol: float = 1e-6,
    max_iterations: int = 10_000,
    goal_batch_size: int | Literal["auto"] | None = "auto",
    checkpoint_every: int | Literal["auto"] | None = "auto",
    mesh=None,
) -> Array:
    """Σ_t log π_t(a_t | s_t) for each trajectory: ``[N]`` (see :func:`log_likelihood`)."""
    goal_batch_size = check_likelihood_options(method, boundary, horizon, discount, receding, goal_batch_size, mdp)
    if horizon is not None:
        segment_length(horizon, checkpoint_every)
    r_sa = reward_to_sa(mdp, reward)
    discount = jnp.asarray(discount, r_sa.dtype)
    demos = prepare(mdp, demos, horizon, receding)
    groups = goal_groups(demos)
    if mesh is not None and groups is None:
        raise ValueError("mesh= splits destinations over devices: it needs Demonstrations(goals=)")
    # boundary="goal" needs a goal: the MDP's terminal states, or the trajectories' own goals.
    check_goal_boundary(mdp, boundary, goal=None if groups is None else demos.goals)
    lp, converged = log_probs(
        mdp,
        r_sa,
        discount,
        demos,
        groups,
        horizon=None if horizon is None else int(horizon),
        method=method,
        boundary=boundary,
        receding=receding,
        checkpoint_every=checkpoint_every,
        goal_batch_size=goal_batch_size,
        mesh=mesh,
        tol=float(tol),
        max_iterations=int(max_iterations),
    )
    if horizon is None:
        warn_unconverged(converged, "trajectory_log_probs", max_iterations, discount)
    return lp


def log_likelihood(
    mdp,
    reward,
    demos: Demonstrations,
    *,
    horizon: Optional[int],
    discount=1.0,
    method: Literal["causal", "ziebart2008"] = "causal",
    boundary: Literal["fixed", "goal", "shortest_path"] = "fixed",
    receding: bool = False,
    tol: float = 1e-6,
    max_iterations: int = 10_000,
    goal_batch_size: int | Literal["auto"] | None = "auto",
    checkpoint_every: int | Literal["auto"] | None = "auto",
    mesh=None,
) -> Array:
    """Mean over trajectories of Σ_t log π_t(a_t | s_t) under the soft-optimal policy of ``reward``.

    The dynamics' own factors Π P(s_{t+1}|s_t,a_t) do not depend on the reward and are left out.
    For deterministic dynamics and ``method="ziebart2008"`` this is exactly the path
    log-probability θ·f_ζ - log Z of Ziebart 2008.

    Args:
      mdp: ``TabularMDP`` or ``SparseMDP``.
      reward: ``[S]`` or ``[S, A]``.
      demos: :class:`Demonstrations`, no trajectory longer than ``horizon`` (unless ``receding``).
        With ``demos.goals`` each trajectory is conditioned on its own destination: one backward
        pass per distinct goal, in which that goal is the only goal state (the MDP's other
        terminal states absorb as non-goals).
      horizon, discount, method, boundary, tol, max_iterations: as in ``soft_value_iteration``.
      receding: RHIP (receding-horizon inverse planning, Barnes et al. 2023): ``horizon`` = H is
        the planning horizon; the policy re-plans at every step, so each step is scored by the
        first-step policy π^(H) of the H-step backup from ``boundary`` (meant for
        ``"shortest_path"``: H = 1 is a softmax over the next move followed by the best path, H
        -> ∞ is MaxEnt++). Trajectories may be longer than H.
      goal_batch_size: distinct goals processed at a time (a ``lax.map`` over chunks; a chunk of
        several goals is one pass on batch-innermost planes, values ``[S, G]``): the memory that
        grows with the number of destinations is that of this many passes. None: all at once;
        ``"auto"``: on CPU 8 where the native kernels run the backups (a sparse MDP whose
        backups run per action: a chunk is then one kernel call per step reading the MDP once
        for all 8) and 1 elsewhere (XLA's chunk costs as much per goal as one goal at a time at
        20,000 states and more at 300,000); see ``maxent_jax/_goals.py``; 8 on accelerators
        (not measured).
      checkpoint_every: rematerialisation of the backward scan for reverse mode: ``"auto"``
        (store every step when T·S·A·K <= 2^20 elements, K successors per action, dense K = 1,
        times the number of distinct goals or of rewards in a batch; else, on MDPs whose
        backups run per action, each step checkpointed on its own while T·S times that number
        <= ``AUTO_STORE_VALUES_ELEMENTS``: memory O(T·S), each step's backup recomputed; else
        segments of ⌈√T⌉ steps: memory O(√T·S·A·K) per pass instead of O(T·S·A·K), for one
        more backward pass of compute), an int (segment length; 1: each step checkpointed), or
        None (store every step).
      mesh: a one-axis ``jax.sharding.Mesh`` to split the distinct goals over (needs goals).

    Returns:
      A scalar (≤ 0).

    Examples:
      >>> import jax, jax.numpy as jnp
      >>> import maxent_jax as mj
      >>> from maxent_jax.envs import gridworld
      >>> mdp = gridworld(3)                           # deterministic moves, one-hot state features
      >>> demos = mj.Demonstrations([[0, 1, 2, 5, 8]], [[1, 1, 2, 2]])  # right, right, down, down
      >>> reward = jnp.zeros(9).at[8].set(1.0)
      >>> ll = mj.log_likelihood(mdp, reward, demos, horizon=4)
      >>> print(f"{float(ll):.3f}")
      -5.545
      >>> grad = jax.grad(lambda r: mj.log_likelihood(mdp, r, demos, horizon=4))(reward)
      >>> grad.shape                                   # d LL / d reward, one entry per state
      (9,)
      >>> bool(mj.log_likelihood(mdp, reward + 0.5 * grad, demos, horizon=4) > ll)
      True
    """
    return jnp.mean(
        trajectory_log_probs(
            mdp,
            reward,
            demos,
            horizon=horizon,
            discount=discount,
            method=method,
            boundary=boundary,
            receding=receding,
            tol=tol,
            max_iterations=max_iterations,
            goal_batch_size=goal_batch_size,
            checkpoint_every=checkpoint_every,
            mesh=mesh,
        )
    )
