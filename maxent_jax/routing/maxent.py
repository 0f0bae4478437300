"""Goal-conditioned MaxEnt route model (Ziebart et al. 2008) on a road network, over the core.

One reward is shared by all trips: ``r(s, a) = -theta . f(s, a)`` (``theta``: costs per feature).
Each trip's destination is its own absorbing goal (``boundary="goal"``: log Z = 0 at the goal,
the library's finite impossible value elsewhere at the horizon). The time-indexed horizon ``T``
covers the longest trip of the batch (plus slack), chosen by :func:`make_batch`.

This module is a thin layer: trips become a :class:`maxent_jax.Demonstrations` with
``goals``, the network becomes a :class:`maxent_jax.SparseMDP` (:func:`route_mdp`), and the
objective is :func:`maxent_jax.log_likelihood` (``method="ziebart2008"``) with its gradient from
``jax.grad``. There is no recursion or gradient of its own here: planning (:func:`best_routes`)
is :func:`maxent_jax.value_iteration` toward each goal, and the path it returns is a rollout of
that greedy policy. Besides plain MaxEnt, ``boundary="shortest_path"`` (MaxEnt++) and
``receding=True`` (RHIP, Barnes et al. 2024) pass straight through to the core.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import Demonstrations, log_likelihood, trajectory_log_probs, value_iteration
from maxent_jax._validation import float_dtype

from ._optimize import minimize
from .drivers import Trips, route_actions, validate_trips
from .features import RouteFeatures, route_mdp
from .network import RoadNetwork

__all__ = [
    "MaxEntRoutes",
    "best_routes",
    "choose_horizon",
    "fit_maxent",
    "make_batch",
    "maxent_covariance",
    "maxent_log_probs",
    "route_mdp",
]


def choose_horizon(trips: Trips, *, slack: float = 0.25, minimum: int = 4) -> int:
    """Horizon covering the longest trip of the batch plus ``slack`` (fraction) extra steps."""
    longest = int(trips.num_steps.max())
    return max(minimum, longest + int(math.ceil(slack * longest)))


def make_batch(
    trips: Trips,
    net: RoadNetwork,
    feats: RouteFeatures,
    *,
    horizon: int | None = None,
    slack: float = 0.25,
    receding: bool = False,
) -> tuple[Demonstrations, int]:
    """Validate ``trips`` and pack them as ``Demonstrations`` with ``goals``: ``(demos, T)``.

    States `[N, L + 1]` are padded with the destination, actions `[N, L]` with 0, ``lengths``
    `[N]` are the moves per trip and ``goals`` `[N]` the destinations. ``T`` is ``horizon`` or
    :func:`choose_horizon`; it must cover the longest trip, except with ``receding=True``
    (RHIP), where ``horizon`` is the planning horizon H and trips may be longer.
    """
    validate_trips(trips, net, feats)
    T = choose_horizon(trips, slack=slack) if horizon is None else int(horizon)
    longest = int(trips.num_steps.max())
    if T < 1:
        raise ValueError(f"make_batch: horizon must be >= 1, got {T}")
    if T < longest and not receding:
        raise ValueError(
            f"make_batch: horizon {T} is shorter than the longest trip "
            f"({longest} moves, trip {int(np.argmax(trips.num_steps))})"
        )
    n = len(trips)
    states = np.zeros((n, longest + 1), np.int32)
    actions = np.zeros((n, longest), np.int32)
    for i, r in enumerate(trips.routes):
        a = route_actions(r, feats)
        states[i, : r.size] = r
        states[i, r.size :] = r[-1]
        actions[i, : a.size] = a
    demos = Demonstrations(
        jnp.asarray(states),
        jnp.asarray(actions),
        jnp.asarray(trips.num_steps.astype(np.int32)),
        goals=jnp.asarray(trips.destinations.astype(np.int32)),
    )
    return demos, T


def costs_to_reward(theta, features):
    """`[S, A]` reward ``-theta . f(s, a)`` of costs ``theta`` `[K]` (features `[S, A, K]`)."""
    return -jnp.einsum("sak,k->sa", features, theta)


# ---------------------------------------------------------------------- the objective
def objective_fn(
    net: RoadNetwork,
    feats: RouteFeatures,
    trips: Trips,
    *,
    horizon: int | None = None,
    boundary: Literal["goal", "shortest_path"] = "goal",
    receding: bool = False,
    **core_options,
):
    """``(value_and_grad(theta), T)``: the mean train log-probability and its gradient.

    :func:`maxent_jax.log_likelihood` of the trips (``method="ziebart2008"``, the destinations
    as ``goals``) with its gradient from ``jax.value_and_grad``, compiled as one function.
    Only the goals are closed over (the core groups trips by destination on concrete goals);
    the MDP and the routes are arguments, since as closed-over constants XLA spent seconds
    constant-folding them. Calling the core eagerly instead compiles its forward and
    transposed pieces one by one (measured ~10 s of compilation per model on a 42-segment city
    against ~2 s for one jitted function).

    ``core_options``: passed to :func:`maxent_jax.log_likelihood`, e.g. ``goal_batch_size`` and
    ``checkpoint_every`` (memory against compile time: on the DRT map with 200 trips,
    ``checkpoint_every=None, goal_batch_size=None`` compiled in 10 s instead of the bounded
    defaults' 31 s, for the same step time, at O(T S A) memory per destination).
    """
    demos, T = make_batch(trips, net, feats, horizon=horizon, receding=receding)
    mdp = route_mdp(feats)
    demos.validate(mdp, horizon=None if receding else T)  # once, eagerly, with the messages
    goals = demos.goals

    def objective(theta, mdp, states, actions, lengths):
        d = Demonstrations(states, actions, lengths, goals=goals)
        return log_likelihood(
            mdp,
            costs_to_reward(theta, mdp.features),
            d,
            horizon=T,
            method="ziebart2008",
            boundary=boundary,
            receding=receding,
            **core_options,
        )

    grad_fn = jax.jit(jax.value_and_grad(objective))

    def value_and_grad(theta):
        return grad_fn(jnp.asarray(theta, mdp.features.dtype), mdp, demos.states, demos.actions, demos.lengths)

    return value_and_grad, T


# ---------------------------------------------------------------------- fitting
@dataclasses.dataclass(frozen=True)
class MaxEntRoutes:
    """A fitted route model: ``theta`` `[K]` costs (reward = -theta . f), per-step history.

    ``horizon``: T (or RHIP's H); ``boundary`` / ``receding``: the model that was fitted.
    """

    theta: np.ndarray
    horizon: int
    log_prob: np.ndarray  # [evaluations] mean train log-probability
    grad_norm: np.ndarray
    boundary: Literal["goal", "shortest_path"] = "goal"
    receding: bool = False


def initial_costs(feats: RouteFeatures, *, per_minute: float = 10.0) -> np.ndarray:
    """A start for the costs: travel time only (``per_minute`` nats per minute)."""
    theta = np.zeros(feats.num_features, float_dtype())
    theta[feats.index("time")] = per_minute
    return theta


def fit_maxent(
    net: RoadNetwork,
    feats: RouteFeatures,
    trips: Trips,
    *,
    steps: int = 100,
    optimizer: Literal["lbfgs", "adam"] = "lbfgs",
    learning_rate: float = 0.2,
    l2: float = 1e-3,
    horizon: int | None = None,
    boundary: Literal["goal", "shortest_path"] = "goal",
    receding: bool = False,
    theta0=None,
    progress=None,
    **core_options,
) -> MaxEntRoutes:
    """Maximise the mean log-probability of ``trips`` (L2 ``l2``) over the costs.

    The objective is :func:`maxent_jax.log_likelihood` with the trips' destinations as goals
    (one backward pass per distinct destination) and its gradient is ``jax.grad``.
    ``boundary``: "goal" (MaxEnt) or "shortest_path" (MaxEnt++); ``receding=True`` with
    ``boundary="shortest_path"`` is RHIP with planning horizon ``horizon`` (required then).
    ``optimizer``: "lbfgs" (scipy L-BFGS-B, at most ``steps`` iterations) or "adam" (``steps``
    Adam steps of ``learning_rate``). ``core_options`` (``goal_batch_size``,
    ``checkpoint_every``, ``mesh``) go to the core, see :func:`objective_fn`.
    """
    from maxent_jax.train import OPTIMIZERS

    if steps < 1:
        raise ValueError(f"fit_maxent: steps must be >= 1, got {steps}")
    if optimizer not in OPTIMIZERS:  # the names maxent_jax.fit takes too
        raise ValueError(f"fit_maxent: optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
    if receding and horizon is None:
        raise ValueError("fit_maxent: receding=True (RHIP) needs the planning horizon H as horizon=")
    value_and_grad, T = objective_fn(
        net, feats, trips, horizon=horizon, boundary=boundary, receding=receding, **core_options
    )
    return fit_objective(
        value_and_grad,
        T,
        feats,
        steps=steps,
        optimizer=optimizer,
        learning_rate=learning_rate,
        l2=l2,
        boundary=boundary,
        receding=receding,
        theta0=theta0,
        progress=progress,
    )


def fit_objective(
    value_and_grad,
    T: int,
    feats: RouteFeatures,
    *,
    steps: int = 100,
    optimizer: Literal["lbfgs", "adam"] = "lbfgs",
    learning_rate: float = 0.2,
    l2: float = 1e-3,
    boundary: Literal["goal", "shortest_path"] = "goal",
    receding: bool = False,
    theta0=None,
    progress=None,
) -> MaxEntRoutes:
    """:func:`fit_maxent` on an objective from :func:`objective_fn` (reuses its compilation)."""
    theta = initial_costs(feats) if theta0 is None else np.asarray(theta0, float_dtype())
    theta, vals, norms = minimize(
        value_and_grad, theta, optimizer=optimizer, steps=steps, learning_rate=learning_rate, l2=l2, progress=progress
    )
    return MaxEntRoutes(theta, T, vals, norms, boundary, receding)


def maxent_log_probs(
    theta,
    feats: RouteFeatures,
    net: RoadNetwork,
    trips: Trips,
    *,
    horizon: int | None = None,
    boundary: Literal["goal", "shortest_path"] = "goal",
    receding: bool = False,
    **core_options,
) -> np.ndarray:
    """`[N]` log P(route | destination) of ``trips`` under costs ``theta``.

    :func:`maxent_jax.trajectory_log_probs` of the trips as goal-conditioned demonstrations
    (``boundary`` and ``receding`` as in :func:`fit_maxent`).
    """
    if receding and horizon is None:
        raise ValueError("maxent_log_probs: receding=True (RHIP) needs horizon=H")
    demos, T = make_batch(trips, net, feats, horizon=horizon, receding=receding)
    mdp = route_mdp(feats)
    reward = costs_to_reward(jnp.asarray(theta, mdp.features.dtype), mdp.features)
    return np.asarray(
        trajectory_log_probs(
            mdp, reward, demos, horizon=T, method="ziebart2008", boundary=boundary, receding=receding, **core_options
        )
    )


def maxent_covariance(
    theta,
    feats: RouteFeatures,
    net: RoadNetwork,
    trips: Trips,
    *,
    horizon: int | None = None,
    l2: float = 1e-3,
    boundary: Literal["goal", "shortest_path"] = "goal",
    receding: bool = False,
    **core_options,
) -> np.ndarray:
    """`[K, K]` covariance of the fitted costs ``theta``: the inverse observed information.

    ``maxent_jax._inference.covariance`` (the matrix behind :func:`maxent_jax.standard_errors`)
    of the trips' total log-probability with the penalty ``fit_maxent`` used (``l2``: the
    information includes N·l2·I, so columns that are identical on the network, whose split the
    data leave open, get the prior's spread instead of an error). Computed in float64, so that
    the directions only the penalty determines (eigenvalue N·l2: 1.3e-3 of the largest on the
    8x8 city of tests/test_routing_experiment.py, and smaller with a smaller l2) stay far above
    the singularity cut (100·K·eps: 1.5e-4 in float32 for K = 13, 3e-13 in float64).
    ``horizon``, ``boundary``, ``receding``: those of the fit.
    """
    from maxent_jax import _inference

    with jax.enable_x64(True):
        demos, T = make_batch(trips, net, feats, horizon=horizon, receding=receding)
        mdp = route_mdp(feats, dtype=jnp.float64)
        cov, _, _ = _inference.covariance(
            mdp,
            demos,
            jnp.asarray(theta, jnp.float64),
            horizon=T,
            method="ziebart2008",
            boundary=boundary,
            receding=receding,
            reward_model=_costs_reward,
            l2=float(l2),
            **core_options,
        )
    return cov


def _costs_reward(theta, features):  # one function object, so repeated calls hit jit's cache
    return costs_to_reward(theta, features)


# ---------------------------------------------------------------------- planning
def greedy_path(successors, policy, origin, goal):
    """`[T + 1]` states of a rollout of the one-hot time-indexed ``policy`` `[T, S, A]`
    from ``origin`` (it stays at ``goal`` once there)."""

    def step(s, pi_t):
        nxt = successors[s, jnp.argmax(pi_t[s])]
        nxt = jnp.where(s == goal, s, nxt)
        return nxt, nxt

    _, path = jax.lax.scan(step, origin, policy)
    return jnp.concatenate([jnp.asarray(origin)[None], path])


@functools.partial(jax.jit, static_argnames=("horizon",))
def _planned_paths(mdp, cost_sa, origins, goals, *, horizon):
    """`[N, T + 1]` argmin paths of costs `[N, S, A]` (or shared `[S, A]`), one goal per row."""
    shared = cost_sa.ndim == 2

    def one(args):
        c, o, g = args
        vi = value_iteration(mdp, -c, horizon=horizon, boundary="goal", goal=g)
        return greedy_path(mdp.successors[..., 0], vi.policy, o, g)

    costs = jnp.broadcast_to(cost_sa, (origins.shape[0],) + cost_sa.shape) if shared else cost_sa
    return jax.lax.map(one, (costs, origins, goals))


def trim_at_goal(path: np.ndarray, goal: int) -> np.ndarray:
    """``path`` up to and including its first visit of ``goal`` (all of it if never)."""
    hit = np.flatnonzero(path == goal)
    return path[: hit[0] + 1] if hit.size else path


def planned_routes(feats: RouteFeatures, cost_sa, origins, goals, *, horizon: int):
    """Cheapest route per trip under ``cost_sa`` (`[S, A]` shared or `[N, S, A]` per trip).

    :func:`maxent_jax.value_iteration` (``boundary="goal"``, ``goal=`` the trip's destination)
    over ``horizon`` time-indexed steps, then a rollout of its greedy policy; costs may be
    negative. Returns a tuple of segment arrays (a route that cannot reach its goal within
    ``horizon`` ends where the rollout stopped).
    """
    mdp = route_mdp(feats)
    goals = np.asarray(goals)
    paths = np.asarray(
        _planned_paths(
            mdp,
            jnp.asarray(cost_sa, mdp.features.dtype),
            jnp.asarray(origins, jnp.int32),
            jnp.asarray(goals, jnp.int32),
            horizon=int(horizon),
        )
    )
    return tuple(trim_at_goal(p, int(g)) for p, g in zip(paths, goals))


def best_routes(feats: RouteFeatures, cost_sa, origins, goals, *, horizon: int):
    """Most likely (cheapest) route per trip under ``cost_sa`` `[S, A]` (may be negative).

    The most likely route of a MaxEnt model with these costs; see :func:`planned_routes`.
    """
    return planned_routes(feats, cost_sa, origins, goals, horizon=horizon)
