"""Destination prediction from a partial route (Ziebart et al. 2008, Figure 4).

For candidate destinations ``g`` with prior ``P(g)``, a prefix ``s_0 .. s_m`` of a trip started at
time 0 has, under the goal-conditioned MaxEnt model,

    P(prefix | g) = exp(R(prefix)) Z_m(s_m; g) / Z_0(s_0; g),

so ``P(g | prefix) ∝ P(g) Z_m(s_m; g) / Z_0(s_0; g)`` (``R(prefix)`` does not depend on ``g``),
from the partition functions of one backward pass per candidate. A prefix that passes through
``g`` before its last segment is impossible for ``g`` (the goal is absorbing).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax import soft_value_iteration
from maxent_jax._validation import IMPOSSIBLE

from .drivers import Trips, validate_trips
from .features import RouteFeatures, route_mdp
from .maxent import choose_horizon, costs_to_reward
from .network import RoadNetwork

__all__ = ["candidate_log_partitions", "destination_accuracy", "destination_posterior"]


@functools.partial(jax.jit, static_argnames=("horizon",))
def _log_partitions(theta, mdp, candidates, *, horizon):
    reward = costs_to_reward(theta, mdp.features)

    def one(goal):  # one candidate at a time: only log Z is kept, not the [T, S, A] policy
        return soft_value_iteration(mdp, reward, horizon=horizon, method="ziebart2008", boundary="goal", goal=goal).v

    return jnp.moveaxis(jax.lax.map(one, candidates), 0, -1)


def candidate_log_partitions(theta, feats: RouteFeatures, candidates, *, horizon: int):
    """`[T + 1, S, M]` log Z_t(s; g) for each candidate destination ``g``.

    The core's :func:`maxent_jax.soft_value_iteration` (``method="ziebart2008"``,
    ``boundary="goal"``, ``goal=g``), one backward pass per candidate.
    """
    mdp = route_mdp(feats)
    return np.asarray(
        _log_partitions(
            jnp.asarray(theta, mdp.features.dtype), mdp, jnp.asarray(candidates, jnp.int32), horizon=int(horizon)
        )
    )


def destination_posterior(logz: np.ndarray, candidates, prior, prefix) -> np.ndarray:
    """`[M]` P(g | prefix) from :func:`candidate_log_partitions` (prefix: segments s_0..s_m)."""
    candidates = np.asarray(candidates)
    prior = np.asarray(prior, np.float64)
    prefix = np.asarray(prefix)
    m = prefix.size - 1
    if m < 0:
        raise ValueError("destination_posterior: the prefix is empty")
    if m >= logz.shape[0]:
        raise ValueError(f"destination_posterior: prefix of {m} moves exceeds the horizon {logz.shape[0] - 1}")
    log_post = (
        np.log(np.maximum(prior, 1e-300))
        + logz[m, prefix[-1]].astype(np.float64)
        - logz[0, prefix[0]].astype(np.float64)
    )
    passed = np.isin(candidates, prefix[:-1])
    impossible = passed | (logz[m, prefix[-1]] <= IMPOSSIBLE) | (prior <= 0)
    log_post = np.where(impossible, -np.inf, log_post)
    if np.isneginf(log_post).all():
        return np.full(candidates.size, 1.0 / candidates.size)
    log_post -= log_post.max()
    post = np.exp(log_post)
    return post / post.sum()


def destination_accuracy(
    theta,
    net: RoadNetwork,
    feats: RouteFeatures,
    trips: Trips,
    candidates,
    prior,
    *,
    fractions=(0.0, 0.2, 0.4, 0.6, 0.8, 0.9),
    horizon: int | None = None,
) -> dict:
    """Top-1 accuracy of the MaxEnt posterior and of the prior alone vs fraction observed.

    Every trip's destination must be one of ``candidates``. Returns ``{"fractions",
    "maxent", "prior", "mean_true_probability"}`` (accuracies in 0..1).
    """
    validate_trips(trips, net, feats)
    candidates = np.asarray(candidates)
    where = {int(c): i for i, c in enumerate(candidates)}
    missing = [k for k, g in enumerate(trips.destinations) if int(g) not in where]
    if missing:
        raise ValueError(
            f"destination_accuracy: trip {missing[0]} ends at segment "
            f"{net.segment_ids[trips.destinations[missing[0]]]!s}, not a candidate"
        )
    T = choose_horizon(trips) if horizon is None else horizon
    logz = candidate_log_partitions(theta, feats, candidates, horizon=T)
    prior = np.asarray(prior, np.float64)
    acc, acc_prior, p_true = [], [], []
    for frac in fractions:
        hits, probs = [], []
        for r, g in zip(trips.routes, trips.destinations):
            m = int(np.floor(frac * (r.size - 1)))
            post = destination_posterior(logz, candidates, prior, r[: m + 1])
            hits.append(int(np.argmax(post)) == where[int(g)])
            probs.append(post[where[int(g)]])
        acc.append(float(np.mean(hits)))
        p_true.append(float(np.mean(probs)))
        acc_prior.append(float(np.mean(np.argmax(prior) == np.array([where[int(g)] for g in trips.destinations]))))
    return {
        "fractions": list(map(float, fractions)),
        "maxent": acc,
        "prior": acc_prior,
        "mean_true_probability": p_true,
    }
