"""Trips (segment lists), their validation and file format, and simulated drivers.

No real GPS traces ship with any package here, so trips come from simulated drivers: each
driver has a hidden cost per feature (the population's true cost times a per-driver log-normal
noise) and a sub-optimality level; a trip picks an origin and a destination segment and the
driver chooses a route by one of two models:

- ``model="boltzmann"`` (default): a route is drawn with probability ∝ exp(-cost / temperature)
  among the routes of at most ``T`` moves (``temperature`` in seconds per driver): the driver is
  noisy at the level of whole routes, the behaviour the seed's MaxEnt principle assumes;
- ``model="perturbed"``: the cheapest route under the driver's costs perturbed per transition by
  a log-normal factor ``exp(sigma * xi - sigma^2 / 2)`` (a random-utility driver who misjudges
  single moves).

Real data drops in through :func:`load_trips`: one trip per line, segment ids separated by
spaces (or commas), optionally preceded by ``driver=<id>``; ``#`` starts a comment.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Literal, Sequence

import numpy as np
from scipy.sparse import csgraph

from .features import RouteFeatures, route_mdp
from .network import RoadNetwork

__all__ = [
    "TRUE_COSTS_SECONDS",
    "Drivers",
    "MatchedTrips",
    "Trips",
    "load_trips",
    "make_trips",
    "popular_destinations",
    "save_trips",
    "simulate_drivers",
    "simulate_trips",
    "trips_from_matched",
    "validate_trips",
]

#: The simulated population's hidden costs, in seconds per feature unit (time: per minute).
TRUE_COSTS_SECONDS = {
    "time": 60.0,
    "road:motorway": 0.0,
    "road:primary": 0.0,
    "road:secondary": 6.0,
    "road:tertiary": 15.0,
    "road:local": 40.0,
    "road:service": 120.0,
    "turn:left": 12.0,
    "turn:right": 4.0,
    "turn:U-turn": 45.0,
    "signal": 10.0,
}


@dataclasses.dataclass(frozen=True)
class Trips:
    """Routes as segment-index sequences (each of length >= 2: origin ... destination).

    Attributes: routes: tuple of `[L_i + 1]` int arrays; driver: `[N]` int (-1 unknown).
    """

    routes: tuple
    driver: np.ndarray

    def __len__(self) -> int:
        return len(self.routes)

    @property
    def origins(self) -> np.ndarray:
        return np.array([r[0] for r in self.routes], np.int64)

    @property
    def destinations(self) -> np.ndarray:
        return np.array([r[-1] for r in self.routes], np.int64)

    @property
    def num_steps(self) -> np.ndarray:
        """`[N]` number of moves (segments after the origin)."""
        return np.array([len(r) - 1 for r in self.routes], np.int64)

    def subset(self, index) -> "Trips":
        index = np.asarray(index)
        if index.dtype == bool:
            index = np.flatnonzero(index)
        return Trips(tuple(self.routes[i] for i in index), self.driver[index])

    def split(self, test_fraction: float, *, seed: int = 0) -> tuple["Trips", "Trips"]:
        """Random train / held-out split."""
        perm = np.random.default_rng(seed).permutation(len(self))
        n_test = int(round(test_fraction * len(self)))
        return self.subset(np.sort(perm[n_test:])), self.subset(np.sort(perm[:n_test]))


def make_trips(routes: Sequence[Sequence[int]], driver=None) -> Trips:
    routes = tuple(np.asarray(r, np.int64) for r in routes)
    driver = np.full(len(routes), -1, np.int64) if driver is None else np.asarray(driver)
    return Trips(routes, driver.astype(np.int64))


def _check_shape(i: int, r: np.ndarray, net: RoadNetwork) -> None:
    """Trip ``i`` has >= 2 segments, all in the network."""
    s = net.num_segments
    if r.ndim != 1 or r.size < 2:
        raise ValueError(f"trip {i}: a route needs an origin and at least one more segment, got {r.size} segment(s)")
    bad = np.flatnonzero((r < 0) | (r >= s))
    if bad.size:
        raise ValueError(
            f"trip {i}: step {int(bad[0])} names segment index {int(r[bad[0]])}, not in the network ({s} segments)"
        )


def _check_arrival(i: int, r: np.ndarray, net: RoadNetwork) -> None:
    """Trip ``i`` reaches its destination (last segment) only at its end."""
    early = np.flatnonzero(r[:-1] == r[-1])
    if early.size:
        t = int(early[0])
        raise ValueError(
            f"trip {i}: the route reaches its destination {net.segment_ids[r[-1]]!s} at step {t}"
            f" and goes on for {r.size - 1 - t} more move(s); the destination is absorbing, so "
            f"such a route has no probability under the model. Cut it at the first arrival "
            f"(routes[{i}][:{t + 1}]) or clean map-matched traces with trips_from_matched"
        )


def validate_trips(trips: Trips, net: RoadNetwork, feats: RouteFeatures) -> Trips:
    """Every route must have >= 2 segments, known indices, connected consecutive segments, and
    reach its destination (its last segment) only at its end.

    The last rule is there because each trip's destination is an absorbing goal: a route that
    passes its destination and comes back has probability 0, and counting it anyway gave
    log-probabilities above 0 and costs running off to -inf in fitting. Such a route is
    rejected, not cut silently; :func:`trips_from_matched` cuts it and says so.
    Raises ValueError naming the trip, the step and the segments.
    """
    for i, r in enumerate(trips.routes):
        _check_shape(i, r, net)
        ok = (feats.successors[r[:-1]] == r[1:, None]) & feats.mask[r[:-1]]
        bad = np.flatnonzero(~ok.any(axis=1))
        if bad.size:
            t = int(bad[0])
            raise ValueError(
                f"trip {i}: segments {net.segment_ids[r[t]]!s} -> {net.segment_ids[r[t + 1]]!s}"
                f" (step {t}) are not connected in {net.name}"
            )
        _check_arrival(i, r, net)
    return trips


def route_actions(route: np.ndarray, feats: RouteFeatures) -> np.ndarray:
    """`[L]` action indices of a (validated) route."""
    hit = (feats.successors[route[:-1]] == route[1:, None]) & feats.mask[route[:-1]]
    return np.argmax(hit, axis=1).astype(np.int64)


def check_reachable(net: RoadNetwork, origins, destinations) -> None:
    """Raise ValueError naming the trip and the segment when a destination is unreachable."""
    origins, destinations = np.atleast_1d(origins), np.atleast_1d(destinations)
    adj = net.adjacency()
    for i in np.unique(origins):
        which = np.flatnonzero(origins == i)
        dist = csgraph.breadth_first_order(adj, int(i), directed=True, return_predecessors=False)
        reach = np.zeros(net.num_segments, bool)
        reach[dist] = True
        for k in which:
            if not reach[destinations[k]]:
                raise ValueError(
                    f"trip {int(k)}: destination segment {net.segment_ids[destinations[k]]!s} "
                    f"is unreachable from origin segment {net.segment_ids[i]!s}"
                )


def _transition_costs(feats: RouteFeatures, weights: np.ndarray) -> np.ndarray:
    """`[E]` cost of each transition for a cost-weight vector (features in edge order)."""
    return feats.edge_features().astype(np.float64) @ np.asarray(weights, np.float64)


def shortest_routes(net: RoadNetwork, edge_costs: np.ndarray, origins, destinations):
    """Cheapest route for each (origin, destination) on the line graph (Dijkstra, costs > 0).

    ``edge_costs``: `[E]` shared, or `[N, E]` one per trip. Returns a tuple of segment arrays.
    """
    origins, destinations = np.atleast_1d(origins), np.atleast_1d(destinations)
    edge_costs = np.asarray(edge_costs, np.float64)
    if (edge_costs <= 0).any() or not np.isfinite(edge_costs).all():
        raise ValueError("shortest_routes: transition costs must be positive and finite")
    check_reachable(net, origins, destinations)
    routes = []
    shared = edge_costs.ndim == 1
    adj = net.adjacency(edge_costs) if shared else None
    for k, (o, g) in enumerate(zip(origins, destinations)):
        a = adj if shared else net.adjacency(edge_costs[k])
        _, pred = csgraph.dijkstra(a, directed=True, indices=int(o), return_predecessors=True)
        path = [int(g)]
        while path[-1] != o:
            path.append(int(pred[path[-1]]))
        routes.append(np.array(path[::-1], np.int64))
    return tuple(routes)


@dataclasses.dataclass(frozen=True)
class Drivers:
    """A population: `[D, K]` cost weights (seconds per feature unit), `[D]` Boltzmann
    temperature (seconds) and `[D]` per-move log-normal noise sigma."""

    weights: np.ndarray
    temperature: np.ndarray
    sigma: np.ndarray


def simulate_drivers(
    feats: RouteFeatures,
    true_costs: dict | None = None,
    *,
    num_drivers: int = 20,
    weight_noise: float = 0.3,
    temperature: tuple = (10.0, 30.0),
    sigma: tuple = (0.2, 0.6),
    seed: int = 0,
) -> Drivers:
    """Drivers whose costs are ``true * exp(weight_noise * eps)`` per feature (eps ~ N(0, 1)),
    with temperature and sigma uniform in the given (lo, hi) ranges."""
    if num_drivers < 1:
        raise ValueError(f"simulate_drivers: num_drivers must be >= 1, got {num_drivers}")
    for name, (lo, hi) in (("temperature", temperature), ("sigma", sigma)):
        if not 0 <= lo <= hi:
            raise ValueError(f"simulate_drivers: {name} must be (lo, hi) with 0 <= lo <= hi")
    if temperature[0] <= 0:
        raise ValueError("simulate_drivers: temperatures must be positive")
    rng = np.random.default_rng(seed)
    base = feats.weights(TRUE_COSTS_SECONDS if true_costs is None else true_costs)
    w = base[None] * np.exp(weight_noise * rng.standard_normal((num_drivers, base.size)))
    return Drivers(
        weights=w, temperature=rng.uniform(*temperature, num_drivers), sigma=rng.uniform(*sigma, num_drivers)
    )


def _sample_boltzmann_routes(feats: RouteFeatures, rewards, origins, goals, horizon, seed):
    """Sample one route per trip from P(route) ∝ exp(sum of rewards), routes of <= T moves.

    The policy is the core's goal-conditioned MaxEnt policy
    (:func:`maxent_jax.soft_value_iteration`, ``method="ziebart2008"``, ``boundary="goal"``,
    ``goal=`` the trip's destination); for deterministic moves sampling it step by step draws
    whole routes with probability ∝ exp(reward). Returns (paths `[T + 1]` each, log Z_0(origin)).
    """
    import jax
    import jax.numpy as jnp

    from maxent_jax import soft_value_iteration

    mdp = route_mdp(feats)
    succ = mdp.successors[..., 0]

    @jax.jit
    def one(args):
        reward_sa, o, g, key = args
        sv = soft_value_iteration(mdp, reward_sa, horizon=horizon, method="ziebart2008", boundary="goal", goal=g)

        def step(carry, log_pi):
            s, k = carry
            k, sub = jax.random.split(k)
            nxt = succ[s, jax.random.categorical(sub, log_pi[s])]
            nxt = jnp.where(s == g, s, nxt)
            return (nxt, k), nxt

        _, path = jax.lax.scan(step, (o, key), sv.log_policy)
        return jnp.concatenate([o[None], path]), sv.v[0, o]

    keys = jax.random.split(jax.random.PRNGKey(seed), len(origins))
    paths, lz = [], []
    for r, o, g, k in zip(rewards, origins, goals, keys):
        p, z = one((jnp.asarray(r, jnp.float32), jnp.int32(o), jnp.int32(g), k))
        paths.append(np.asarray(p))
        lz.append(float(z))
    return paths, np.array(lz)


def simulate_trips(
    net: RoadNetwork,
    feats: RouteFeatures,
    drivers: Drivers,
    *,
    num_trips: int,
    min_steps: int = 4,
    max_steps: int | None = None,
    destinations=None,
    destination_prior=None,
    model: Literal["boltzmann", "perturbed"] = "boltzmann",
    horizon_factor: float = 2.0,
    seed: int = 0,
    max_tries: int = 50,
) -> Trips:
    """Sample origin-destination trips and each driver's (noisy) cheapest route.

    Origins are uniform over segments; destinations are uniform over segments, or drawn from
    ``destinations`` (segment indices, e.g. :func:`popular_destinations`) with probabilities
    ``destination_prior``. A trip is resampled while its route has fewer than ``min_steps`` or
    more than ``max_steps`` moves (judged on the driver's cheapest route), or while its
    destination is unreachable from its origin. With
    ``model="boltzmann"`` routes are sampled among those of at most ``horizon_factor`` times the
    longest cheapest route's moves (plus 10).
    """
    if model not in ("boltzmann", "perturbed"):
        raise ValueError(f"simulate_trips: model must be 'boltzmann' or 'perturbed', got {model!r}")
    if num_trips < 1:
        raise ValueError(f"simulate_trips: num_trips must be >= 1, got {num_trips}")
    rng = np.random.default_rng(seed)
    if destinations is not None:
        destinations = np.asarray(destinations, np.int64)
        bad = np.flatnonzero((destinations < 0) | (destinations >= net.num_segments))
        if bad.size:
            raise ValueError(
                f"simulate_trips: destination {int(bad[0])} is segment index "
                f"{int(destinations[bad[0]])}, not in {net.name}"
            )
        prior = (
            np.full(destinations.size, 1.0 / destinations.size)
            if destination_prior is None
            else np.asarray(destination_prior, float)
        )
        if prior.shape != destinations.shape or (prior < 0).any() or prior.sum() <= 0:
            raise ValueError("simulate_trips: destination_prior must be non-negative, one entry per destination")
        prior = prior / prior.sum()
    f_edge = feats.edge_features().astype(np.float64)
    routes, who = [], []
    for i in range(num_trips):
        for _ in range(max_tries):
            d = int(rng.integers(drivers.weights.shape[0]))
            if destinations is None:
                o, g = rng.choice(net.num_segments, 2, replace=False)
            else:
                g = int(destinations[rng.choice(destinations.size, p=prior)])
                o = int(rng.integers(net.num_segments))
                if o == g:
                    continue
            cost = np.maximum(f_edge @ drivers.weights[d], 1e-3)
            if model == "perturbed":
                sig = drivers.sigma[d]
                cost = cost * np.exp(sig * rng.standard_normal(f_edge.shape[0]) - 0.5 * sig**2)
            try:
                route = shortest_routes(net, cost, [o], [g])[0]
            except ValueError:  # destination unreachable from this origin: draw again
                continue
            n = route.size - 1
            if n >= min_steps and (max_steps is None or n <= max_steps):
                break
        else:
            raise ValueError(
                f"simulate_trips: trip {i}: no route with {min_steps}..{max_steps} moves after {max_tries} tries"
            )
        routes.append(route)
        who.append(d)
    if model == "boltzmann":
        horizon = int(np.ceil(horizon_factor * max(r.size - 1 for r in routes))) + 10
        rewards = [
            -np.maximum(np.einsum("sak,k->sa", feats.features, drivers.weights[d]), 1e-3) / drivers.temperature[d]
            for d in who
        ]
        origins = [int(r[0]) for r in routes]
        goals = [int(r[-1]) for r in routes]
        paths, _ = _sample_boltzmann_routes(feats, rewards, origins, goals, horizon, int(rng.integers(2**31)))
        routes = []
        for p, g in zip(paths, goals):
            hit = np.flatnonzero(p == g)
            routes.append(p[: hit[0] + 1].astype(np.int64))
    return Trips(tuple(routes), np.array(who, np.int64))


def popular_destinations(
    net: RoadNetwork, num: int, *, seed: int = 0, concentration: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """``num`` distinct destination segments and a Dirichlet(``concentration``) prior on them."""
    if not 1 <= num <= net.num_segments:
        raise ValueError(f"popular_destinations: num must be in 1..{net.num_segments}, got {num}")
    rng = np.random.default_rng(seed)
    dest = np.sort(rng.choice(net.num_segments, num, replace=False))
    return dest, rng.dirichlet(np.full(num, concentration))


# ---------------------------------------------------------------------- files
def save_trips(path: str, trips: Trips, net: RoadNetwork) -> None:
    """Write trips as segment-id lines (the format :func:`load_trips` reads)."""
    with open(path, "w") as fh:
        fh.write(f"# trips on {net.name}: one route per line, segment ids\n")
        for r, d in zip(trips.routes, trips.driver):
            prefix = f"driver={int(d)} " if d >= 0 else ""
            fh.write(prefix + " ".join(str(net.segment_ids[s]) for s in r) + "\n")


def load_trips(path: str, net: RoadNetwork, feats: RouteFeatures | None = None) -> Trips:
    """Read a trips file (see module doc) and check it with :func:`validate_trips` (the
    connectivity check only when ``feats`` is given)."""
    if not os.path.exists(path):
        raise ValueError(f"load_trips: no file {path!r}")
    routes, who = [], []
    with open(path) as fh:
        for lineno, line in enumerate(fh, 1):
            line = line.split("#", 1)[0].replace(",", " ").split()
            if not line:
                continue
            d = -1
            if line[0].startswith("driver="):
                d = int(line[0][len("driver=") :])
                line = line[1:]
            try:
                routes.append(np.array([net.index_of(x) for x in line], np.int64))
            except ValueError as exc:
                raise ValueError(f"{path}:{lineno}: trip {len(routes)}: {exc}") from None
            who.append(d)
    trips = Trips(tuple(routes), np.array(who, np.int64))
    if feats is not None:
        validate_trips(trips, net, feats)
    else:
        for i, r in enumerate(trips.routes):
            _check_shape(i, r, net)
            _check_arrival(i, r, net)
    return trips


# ---------------------------------------------------------------------- map-matched traces
@dataclasses.dataclass(frozen=True)
class MatchedTrips:
    """Trips cleaned from map-matched segment sequences (:func:`trips_from_matched`).

    Attributes: trips: the valid trips; source: `[N]` index of the input sequence each trip
    came from; report: one line per input sequence saying what was changed ("unchanged" when
    nothing was); changed: `[num_sequences]` bool.
    """

    trips: Trips
    source: np.ndarray
    report: tuple
    changed: np.ndarray

    def __str__(self) -> str:
        return "\n".join(self.report)


def _clean_one(seq: np.ndarray, net: RoadNetwork, feats: RouteFeatures, min_moves: int):
    """Pieces of one sequence and the notes saying what changed."""
    notes = []
    keep = np.concatenate([[True], seq[1:] != seq[:-1]]) if seq.size else np.zeros(0, bool)
    if (~keep).any():
        notes.append(f"dropped {int((~keep).sum())} consecutive duplicate(s)")
    seq = seq[keep]
    if seq.size >= 2:
        ok = ((feats.successors[seq[:-1]] == seq[1:, None]) & feats.mask[seq[:-1]]).any(1)
    else:
        ok = np.ones(0, bool)
    gaps = np.flatnonzero(~ok)
    if gaps.size:
        where = ", ".join(f"{net.segment_ids[seq[g]]!s} -> {net.segment_ids[seq[g + 1]]!s}" for g in gaps)
        notes.append(f"split at {gaps.size} gap(s) (not connected: {where})")
    pieces = np.split(seq, gaps + 1)
    out = []
    for k, piece in enumerate(pieces):
        label = f"piece {k}" if len(pieces) > 1 else "the route"
        early = np.flatnonzero(piece[:-1] == piece[-1]) if piece.size else piece
        if early.size:
            t = int(early[0])
            notes.append(
                f"{label}: cut at the first arrival at its destination "
                f"{net.segment_ids[piece[-1]]!s} (step {t}; dropped "
                f"{piece.size - 1 - t} later move(s))"
            )
            piece = piece[: t + 1]
        if piece.size - 1 < min_moves:
            notes.append(f"{label}: dropped ({piece.size - 1} move(s), fewer than {min_moves})")
            continue
        out.append(piece)
    return out, notes


def trips_from_matched(
    sequences: Sequence[Sequence],
    net: RoadNetwork,
    feats: RouteFeatures,
    *,
    ids: bool = True,
    min_moves: int = 1,
    driver=None,
) -> MatchedTrips:
    """Turn map-matched GPS segment sequences into valid trips, saying what was changed.

    For each sequence (segment ids of ``net``, or indices with ``ids=False``), in this order:

    1. consecutive duplicates are dropped (a matcher repeats a segment for every GPS fix on it);
    2. the sequence is split at gaps, i.e. wherever consecutive segments are not connected in
       ``net`` (lost fixes, a tunnel, a move the map forbids), and each piece becomes a trip;
    3. a piece that reaches its last segment earlier is cut at that first arrival (the
       destination is absorbing, see :func:`validate_trips`);
    4. pieces with fewer than ``min_moves`` moves are dropped.

    An unknown segment id raises ValueError naming the sequence and the position. ``driver``:
    optional `[num_sequences]` driver per sequence, copied to its pieces. Returns
    :class:`MatchedTrips`; its ``trips`` pass :func:`validate_trips`.
    """
    if min_moves < 1:
        raise ValueError(f"trips_from_matched: min_moves must be >= 1, got {min_moves}")
    sequences = list(sequences)
    drv = np.full(len(sequences), -1, np.int64) if driver is None else np.asarray(driver)
    if drv.shape != (len(sequences),):
        raise ValueError(
            f"trips_from_matched: driver needs one entry per sequence ({len(sequences)}), got shape {drv.shape}"
        )
    routes, source, who, report, changed = [], [], [], [], []
    for j, seq in enumerate(sequences):
        if ids:
            idx = []
            for pos, x in enumerate(seq):
                try:
                    idx.append(net.index_of(x))
                except ValueError as exc:
                    raise ValueError(f"trips_from_matched: sequence {j}, position {pos}: {exc}") from None
            seq = np.array(idx, np.int64)
        else:
            seq = np.asarray(seq, np.int64).ravel()
            bad = np.flatnonzero((seq < 0) | (seq >= net.num_segments))
            if bad.size:
                raise ValueError(
                    f"trips_from_matched: sequence {j}, position {int(bad[0])}: "
                    f"segment index {int(seq[bad[0]])} is not in {net.name}"
                )
        pieces, notes = _clean_one(seq, net, feats, min_moves)
        for piece in pieces:
            routes.append(piece)
            source.append(j)
            who.append(int(drv[j]))
        kept = f"{len(pieces)} trip(s)"
        report.append(f"sequence {j}: " + ("; ".join(notes) + f" -> {kept}" if notes else "unchanged"))
        changed.append(bool(notes))
    trips = Trips(tuple(routes), np.array(who, np.int64))
    validate_trips(trips, net, feats)
    return MatchedTrips(trips, np.array(source, np.int64), tuple(report), np.array(changed))
