"""State-action features of a road network (Ziebart et al. 2008: road type, speed, lanes, turns).

The feature of action ``a`` of segment ``s`` describes the move ``s -> s'`` (``s' = succ[s, a]``):
the segment entered (its travel time, and its length split by road class, speed class and lane
count) and the junction crossed (left / right / U-turn relative to straight, traffic light).
Masked actions have all-zero features.

Columns (those absent from a network are dropped; speed and lane groups drop their first
present class as the reference, because each group sums to the segment length):

- ``time`` [min], travel time of ``s'`` at the speed limit;
- ``road:<class>`` [km], ``speed:<bin>`` [km], ``lanes:<n>`` [km];
- ``turn:left``, ``turn:right``, ``turn:U-turn`` [count], ``signal`` [count].

Learned weights become seconds with :func:`costs_in_seconds` (cost per unit / cost per second),
their standard errors with :func:`seconds_standard_errors` (the delta method on the ratio).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from .network import LEFT, RIGHT, UTURN, RoadNetwork

__all__ = ["RouteFeatures", "costs_in_seconds", "route_features", "route_mdp", "seconds_standard_errors"]

SPEED_BINS_KMH = (30.0, 50.0, 70.0)
SPEED_NAMES = ("speed:<=30", "speed:31-50", "speed:51-70", "speed:>70")
LANE_NAMES = ("lanes:1", "lanes:2", "lanes:3+")


@dataclasses.dataclass(frozen=True)
class RouteFeatures:
    """Padded action table and state-action features of a network.

    Attributes:
      successors: `[S, A]` int32 successor segment (``s`` itself where masked).
      mask: `[S, A]` bool.  edge: `[S, A]` int transition index (-1 where masked).
      features: `[S, A, K]` float32.  names: `[K]` column names.  units: `[K]` unit strings.
    """

    successors: np.ndarray
    mask: np.ndarray
    edge: np.ndarray
    features: np.ndarray
    names: tuple
    units: tuple

    @property
    def num_features(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"unknown feature {name!r}; have {self.names}") from None

    def weights(self, costs: dict, *, default: float = 0.0) -> np.ndarray:
        """`[K]` weight vector from ``{name: value}`` (names absent from the network ignored)."""
        unknown = set(costs) - set(self.names) - _ALL_NAMES
        if unknown:
            raise ValueError(f"unknown feature names {sorted(unknown)}")
        return np.array([costs.get(n, default) for n in self.names], np.float64)

    def identical_columns(self) -> list:
        """Groups (tuples of names) of feature columns equal on every allowed move.

        The costs of such columns are not identifiable: only their sum is, so a reported
        per-feature cost splits that sum arbitrarily (see :func:`costs_in_seconds`).
        """
        cols = self.features[self.mask].T  # [K, E]
        _, first, inverse = np.unique(cols, axis=0, return_index=True, return_inverse=True)
        inverse = np.asarray(inverse).ravel()
        groups = []
        for g in np.argsort(first):
            members = np.flatnonzero(inverse == g)
            if members.size > 1:
                groups.append(tuple(self.names[k] for k in members))
        return groups

    def edge_features(self) -> np.ndarray:
        """`[E, K]` features in transition order (for ``SparseMDP.from_edges``)."""
        e = self.edge[self.mask]
        out = np.zeros((int(self.edge.max(initial=-1)) + 1, self.num_features), np.float32)
        out[e] = self.features[self.mask]
        return out


def _column_blocks(net: RoadNetwork):
    s_len_km = net.length / 1000.0
    blocks = [("time", "min", net.travel_time / 60.0)]
    for c, cname in enumerate(net.road_classes):
        col = np.where(net.road_class == c, s_len_km, 0.0)
        if col.any():
            blocks.append((f"road:{cname}", "km", col))
    kmh = np.round(net.speed * 3.6, 1)
    speed_bin = np.digitize(kmh, SPEED_BINS_KMH, right=True)
    present = [b for b in range(len(SPEED_NAMES)) if (speed_bin == b).any()]
    for b in present[1:]:
        blocks.append((SPEED_NAMES[b], "km", np.where(speed_bin == b, s_len_km, 0.0)))
    lane_bin = np.clip(net.lanes, 1, 3) - 1
    present = [b for b in range(3) if (lane_bin == b).any()]
    for b in present[1:]:
        blocks.append((LANE_NAMES[b], "km", np.where(lane_bin == b, s_len_km, 0.0)))
    return blocks


_ALL_NAMES = {
    "time",
    *(f"road:{c}" for c in ("motorway", "primary", "secondary", "tertiary", "local", "service")),
    *SPEED_NAMES,
    *LANE_NAMES,
    "turn:left",
    "turn:right",
    "turn:U-turn",
    "signal",
}


def route_features(net: RoadNetwork) -> RouteFeatures:
    """Build the padded action table and `[S, A, K]` features of ``net`` (see module doc)."""
    net.validate()
    succ, mask, edge = net.successors()
    seg_blocks = _column_blocks(net)
    e_safe = np.maximum(edge, 0)
    cols, names, units = [], [], []
    for name, unit, per_segment in seg_blocks:
        cols.append(per_segment[succ])
        names.append(name)
        units.append(unit)
    for t, name in ((LEFT, "turn:left"), (RIGHT, "turn:right"), (UTURN, "turn:U-turn")):
        col = (net.turn == t).astype(float)
        if col.any():
            cols.append(col[e_safe])
            names.append(name)
            units.append("count")
    if net.signal.any():
        cols.append(net.signal.astype(float)[e_safe])
        names.append("signal")
        units.append("count")
    feats = np.stack(cols, axis=-1) * mask[..., None]
    return RouteFeatures(
        successors=succ, mask=mask, edge=edge, features=feats.astype(np.float32), names=tuple(names), units=tuple(units)
    )


def route_mdp(feats: RouteFeatures, *, dtype=None):
    """The network as a deterministic :class:`maxent_jax.SparseMDP` (B = 1, features `[S, A, K]`).

    No terminal states: each trip names its destination as its goal (``Demonstrations(goals=)``,
    ``goal=`` of the core's planners). ``dtype``: float dtype (default: the library's float32,
    or float64 with ``jax_enable_x64``).
    """
    import jax.numpy as jnp

    from maxent_jax import SparseMDP

    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    s = feats.successors.shape[0]
    return SparseMDP(
        successors=jnp.asarray(feats.successors[..., None]),
        probabilities=jnp.ones(feats.successors.shape + (1,), dtype),
        initial=jnp.full((s,), 1.0 / s, dtype),
        action_mask=jnp.asarray(feats.mask),
        features=jnp.asarray(feats.features, dtype),
        terminal=jnp.zeros((s,), bool),
    )


def costs_in_seconds(weights, feats: RouteFeatures) -> dict:
    """Learned cost weights as seconds: ``{name: (seconds, per-unit)}``.

    ``weights`` are costs (reward = -weights . f). Dividing by the cost of one second of travel
    time (``weights[time] / 60``) gives each feature's cost in seconds per its unit
    (per km for the length features, per occurrence for turns and traffic lights). Warns
    (UserWarning) for each group of feature columns that are identical on this network: their
    costs are not identifiable, only their sum is.
    """
    w = np.asarray(weights, np.float64)
    if w.shape != (feats.num_features,):
        raise ValueError(
            f"costs_in_seconds: weights have shape {w.shape}, expected "
            f"({feats.num_features},) for features {feats.names}"
        )
    for group in feats.identical_columns():
        warnings.warn(
            f"costs_in_seconds: features {', '.join(group)} are identical on every move "
            f"of this network; only the sum of their costs is determined, the split "
            f"between them is arbitrary",
            UserWarning,
            stacklevel=2,
        )
    per_second = w[feats.index("time")] / 60.0
    if not per_second > 0:
        raise ValueError(
            f"costs_in_seconds: the time weight is {w[feats.index('time')]:.4g}; "
            "it must be positive to express costs in seconds"
        )
    out = {}
    for k, (name, unit) in enumerate(zip(feats.names, feats.units)):
        if name == "time":
            continue
        out[name] = (float(w[k] / per_second), "s/km" if unit == "km" else "s")
    return out


def seconds_standard_errors(weights, covariance, feats: RouteFeatures) -> dict:
    """Standard errors of :func:`costs_in_seconds`: ``{name: s.e. in its seconds per unit}``.

    ``covariance`` `[K, K]`: the covariance of ``weights`` (e.g.
    :func:`maxent_jax.routing.maxent.maxent_covariance`). Each cost in seconds is the ratio
    ``c_k = 60 · w_k / w_time``, so its uncertainty comes from both weights: by the delta method
    ``Var c_k = g_k^T Σ g_k`` with ``g_k = ∂c_k/∂w`` (``60 / w_time`` on ``w_k``,
    ``-60 · w_k / w_time²`` on ``w_time``).
    """
    w = np.asarray(weights, np.float64)
    cov = np.asarray(covariance, np.float64)
    K = feats.num_features
    if w.shape != (K,) or cov.shape != (K, K):
        raise ValueError(
            f"seconds_standard_errors: weights {w.shape} and covariance {cov.shape} "
            f"must be ({K},) and ({K}, {K}) for features {feats.names}"
        )
    t = feats.index("time")
    if not w[t] > 0:
        raise ValueError(
            f"seconds_standard_errors: the time weight is {w[t]:.4g}; it must be positive to express costs in seconds"
        )
    out = {}
    for k, name in enumerate(feats.names):
        if k == t:
            continue
        g = np.zeros(K)
        g[k] = 60.0 / w[t]
        g[t] = -60.0 * w[k] / w[t] ** 2
        out[name] = float(np.sqrt(max(g @ cov @ g, 0.0)))
    return out
