"""Baselines of Ziebart et al. 2008's route experiment (real implementations).

- **Time-based**: the fastest route (cost = free-flow travel time).
- **Max Margin Planning** (Ratliff, Bagnell & Zinkevich 2006): minimise
  ``l2/2 |w|^2 + mean_i [ w . F(demo_i) - min_path (w . F(path) - loss_i(path)) ]`` by
  subgradient steps ``w <- w - eta_k (l2 w + F(demo_i) - F(path*_i))``, where ``path*_i`` comes from
  loss-augmented planning: the cheapest route under ``w . f - loss`` with the loss of a move equal
  to ``loss_per_km`` times the length of a segment entered off the demonstrated route.
- **Action-based model** (the local model of Bayesian IRL / hybrid IRL): a Boltzmann policy on
  hard-max Q values, ``pi(a | s) ∝ exp(Q*(s, a))`` with ``Q*(s, a) = -(w . f(s, a) + V*(s'))`` and
  ``V*`` the shortest cost-to-go to the destination; ``w`` maximises the demonstrated actions'
  log-likelihood (``jax.grad`` through ``V*``: the gradient of a hard max is that of its argmax,
  which is Danskin's theorem, so it equals the argmin path's feature counts).
  Its most likely route maximises the product of local action probabilities; it suffers the
  label bias the seed describes (a move out of a segment with one successor costs nothing).
- **Action (costs)**: the cheapest route under the action model's learned costs ``w``.

All planners are the core's :func:`maxent_jax.value_iteration` toward each trip's destination
(``goal=``), through :func:`maxent_jax.routing.maxent.planned_routes`; this module has no
recursion of its own.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import value_iteration
from maxent_jax._validation import IMPOSSIBLE, NEG, float_dtype

from .drivers import Trips
from .features import RouteFeatures, route_mdp
from ._optimize import minimize
from .maxent import costs_to_reward, greedy_path, initial_costs, make_batch, planned_routes
from .network import RoadNetwork

__all__ = ["action_best_routes", "action_route_log_probs", "fit_action", "fit_mmp", "linear_costs", "time_costs"]


def time_costs(feats: RouteFeatures) -> np.ndarray:
    """`[S, A]` transition costs of the time-based model (minutes of the entered segment)."""
    return feats.features[..., feats.index("time")].astype(float_dtype())


def linear_costs(theta, feats: RouteFeatures) -> np.ndarray:
    """`[S, A]` costs ``theta . f(s, a)``."""
    return np.einsum("sak,k->sa", feats.features, np.asarray(theta, float_dtype()))


def _route_counts(demos, features):
    """`[N, K]` feature counts of each demonstrated route."""
    f = features[demos.states[:, :-1], demos.actions]
    return jnp.sum(jnp.where(demos.step_mask[..., None], f, 0.0), axis=1)


def _path_counts(successors, features, path, goal):
    """`[K]` feature counts of a state path `[T + 1]` up to its goal."""
    s, nxt = path[:-1], path[1:]
    a = jnp.argmax(successors[s] == nxt[:, None], axis=-1)
    return jnp.sum(jnp.where((s != goal)[:, None], features[s, a], 0.0), axis=0)


# ---------------------------------------------------------------------- Max Margin Planning
@functools.partial(jax.jit, static_argnames=("horizon",))
def _mmp_subgradient(theta, mdp, demos, counts, length_km, loss_per_km, *, horizon):
    """mean_i [F(demo_i) - F(loss-augmented path_i)] and the mean structured hinge loss."""
    succ, feats = mdp.successors[..., 0], mdp.features
    cost = -costs_to_reward(theta, feats)

    def one(args):
        states, goal, count = args
        on_route = jnp.zeros(succ.shape[0], bool).at[states].set(True)
        loss_sa = jnp.where(on_route[succ], 0.0, loss_per_km * length_km[succ])
        vi = value_iteration(mdp, -(cost - loss_sa), horizon=horizon, boundary="goal", goal=goal)
        path = greedy_path(succ, vi.policy, states[0], goal)
        hinge = count @ theta + vi.v[0, states[0]]  # demo cost - min augmented cost
        return count - _path_counts(succ, feats, path, goal), hinge

    g, hinge = jax.lax.map(one, (demos.states, demos.goals, counts))
    return g.mean(0), hinge.mean()


@dataclasses.dataclass(frozen=True)
class LinearCostModel:
    """Learned costs ``theta`` `[K]` and the training history (MMP: regularised hinge loss
    per step; action model: mean log-probability per evaluation)."""

    theta: np.ndarray
    history: np.ndarray


def fit_mmp(
    net: RoadNetwork,
    feats: RouteFeatures,
    trips: Trips,
    *,
    steps: int = 100,
    learning_rate: float = 2.0,
    l2: float = 1e-2,
    loss_per_km: float = 5.0,
    horizon: int | None = None,
    theta0=None,
) -> LinearCostModel:
    """Max Margin Planning by subgradient descent (step ``learning_rate / sqrt(k + 1)``).

    Returns the average of the iterates (the usual subgradient-method output); ``history`` is
    the regularised hinge objective per step.
    """
    if steps < 1:
        raise ValueError(f"fit_mmp: steps must be >= 1, got {steps}")
    demos, T = make_batch(trips, net, feats, horizon=horizon)
    mdp = route_mdp(feats)
    counts = _route_counts(demos, mdp.features)
    dtype = mdp.features.dtype
    length_km = jnp.asarray(net.length / 1000.0, dtype)
    theta = jnp.asarray(initial_costs(feats) if theta0 is None else theta0, dtype)
    avg = jnp.zeros_like(theta)
    hist = []
    for k in range(steps):
        g, hinge = _mmp_subgradient(theta, mdp, demos, counts, length_km, jnp.asarray(loss_per_km, dtype), horizon=T)
        hist.append(float(hinge + 0.5 * l2 * theta @ theta))
        theta = theta - learning_rate / np.sqrt(k + 1.0) * (l2 * theta + g)
        avg = avg + (theta - avg) / (k + 1.0)
    return LinearCostModel(np.asarray(avg), np.array(hist))


# ---------------------------------------------------------------------- action-based model
def _goal_values(theta, mdp, goals, horizon):
    """`[G, S]` hard-max value V*(s) = -(shortest cost-to-go) toward each goal, t = 0.

    One core value iteration per goal under ``jax.checkpoint``: reverse mode keeps one goal's
    residuals at a time instead of all of them.
    """
    reward = costs_to_reward(theta, mdp.features)

    @jax.checkpoint
    def one(goal):
        return value_iteration(mdp, reward, horizon=horizon, boundary="goal", goal=goal).v[0]

    return jax.lax.map(one, goals)


def _action_log_policy(theta, mdp, v_star):
    """`[S, A]` log pi(a | s) ∝ Q*(s, a) = -theta . f(s, a) + V*(s') (impossible moves: NEG)."""
    succ = mdp.successors[..., 0]
    q = costs_to_reward(theta, mdp.features) + v_star[succ]
    ok = mdp.action_mask & ~(v_star[succ] <= IMPOSSIBLE)  # a NaN value stays NaN
    return jax.nn.log_softmax(jnp.where(ok, q, NEG), axis=-1)


@functools.partial(jax.jit, static_argnames=("horizon",))
def action_log_probs(theta, mdp, demos, unique_goals, goal_index, *, horizon):
    """`[N]` sum_t log pi(a_t | s_t) of the demonstrated routes under the action-based model."""
    v_star = _goal_values(theta, mdp, unique_goals, horizon)

    def one(states, actions, mask, gi):
        logp = _action_log_policy(theta, mdp, v_star[gi])
        return jnp.sum(jnp.where(mask, logp[states[:-1], actions], 0.0))

    return jax.vmap(one)(demos.states, demos.actions, demos.step_mask, goal_index)


def _goal_index(demos):
    unique, index = np.unique(np.asarray(demos.goals), return_inverse=True)
    return jnp.asarray(unique, jnp.int32), jnp.asarray(index.ravel(), jnp.int32)


def fit_action(
    net: RoadNetwork,
    feats: RouteFeatures,
    trips: Trips,
    *,
    steps: int = 100,
    optimizer: Literal["lbfgs", "adam"] = "lbfgs",
    learning_rate: float = 0.2,
    l2: float = 1e-3,
    horizon: int | None = None,
    theta0=None,
) -> LinearCostModel:
    """Maximum-likelihood costs of the action-based model (L-BFGS or Adam, like fit_maxent)."""
    if steps < 1:
        raise ValueError(f"fit_action: steps must be >= 1, got {steps}")
    demos, T = make_batch(trips, net, feats, horizon=horizon)
    mdp = route_mdp(feats)
    unique, index = _goal_index(demos)
    theta = initial_costs(feats) if theta0 is None else np.asarray(theta0, float_dtype())

    vg = jax.jit(
        jax.value_and_grad(  # arrays as arguments: no constant folding
            lambda x, m, d, u, i: jnp.mean(action_log_probs(x, m, d, u, i, horizon=T))
        )
    )

    def value_and_grad(th):
        return vg(th, mdp, demos, unique, index)

    theta, vals, _ = minimize(
        value_and_grad, theta, optimizer=optimizer, steps=steps, learning_rate=learning_rate, l2=l2
    )
    return LinearCostModel(theta, vals)  # mean train log-probability per evaluation


@functools.partial(jax.jit, static_argnames=("horizon",))
def _action_nll(theta, mdp, goals, *, horizon):
    """`[G, S, A]` -log pi(a | s) toward each goal (finite; impossible moves capped)."""
    v_star = _goal_values(theta, mdp, goals, horizon)
    logp = jax.vmap(lambda v: _action_log_policy(theta, mdp, v))(v_star)
    return jnp.minimum(-logp, -IMPOSSIBLE)


def action_best_routes(theta, feats: RouteFeatures, origins, goals, *, horizon: int):
    """Most likely route of the action-based model: max prod_t pi(a_t | s_t) per trip
    (the cheapest route under the costs -log pi)."""
    mdp = route_mdp(feats)
    unique, index = np.unique(np.asarray(goals), return_inverse=True)
    nll = _action_nll(jnp.asarray(theta, mdp.features.dtype), mdp, jnp.asarray(unique, jnp.int32), horizon=int(horizon))
    return planned_routes(feats, nll[jnp.asarray(index.ravel())], origins, goals, horizon=horizon)


def action_route_log_probs(
    theta, feats: RouteFeatures, net: RoadNetwork, trips: Trips, *, horizon: int | None = None
) -> np.ndarray:
    """`[N]` log-probability of ``trips`` under the action-based model."""
    demos, T = make_batch(trips, net, feats, horizon=horizon)
    unique, index = _goal_index(demos)
    mdp = route_mdp(feats)
    return np.asarray(action_log_probs(jnp.asarray(theta, mdp.features.dtype), mdp, demos, unique, index, horizon=T))
