"""Goal-conditioned MaxEnt route model (Ziebart et al. 2008) on a road network.

One reward is shared by all trips: ``r(s, a) = -theta . f(s, a)`` (``theta``: costs per feature).
Each trip's destination is an absorbing goal (``boundary="goal"``: log Z = 0 at the goal, a large
finite negative elsewhere at the horizon) and the backward pass runs per destination, vmapped
over a batch of destinations. The time-indexed horizon ``T`` covers the longest trip of the batch
(plus slack), chosen by :func:`make_batch`.

Two engines compute the same objective:

- ``engine="core"`` (default) builds the :class:`maxent_jax.SparseMDP` of the network
  (``B = 1``, features `[S, A, K]`), sets ``terminal`` to the trip's destination and calls
  :func:`maxent_jax.trajectory_log_probs` (``method="ziebart2008", boundary="goal"``) under
  ``jax.vmap``; the gradient comes from ``jax.grad``.
- ``engine="fast"`` is the seed's Algorithm 1 written for memory: the backward pass keeps only
  ``log Z_t`` `[T + 1, S]` per destination, the forward pass recomputes the local action
  probabilities from it, and the gradient is the classic empirical-minus-expected feature counts.
  It needs `O(T S)` memory per destination instead of autodiff's `O(T S A)` residuals, which is
  what lets one gradient step run on the 300,000-segment city.

Tests check that both engines agree, and against brute-force path enumeration.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .drivers import Trips, route_actions, validate_trips
from .features import RouteFeatures
from .network import RoadNetwork

NEG = -1e9  # log Z of "goal unreachable in the remaining steps" (finite, never NaN)
BIG = 1e9  # cost-to-go of the same (hard-min planning)


class RouteBatch(NamedTuple):
    """A batch of trips as arrays (N trips, horizon T).

    states: `[N, T + 1]` int (padded with the destination), actions: `[N, T]` int (0 pad),
    lengths: `[N]` moves per trip, goals: `[N]` destination segment, counts: `[N, K]` feature
    counts of the demonstrated routes; unique_goals: `[G]` distinct destinations, goal_index:
    `[N]` position of each trip's goal in unique_goals, origin_weights: `[S, G]` number of trips
    from each origin to each distinct destination.
    """

    states: jax.Array
    actions: jax.Array
    lengths: jax.Array
    goals: jax.Array
    counts: jax.Array
    unique_goals: jax.Array
    goal_index: jax.Array
    origin_weights: jax.Array


def choose_horizon(trips: Trips, *, slack: float = 0.25, minimum: int = 4) -> int:
    """Horizon covering the longest trip of the batch plus ``slack`` (fraction) extra steps."""
    longest = int(trips.num_steps.max())
    return max(minimum, longest + int(math.ceil(slack * longest)))


def make_batch(trips: Trips, net: RoadNetwork, feats: RouteFeatures, *,
               horizon: int | None = None, slack: float = 0.25) -> tuple[RouteBatch, int]:
    """Validate ``trips`` and pack them; returns ``(batch, horizon)``."""
    validate_trips(trips, net, feats)
    T = choose_horizon(trips, slack=slack) if horizon is None else int(horizon)
    longest = int(trips.num_steps.max())
    if T < longest:
        raise ValueError(f"make_batch: horizon {T} is shorter than the longest trip "
                         f"({longest} moves, trip {int(np.argmax(trips.num_steps))})")
    n = len(trips)
    states = np.zeros((n, T + 1), np.int32)
    actions = np.zeros((n, T), np.int32)
    counts = np.zeros((n, feats.num_features), np.float32)
    for i, r in enumerate(trips.routes):
        a = route_actions(r, feats)
        states[i, : r.size] = r
        states[i, r.size:] = r[-1]
        actions[i, : a.size] = a
        counts[i] = feats.features[r[:-1], a].sum(0)
    unique, goal_index = np.unique(trips.destinations, return_inverse=True)
    weights = np.zeros((net.num_segments, unique.size), np.float32)
    np.add.at(weights, (trips.origins, goal_index), 1.0)
    batch = RouteBatch(jnp.asarray(states), jnp.asarray(actions),
                       jnp.asarray(trips.num_steps.astype(np.int32)),
                       jnp.asarray(trips.destinations.astype(np.int32)), jnp.asarray(counts),
                       jnp.asarray(unique.astype(np.int32)),
                       jnp.asarray(goal_index.astype(np.int32)), jnp.asarray(weights))
    return batch, T


# ---------------------------------------------------------------------- fast engine
def log_partition(successors, mask, reward_sa, goal, *, horizon: int):
    """`[T + 1, S]` log Z_t(s) of paths from ``s`` at time t reaching ``goal`` by time T.

    successors, mask, reward_sa: `[S, A]`; goal: scalar segment index. Row T is the boundary
    (0 at the goal, NEG elsewhere); the goal is absorbing (log Z = 0 at every t).
    """
    s = successors.shape[0]
    is_goal = jnp.arange(s) == goal
    boundary = jnp.where(is_goal, 0.0, NEG).astype(reward_sa.dtype)

    def step(logz_next, _):
        q = jnp.where(mask, reward_sa + logz_next[successors], NEG)
        logz = jnp.maximum(jax.nn.logsumexp(q, axis=1), NEG)
        logz = jnp.where(is_goal, 0.0, logz)
        return logz, logz

    _, rows = jax.lax.scan(step, boundary, None, length=horizon)
    return jnp.concatenate([rows[::-1], boundary[None]], axis=0)


def _trip_log_prob(reward_sa, logz0, states, actions, lengths):
    """log P(route | goal) = sum of rewards along the route - log Z_0(origin)."""
    t = jnp.arange(actions.shape[0])
    r = reward_sa[states[:-1], actions]
    return jnp.sum(jnp.where(t < lengths, r, 0.0)) - logz0[states[0]]


def _expected_counts(successors, mask, reward_sa, features, logz, origin, goal):
    """`[K]` expected feature counts of paths origin -> goal (forward pass of Algorithm 1)."""
    s = successors.shape[0]
    not_goal = jnp.arange(s) != goal
    d0 = jnp.zeros(s, reward_sa.dtype).at[origin].set(1.0)

    def step(carry, rows):
        d, acc = carry
        logz_t, logz_next = rows
        pol = jnp.exp(jnp.where(mask, reward_sa + logz_next[successors] - logz_t[:, None],
                                -jnp.inf))
        d_sa = jnp.where(not_goal[:, None], d[:, None] * pol, 0.0)
        d_next = jax.ops.segment_sum(d_sa.ravel(), successors.ravel(), num_segments=s)
        d_next = d_next + jnp.where(not_goal, 0.0, d)
        return (d_next, acc + d_sa), None

    (_, acc), _ = jax.lax.scan(step, (d0, jnp.zeros_like(reward_sa)), (logz[:-1], logz[1:]))
    return jnp.einsum("sa,sak->k", acc, features)


def predecessors(successors, mask) -> np.ndarray:
    """`[S, P]` flat indices ``s * A + a`` of the moves entering each segment (pad ``S * A``)."""
    s, a = successors.shape
    flat = np.flatnonzero(np.asarray(mask).ravel())
    dst = np.asarray(successors).ravel()[flat]
    order = np.argsort(dst, kind="stable")
    counts = np.bincount(dst, minlength=s)
    p = max(int(counts.max(initial=0)), 1)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(order.size) - np.repeat(starts, counts)
    out = np.full((s, p), s * a, np.int32)
    out[dst[order], slot] = flat[order]
    return out


def batched_log_partition(successors, mask, reward_sa, goals, *, horizon: int):
    """`[T + 1, S, N]` log Z for N destinations at once (batch on the trailing axis).

    The same recursion as :func:`log_partition` (``jax.vmap`` of it gives the same numbers);
    keeping the destinations on the last axis makes every gather move whole rows, which is
    several times faster on CPU than the vmapped gather.
    """
    s = successors.shape[0]
    is_goal = jnp.arange(s)[:, None] == goals[None, :]
    boundary = jnp.where(is_goal, 0.0, NEG).astype(reward_sa.dtype)

    def step(logz_next, _):
        q = jnp.where(mask[..., None], reward_sa[..., None] + logz_next[successors], NEG)
        logz = jnp.maximum(jax.nn.logsumexp(q, axis=1), NEG)
        logz = jnp.where(is_goal, 0.0, logz)
        return logz, logz

    _, rows = jax.lax.scan(step, boundary, None, length=horizon)
    return jnp.concatenate([rows[::-1], boundary[None]], axis=0)


def _batched_expected_counts(successors, mask, preds, reward_sa, features, logz, d0, goals):
    """`[G, K]` expected feature counts (forward pass with predecessor gathers, no scatter).

    d0: `[S, G]` start mass per destination (the visitation is linear in it, so all trips to a
    destination share one forward pass).
    """
    s, a = successors.shape
    n = goals.shape[0]
    not_goal = jnp.arange(s)[:, None] != goals[None, :]
    pad = jnp.zeros((1, n), reward_sa.dtype)

    def step(carry, rows):
        d, acc = carry
        logz_t, logz_next = rows
        logit = reward_sa[..., None] + logz_next[successors] - logz_t[:, None, :]
        pol = jnp.where(mask[..., None], jnp.exp(jnp.minimum(logit, 0.0)), 0.0)
        d_sa = jnp.where(not_goal[:, None, :], d[:, None, :] * pol, 0.0)  # [S, A, N]
        flat = jnp.concatenate([d_sa.reshape(s * a, n), pad], axis=0)
        d_next = flat[preds].sum(axis=1) + jnp.where(not_goal, 0.0, d)
        return (d_next, acc + d_sa), None

    init = (d0, jnp.zeros((s, a, n), reward_sa.dtype))
    (_, acc), _ = jax.lax.scan(step, init, (logz[:-1], logz[1:]))
    return jnp.einsum("san,sak->nk", acc, features)


@functools.partial(jax.jit, static_argnames=("horizon", "with_grad"))
def fast_objective(theta, successors, mask, preds, features, batch: RouteBatch, *,
                   horizon: int, with_grad: bool = True):
    """Mean log-probability of the batch's routes and its gradient wrt the costs ``theta``.

    preds: :func:`predecessors` of the network. Returns ``(mean_log_prob, grad)``; grad `[K]` =
    mean(expected - demonstrated counts) (the gradient of the mean log-probability wrt
    ``theta``, since reward = -theta . f).
    """
    reward_sa = -jnp.einsum("sak,k->sa", features, theta)
    logz = batched_log_partition(successors, mask, reward_sa, batch.unique_goals,
                                 horizon=horizon)  # one backward pass per distinct destination
    logz0 = logz[0][:, batch.goal_index]  # [S, N]
    lp = jax.vmap(_trip_log_prob, in_axes=(None, 1, 0, 0, 0))(
        reward_sa, logz0, batch.states, batch.actions, batch.lengths)
    if not with_grad:
        return jnp.mean(lp), jnp.zeros_like(theta)
    expected = _batched_expected_counts(successors, mask, preds, reward_sa, features, logz,
                                        batch.origin_weights, batch.unique_goals)
    n = batch.states.shape[0]
    return jnp.mean(lp), (expected.sum(0) - batch.counts.sum(0)) / n


# ---------------------------------------------------------------------- core engine
def route_mdp(feats: RouteFeatures, *, dtype=jnp.float32):
    """The network as a deterministic :class:`maxent_jax.SparseMDP` (B = 1, `[S, A, K]`)."""
    from maxent_jax import SparseMDP

    s = feats.successors.shape[0]
    return SparseMDP(
        successors=jnp.asarray(feats.successors[..., None]),
        probabilities=jnp.asarray(np.ones(feats.successors.shape + (1,)), dtype),
        initial=jnp.full((s,), 1.0 / s, dtype),
        action_mask=jnp.asarray(feats.mask),
        features=jnp.asarray(feats.features, dtype),
        terminal=jnp.zeros((s,), bool))


def core_log_probs(theta, mdp, batch: RouteBatch, *, horizon: int):
    """`[N]` log P(route | destination) with the core engine, vmapped over destinations."""
    from maxent_jax import Demonstrations, trajectory_log_probs

    s = mdp.num_states
    reward_sa = -jnp.einsum("sak,k->sa", mdp.features, theta)

    def one(states, actions, lengths, goal):
        m = mdp.replace(terminal=jnp.arange(s) == goal)
        demos = Demonstrations(states[None], actions[None], lengths[None])
        lp = trajectory_log_probs(m, reward_sa, demos, horizon=horizon,
                                  method="ziebart2008", boundary="goal")
        return lp[0]

    return jax.vmap(one)(batch.states, batch.actions, batch.lengths, batch.goals)


@functools.partial(jax.jit, static_argnames=("horizon",))
def core_objective(theta, mdp, batch: RouteBatch, *, horizon: int):
    """``(mean log-probability, gradient wrt theta)`` via the core engine and ``jax.grad``."""
    return jax.value_and_grad(
        lambda th: jnp.mean(core_log_probs(th, mdp, batch, horizon=horizon)))(theta)


# ---------------------------------------------------------------------- fitting
@dataclasses.dataclass(frozen=True)
class MaxEntRoutes:
    """A fitted route model: ``theta`` `[K]` costs (reward = -theta . f), per-step history."""

    theta: np.ndarray
    horizon: int
    log_prob: np.ndarray  # [evaluations] mean train log-probability
    grad_norm: np.ndarray


def initial_costs(feats: RouteFeatures, *, per_minute: float = 10.0) -> np.ndarray:
    """A start for the costs: travel time only (``per_minute`` nats per minute)."""
    theta = np.zeros(feats.num_features, np.float32)
    theta[feats.index("time")] = per_minute
    return theta


def _minimize(value_and_grad, theta0, *, optimizer: str, steps: int, learning_rate: float,
              l2: float, progress=None):
    """Minimise ``-objective + l2/2 |theta|^2``; value_and_grad(theta) -> (objective, grad).

    ``optimizer="lbfgs"``: scipy's L-BFGS-B (at most ``steps`` iterations), "adam": optax Adam.
    Returns (theta, objective per evaluation, gradient norm per evaluation).
    """
    vals, norms = [], []

    def loss(th):
        val, g = value_and_grad(jnp.asarray(th, jnp.float32))
        val, g = float(val), np.asarray(g, np.float64)
        th = np.asarray(th, np.float64)
        grad = -g + l2 * th
        vals.append(val)
        norms.append(float(np.linalg.norm(grad)))
        if progress is not None:
            progress(len(vals) - 1, val)
        return -val + 0.5 * l2 * float(th @ th), grad

    if optimizer == "lbfgs":
        from scipy.optimize import minimize

        out = minimize(loss, np.asarray(theta0, np.float64), jac=True, method="L-BFGS-B",
                       options={"maxiter": steps, "gtol": 1e-6})
        theta = out.x
    elif optimizer == "adam":
        import optax

        opt = optax.adam(learning_rate)
        theta = jnp.asarray(theta0, jnp.float32)
        state = opt.init(theta)
        for _ in range(steps):
            _, grad = loss(np.asarray(theta))
            updates, state = opt.update(jnp.asarray(grad, jnp.float32), state, theta)
            theta = optax.apply_updates(theta, updates)
    else:
        raise ValueError(f"optimizer must be 'lbfgs' or 'adam', got {optimizer!r}")
    return np.asarray(theta, np.float32), np.array(vals), np.array(norms)


def fit_maxent(net: RoadNetwork, feats: RouteFeatures, trips: Trips, *, steps: int = 100,
               optimizer: str = "lbfgs", learning_rate: float = 0.2, l2: float = 1e-3,
               horizon: int | None = None, engine: str = "fast", theta0=None,
               progress=None) -> MaxEntRoutes:
    """Maximise the mean log-probability of ``trips`` (L2 ``l2``) over the costs.

    ``engine``: "core" (SparseMDP + maxent_jax.trajectory_log_probs + jax.grad, vmapped over
    trips) or "fast" (Algorithm 1, one backward pass per distinct destination, see module doc);
    both give the same objective and gradient. ``optimizer``: "lbfgs" (scipy L-BFGS-B, at most
    ``steps`` iterations) or "adam" (``steps`` Adam steps of ``learning_rate``).
    """
    if engine not in ("core", "fast"):
        raise ValueError(f"fit_maxent: engine must be 'core' or 'fast', got {engine!r}")
    if steps < 1:
        raise ValueError(f"fit_maxent: steps must be >= 1, got {steps}")
    batch, T = make_batch(trips, net, feats, horizon=horizon)
    theta = initial_costs(feats) if theta0 is None else np.asarray(theta0, np.float32)
    if engine == "core":
        mdp = route_mdp(feats)

        def objective(th):
            return core_objective(th, mdp, batch, horizon=T)
    else:
        succ, mask, f = (jnp.asarray(feats.successors), jnp.asarray(feats.mask),
                         jnp.asarray(feats.features))
        preds = jnp.asarray(predecessors(feats.successors, feats.mask))

        def objective(th):
            return fast_objective(th, succ, mask, preds, f, batch, horizon=T)

    theta, vals, norms = _minimize(objective, theta, optimizer=optimizer, steps=steps,
                                   learning_rate=learning_rate, l2=l2, progress=progress)
    return MaxEntRoutes(theta, T, vals, norms)


def maxent_log_probs(theta, feats: RouteFeatures, net: RoadNetwork, trips: Trips, *,
                     horizon: int | None = None) -> np.ndarray:
    """`[N]` log P(route | destination) of ``trips`` under costs ``theta`` (fast engine)."""
    batch, T = make_batch(trips, net, feats, horizon=horizon)
    succ, mask, f = (jnp.asarray(feats.successors), jnp.asarray(feats.mask),
                     jnp.asarray(feats.features))
    reward_sa = -jnp.einsum("sak,k->sa", f, jnp.asarray(theta, jnp.float32))

    @jax.jit
    def one(states, actions, lengths, goal):
        logz = log_partition(succ, mask, reward_sa, goal, horizon=T)
        return _trip_log_prob(reward_sa, logz[0], states, actions, lengths)

    return np.asarray(jax.lax.map(lambda x: one(*x), (batch.states, batch.actions,
                                                      batch.lengths, batch.goals)))


# ---------------------------------------------------------------------- planning helpers
def cost_to_go(successors, mask, cost_sa, goal, *, horizon: int, features=None):
    """Hard-min planning to ``goal``: `[T + 1, S]` cost-to-go (BIG where unreachable).

    With ``features`` `[S, A, K]` also returns `[S, K]` feature counts of the t = 0 argmin paths.
    """
    s = successors.shape[0]
    is_goal = jnp.arange(s) == goal
    v_end = jnp.where(is_goal, 0.0, BIG).astype(cost_sa.dtype)
    k = 0 if features is None else features.shape[-1]
    phi_end = jnp.zeros((s, k), cost_sa.dtype)

    def step(carry, _):
        v_next, phi_next = carry
        q = jnp.where(mask, cost_sa + v_next[successors], 2 * BIG)
        a = jnp.argmin(q, axis=1)
        v = jnp.where(is_goal, 0.0, jnp.minimum(q[jnp.arange(s), a], BIG))
        if features is not None:
            nxt = successors[jnp.arange(s), a]
            phi = features[jnp.arange(s), a] + phi_next[nxt]
            phi = jnp.where(is_goal[:, None] | (v >= BIG)[:, None], 0.0, phi)
        else:
            phi = phi_next
        return (v, phi), v

    (_, phi), rows = jax.lax.scan(step, (v_end, phi_end), None, length=horizon)
    v = jnp.concatenate([rows[::-1], v_end[None]], axis=0)
    return (v, phi) if features is not None else v


def decode(successors, mask, cost_sa, v, origin, goal):
    """`[T + 1]` states of the time-indexed argmin path (stays at the goal once reached)."""
    horizon = v.shape[0] - 1

    def step(s, t):
        q = jnp.where(mask[s], cost_sa[s] + v[t + 1][successors[s]], 2 * BIG)
        nxt = successors[s, jnp.argmin(q)]
        nxt = jnp.where(s == goal, s, nxt)
        return nxt, nxt

    _, path = jax.lax.scan(step, origin, jnp.arange(horizon))
    return jnp.concatenate([jnp.asarray(origin)[None], path])


@functools.partial(jax.jit, static_argnames=("horizon",))
def _best_paths_shared(successors, mask, cost_sa, origins, goals, *, horizon):
    def one(o, g):
        v = cost_to_go(successors, mask, cost_sa, g, horizon=horizon)
        return decode(successors, mask, cost_sa, v, o, g)
    return jax.lax.map(lambda x: one(*x), (origins, goals))


def _trim(path: np.ndarray, goal: int) -> np.ndarray:
    hit = np.flatnonzero(path == goal)
    return path[: hit[0] + 1] if hit.size else path


def best_routes(feats: RouteFeatures, cost_sa, origins, goals, *, horizon: int):
    """Most likely (cheapest) route per trip under ``cost_sa`` `[S, A]` (may be negative).

    Time-indexed hard-min planning over ``horizon`` steps; returns a tuple of segment arrays
    (a route that cannot reach its goal within ``horizon`` ends where the planner stopped).
    """
    paths = _best_paths_shared(jnp.asarray(feats.successors), jnp.asarray(feats.mask),
                               jnp.asarray(cost_sa, jnp.float32),
                               jnp.asarray(origins, jnp.int32), jnp.asarray(goals, jnp.int32),
                               horizon=horizon)
    paths = np.asarray(paths)
    return tuple(_trim(p, int(g)) for p, g in zip(paths, goals))
