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
  log-likelihood (gradient through ``V*`` by Danskin's theorem: the argmin path's feature counts).
  Its most likely route maximises the product of local action probabilities; it suffers the
  label bias the seed describes (a move out of a segment with one successor costs nothing).
- **Action (costs)**: the cheapest route under the action model's learned costs ``w``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .drivers import Trips
from .features import RouteFeatures
from .maxent import BIG, _trim, cost_to_go, decode, initial_costs, make_batch
from .network import RoadNetwork


def time_costs(feats: RouteFeatures) -> np.ndarray:
    """`[S, A]` transition costs of the time-based model (minutes of the entered segment)."""
    return feats.features[..., feats.index("time")]


def linear_costs(theta, feats: RouteFeatures) -> np.ndarray:
    """`[S, A]` costs ``theta . f(s, a)``."""
    return np.einsum("sak,k->sa", feats.features, np.asarray(theta, np.float32))


def _decode_counts(successors, mask, features, cost_sa, v, origin, goal):
    """Feature counts `[K]` of the time-indexed argmin path of ``cost_sa`` from ``origin``."""
    horizon = v.shape[0] - 1

    def step(s, t):
        q = jnp.where(mask[s], cost_sa[s] + v[t + 1][successors[s]], 2 * BIG)
        a = jnp.argmin(q)
        done = s == goal
        f = jnp.where(done, 0.0, features[s, a])
        return jnp.where(done, s, successors[s, a]), f

    _, fs = jax.lax.scan(step, origin, jnp.arange(horizon))
    return fs.sum(0)


# ---------------------------------------------------------------------- Max Margin Planning
@functools.partial(jax.jit, static_argnames=("horizon",))
def _mmp_subgradient(theta, successors, mask, features, length_km, batch, loss_per_km, *,
                     horizon):
    """mean_i [F(demo_i) - F(loss-augmented path_i)] and the mean structured hinge loss."""
    s = successors.shape[0]
    cost = jnp.einsum("sak,k->sa", features, theta)

    def one(states, goal, counts):
        on_route = jnp.zeros(s, bool).at[states].set(True)
        loss_sa = jnp.where(on_route[successors], 0.0, loss_per_km * length_km[successors])
        aug = jnp.where(mask, cost - loss_sa, 0.0)
        v = cost_to_go(successors, mask, aug, goal, horizon=horizon)
        f_aug = _decode_counts(successors, mask, features, aug, v, states[0], goal)
        hinge = counts @ theta - v[0, states[0]]
        return counts - f_aug, hinge

    g, hinge = jax.lax.map(lambda x: one(*x), (batch.states, batch.goals, batch.counts))
    return g.mean(0), hinge.mean()


@dataclasses.dataclass(frozen=True)
class LinearCostModel:
    """Learned costs ``theta`` `[K]` and the training history (MMP: regularised hinge loss
    per step; action model: mean log-probability per evaluation)."""

    theta: np.ndarray
    history: np.ndarray


def fit_mmp(net: RoadNetwork, feats: RouteFeatures, trips: Trips, *, steps: int = 100,
            learning_rate: float = 2.0, l2: float = 1e-2, loss_per_km: float = 5.0,
            horizon: int | None = None, theta0=None) -> LinearCostModel:
    """Max Margin Planning by subgradient descent (step ``learning_rate / sqrt(k + 1)``).

    Returns the average of the iterates (the usual subgradient-method output); ``history`` is
    the regularised hinge objective per step.
    """
    if steps < 1:
        raise ValueError(f"fit_mmp: steps must be >= 1, got {steps}")
    batch, T = make_batch(trips, net, feats, horizon=horizon)
    succ, mask, f = (jnp.asarray(feats.successors), jnp.asarray(feats.mask),
                     jnp.asarray(feats.features))
    length_km = jnp.asarray(net.length / 1000.0, jnp.float32)
    theta = jnp.asarray(initial_costs(feats) if theta0 is None else theta0, jnp.float32)
    avg = jnp.zeros_like(theta)
    hist = []
    for k in range(steps):
        g, hinge = _mmp_subgradient(theta, succ, mask, f, length_km, batch,
                                    jnp.float32(loss_per_km), horizon=T)
        hist.append(float(hinge + 0.5 * l2 * theta @ theta))
        theta = theta - learning_rate / np.sqrt(k + 1.0) * (l2 * theta + g)
        avg = avg + (theta - avg) / (k + 1.0)
    return LinearCostModel(np.asarray(avg), np.array(hist))


# ---------------------------------------------------------------------- action-based model
def _goal_tables(theta, successors, mask, features, goals, horizon):
    """Per destination: `[G, S]` shortest cost-to-go and `[G, S, K]` its path feature counts."""
    cost = jnp.einsum("sak,k->sa", features, theta)

    def one(goal):
        v, phi = cost_to_go(successors, mask, cost, goal, horizon=horizon, features=features)
        return v[0], phi

    return jax.lax.map(one, goals)


def _action_logits(theta, successors, mask, features, v0, phi, states):
    """`[..., A]` hard-max Q logits at ``states`` with V* = theta . phi (Danskin)."""
    nxt = successors[states]  # [..., A]
    q = -(jnp.einsum("...ak,k->...a", features[states], theta)
          + jnp.einsum("...ak,k->...a", phi[nxt], theta))
    ok = mask[states] & (v0[nxt] < BIG)
    return jnp.where(ok, q, -BIG)


@functools.partial(jax.jit, static_argnames=("horizon",))
def action_log_probs(theta, successors, mask, features, batch, *, horizon):
    """`[N]` sum_t log pi(a_t | s_t) of the batch's routes under the action-based model."""
    v0, phi = _goal_tables(jax.lax.stop_gradient(theta), successors, mask, features,
                           batch.unique_goals, horizon)
    phi = jax.lax.stop_gradient(phi)

    def one(states, actions, lengths, gi):
        logits = _action_logits(theta, successors, mask, features, v0[gi], phi[gi], states[:-1])
        logp = jax.nn.log_softmax(logits, axis=-1)
        lp = jnp.take_along_axis(logp, actions[:, None], axis=-1)[:, 0]
        return jnp.sum(jnp.where(jnp.arange(actions.shape[0]) < lengths, lp, 0.0))

    return jax.vmap(one)(batch.states, batch.actions, batch.lengths, batch.goal_index)


def fit_action(net: RoadNetwork, feats: RouteFeatures, trips: Trips, *, steps: int = 100,
               optimizer: str = "lbfgs", learning_rate: float = 0.2, l2: float = 1e-3,
               horizon: int | None = None, theta0=None) -> LinearCostModel:
    """Maximum-likelihood costs of the action-based model (L-BFGS or Adam, like fit_maxent)."""
    from .maxent import _minimize

    if steps < 1:
        raise ValueError(f"fit_action: steps must be >= 1, got {steps}")
    batch, T = make_batch(trips, net, feats, horizon=horizon)
    succ, mask, f = (jnp.asarray(feats.successors), jnp.asarray(feats.mask),
                     jnp.asarray(feats.features))
    theta = initial_costs(feats) if theta0 is None else np.asarray(theta0, np.float32)

    vg = jax.jit(jax.value_and_grad(  # arrays as arguments: no constant folding
        lambda x, sc, mk, ff, b: jnp.mean(action_log_probs(x, sc, mk, ff, b, horizon=T))))

    def value_and_grad(th):
        return vg(th, succ, mask, f, batch)

    theta, vals, _ = _minimize(value_and_grad, theta, optimizer=optimizer, steps=steps,
                               learning_rate=learning_rate, l2=l2)
    return LinearCostModel(theta, vals)  # mean train log-probability per evaluation


@functools.partial(jax.jit, static_argnames=("horizon",))
def _action_best_paths(theta, successors, mask, features, origins, goals, *, horizon):
    s = successors.shape[0]
    cost = jnp.einsum("sak,k->sa", features, theta)

    def one(o, g):
        v, phi = cost_to_go(successors, mask, cost, g, horizon=horizon, features=features)
        logits = _action_logits(theta, successors, mask, features, v[0], phi, jnp.arange(s))
        nll = jnp.where(mask, -jax.nn.log_softmax(logits, axis=-1), 0.0)
        nll = jnp.minimum(nll, BIG)
        w = cost_to_go(successors, mask, nll, g, horizon=horizon)
        return decode(successors, mask, nll, w, o, g)

    return jax.lax.map(lambda x: one(*x), (origins, goals))


def action_best_routes(theta, feats: RouteFeatures, origins, goals, *, horizon: int):
    """Most likely route of the action-based model: max prod_t pi(a_t | s_t) per trip."""
    paths = np.asarray(_action_best_paths(
        jnp.asarray(theta, jnp.float32), jnp.asarray(feats.successors),
        jnp.asarray(feats.mask), jnp.asarray(feats.features), jnp.asarray(origins, jnp.int32),
        jnp.asarray(goals, jnp.int32), horizon=horizon))
    return tuple(_trim(p, int(g)) for p, g in zip(paths, goals))


def action_route_log_probs(theta, feats: RouteFeatures, net: RoadNetwork, trips: Trips, *,
                           horizon: int | None = None) -> np.ndarray:
    """`[N]` log-probability of ``trips`` under the action-based model."""
    batch, T = make_batch(trips, net, feats, horizon=horizon)
    return np.asarray(action_log_probs(
        jnp.asarray(theta, jnp.float32), jnp.asarray(feats.successors), jnp.asarray(feats.mask),
        jnp.asarray(feats.features), batch, horizon=T))
