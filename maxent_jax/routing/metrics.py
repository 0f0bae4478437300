"""Route-prediction metrics of Ziebart et al. 2008 (on held-out trips).

- ``route_match``: the fraction of the demonstrated route's distance (segments after the origin,
  weighted by length) that the predicted route also uses;
- ``fraction_above``: the share of trips whose match exceeds 90%;
- mean log-probability of the demonstrated routes (for models that give one).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .network import RoadNetwork

__all__ = ["route_match", "route_matches", "summarize"]


def route_match(demonstrated: np.ndarray, predicted: np.ndarray, length: np.ndarray) -> float:
    """Share of the demonstrated distance (after the origin) also on the predicted route."""
    demo = np.asarray(demonstrated)[1:]
    if demo.size == 0:
        raise ValueError("route_match: the demonstrated route has no segment after its origin")
    shared = np.isin(demo, np.asarray(predicted)[1:])
    return float(length[demo[shared]].sum() / length[demo].sum())


def route_matches(demonstrated: Sequence[np.ndarray], predicted: Sequence[np.ndarray], net: RoadNetwork) -> np.ndarray:
    """`[N]` route_match of each trip."""
    if len(demonstrated) != len(predicted):
        raise ValueError(
            f"route_matches: {len(demonstrated)} demonstrated routes but {len(predicted)} predicted routes"
        )
    return np.array([route_match(d, p, net.length) for d, p in zip(demonstrated, predicted)])


def summarize(matches: np.ndarray, log_probs: np.ndarray | None = None, *, threshold: float = 0.9) -> dict:
    """``{"match": %, "above90": %, "log_prob": mean or None}`` (percentages 0..100)."""
    matches = np.asarray(matches, float)
    return {
        "match": 100.0 * float(matches.mean()),
        "above90": 100.0 * float((matches > threshold).mean()),
        "log_prob": None if log_probs is None else float(np.mean(log_probs)),
    }
