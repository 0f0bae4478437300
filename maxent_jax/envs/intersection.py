"""The signalised intersection of Bonsu's thesis ("Simulating driving behaviour using IRL").

The thesis drove one vehicle through a CARLA intersection. This module builds the same decision
problem as a tabular MDP (CARLA itself is not needed: the thesis pins every transition down):

- every ``dt_s = 0.12`` s the vehicle either drives on (action 0, ``DRIVE``) at a constant
  ``speed_kmh = 30`` km/h, i.e. ``30 / 3.6 * 0.12 = 1.0`` m per step, or brakes (action 1,
  ``BRAKE``), which is an instant stop: the position does not change;
- the route is ``route_length_m`` long; the light's stop line is at ``light_m``; the light comes
  into view ``view_distance_m`` before the stop line. When it comes into view it is red or green
  with probability ``p_red_on_view = 0.5``; while in view it keeps its colour with probability
  ``p_stay = 0.99`` and switches with ``0.01`` per step (braking or not); once the vehicle has
  passed the stop line no light is observed;
- the destination (remaining distance 0) is absorbing (``terminal``).

State features (the thesis' two, in this order): ``"red"`` = 1 when a red light is observed,
``"distance"`` = remaining distance to the destination divided by the route length, rounded to 3
decimals. One optional extra feature, ``"red_gap"`` = (distance from the stop line / view
distance, rounded to 3 decimals) when a red light is observed and 0 otherwise, lets a linear
reward prefer braking as soon as the red light is seen (see docs/driving.md).

Everything here is plain NumPy; :meth:`Intersection.to_mdp` wraps the arrays in a
:class:`maxent_jax.TabularMDP`. ``rollout`` is an independent NumPy simulator of the same
dynamics, used for demonstrations and for the scenario metrics (red-light violations, arrival
time, stops).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import numpy as np

__all__ = [
    "ACTION_NAMES",
    "BRAKE",
    "DRIVE",
    "FEATURE_NAMES",
    "GREEN",
    "NONE",
    "PHASE_NAMES",
    "RED",
    "SCENARIO_1",
    "SCENARIO_2",
    "THESIS_FEATURES",
    "THESIS_WEIGHTS",
    "Intersection",
    "IntersectionConfig",
    "Rollouts",
    "brake_profile",
    "expert_policy",
    "greedy_policy",
    "intersection",
    "rollout",
]

DRIVE = 0
BRAKE = 1
ACTION_NAMES = ("drive", "brake")

NONE = 0
RED = 1
GREEN = 2
PHASE_NAMES = ("none", "red", "green")

FEATURE_NAMES = ("red", "distance", "red_gap")
THESIS_FEATURES = ("red", "distance")

#: The weights reported in the thesis (section 5.1) for ("red", "distance").
THESIS_WEIGHTS = (6.25, -138.11)


@dataclasses.dataclass(frozen=True)
class IntersectionConfig:
    """Geometry and dynamics of one intersection (all lengths in metres).

    Attributes:
      route_length_m: start-to-destination length of the fixed route.
      light_m: position of the stop line along the route (0 < light_m < route_length_m).
      view_distance_m: how far before the stop line the light comes into view.
      speed_kmh: speed when not braking (the thesis: 30 km/h).
      dt_s: time between decisions (the thesis: 0.12 s).
      p_stay: probability the observed light keeps its colour for one step (the thesis: 0.99).
      p_red_on_view: probability the light is red when it comes into view (the thesis: 0.5).
    """

    route_length_m: float = 100.0
    light_m: float = 60.0
    view_distance_m: float = 30.0
    speed_kmh: float = 30.0
    dt_s: float = 0.12
    p_stay: float = 0.99
    p_red_on_view: float = 0.5

    @property
    def step_m(self) -> float:
        """Distance driven in one step without braking (1.0 m for 30 km/h and 0.12 s)."""
        return self.speed_kmh / 3.6 * self.dt_s

    def validate(self) -> "IntersectionConfig":
        """Raise ``ValueError`` naming the first bad field; return ``self``."""
        for name in ("route_length_m", "light_m", "view_distance_m", "speed_kmh", "dt_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"IntersectionConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("p_stay", "p_red_on_view"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise ValueError(f"IntersectionConfig.{name} must be a probability in [0, 1], got {value!r}")
        if not self.light_m < self.route_length_m:
            raise ValueError(
                f"IntersectionConfig.light_m ({self.light_m}) must lie before the destination "
                f"(route_length_m={self.route_length_m})"
            )
        n = _num_cells(self)
        stop = _stop_cell(self)
        if stop < 0:
            raise ValueError(
                f"IntersectionConfig.light_m ({self.light_m}) must be more than one step "
                f"({self.step_m:.3f} m) after the start"
            )
        if stop + 1 >= n:
            raise ValueError(
                f"IntersectionConfig.light_m ({self.light_m}) must be at least one step before the "
                f"destination (route_length_m={self.route_length_m}, step {self.step_m:.3f} m)"
            )
        if _view_cell(self) > stop:
            raise ValueError(
                f"IntersectionConfig.view_distance_m ({self.view_distance_m}) is shorter than the gap "
                f"between the last position before the light ({stop * self.step_m:g} m) and the stop "
                f"line ({self.light_m:g} m): the light is never seen"
            )
        return self


#: Scenario 1 of the thesis (the intersection of the demonstrations). The thesis gives no
#: geometry; a 100 m route makes the distance feature drop by 0.010 per step, the value the
#: thesis reports (0.009 - 0.011).
SCENARIO_1 = IntersectionConfig(route_length_m=100.0, light_m=60.0, view_distance_m=30.0)

#: Scenario 2 (an intersection never seen in the demonstrations): another route length and
#: light position (the distance feature drops by 0.011 per step) and a shorter view distance.
SCENARIO_2 = IntersectionConfig(route_length_m=90.0, light_m=62.0, view_distance_m=20.0)


def _num_cells(config: IntersectionConfig) -> int:
    # Cells 0..n; cell n is the destination.
    return int(math.ceil(config.route_length_m / config.step_m - 1e-9))


def _view_cell(config: IntersectionConfig) -> int:
    # First cell from which the light is seen: light_m - x <= view_distance_m.
    return max(0, int(math.ceil((config.light_m - config.view_distance_m) / config.step_m - 1e-9)))


def _stop_cell(config: IntersectionConfig) -> int:
    # The last cell strictly before the stop line: x_stop < light_m <= x_stop + step.
    return int(math.ceil(config.light_m / config.step_m - 1e-9)) - 1


class Intersection(NamedTuple):
    """A built intersection MDP (NumPy arrays; ``S`` states, ``A = 2`` actions, ``K`` features).

    Attributes:
      transitions: ``[S, A, S]`` P(s' | s, a).
      initial: ``[S]`` start distribution (all mass on cell 0).
      features: ``[S, K]`` state features, columns named by ``feature_names``.
      terminal: bool ``[S]``, True at the destination.
      cell: int ``[S]``, position index along the route (metres = cell * step_m).
      phase: int ``[S]``, observed light: 0 none, 1 red, 2 green.
      feature_names: names of the feature columns.
      config: the :class:`IntersectionConfig` it was built from.
      stop_cell: the last cell before the stop line (driving on from it crosses the light).
      view_cell: the first cell from which the light is seen.
      num_cells: index of the destination cell.
    """

    transitions: np.ndarray
    initial: np.ndarray
    features: np.ndarray
    terminal: np.ndarray
    cell: np.ndarray
    phase: np.ndarray
    feature_names: tuple
    config: IntersectionConfig
    stop_cell: int
    view_cell: int
    num_cells: int

    @property
    def num_states(self) -> int:
        return int(self.transitions.shape[0])

    def state(self, cell: int, phase: int = NONE) -> int:
        """Index of the state at ``cell`` with observed light ``phase``; ValueError if none."""
        hits = np.flatnonzero((self.cell == cell) & (self.phase == phase))
        if hits.size != 1:
            raise ValueError(
                f"Intersection.state: no state at cell {cell} with light {PHASE_NAMES[phase] if 0 <= phase < 3 else phase!r}"
            )
        return int(hits[0])

    def to_mdp(self, *, sparse: bool = True, dtype=None):
        """The same MDP as a :class:`maxent_jax.SparseMDP` (default; at most 2 successors per
        state-action) or a :class:`maxent_jax.TabularMDP`; float32 unless x64 is on."""
        import jax.numpy as jnp

        from maxent_jax import SparseMDP, TabularMDP

        if dtype is None:
            dtype = jnp.asarray(0.0).dtype  # float32, or float64 under jax_enable_x64
        dense = TabularMDP(
            transitions=jnp.asarray(self.transitions, dtype),
            initial=jnp.asarray(self.initial, dtype),
            features=jnp.asarray(self.features, dtype),
            terminal=jnp.asarray(self.terminal),
        )
        return SparseMDP.from_dense(dense) if sparse else dense

    def describe(self) -> str:
        c = self.config
        return (
            f"route {c.route_length_m:g} m, stop line at {c.light_m:g} m, light seen from "
            f"{c.light_m - c.view_distance_m:g} m; {self.num_states} states; cells 0..{self.num_cells}, "
            f"view cell {self.view_cell}, last cell before the light {self.stop_cell}"
        )


def intersection(
    config: IntersectionConfig = SCENARIO_1, *, feature_names: Sequence[str] = THESIS_FEATURES
) -> Intersection:
    """Build the intersection MDP of ``config``.

    Args:
      config: geometry and dynamics (``SCENARIO_1`` by default).
      feature_names: which feature columns, in order, from ``FEATURE_NAMES``.

    Returns:
      An :class:`Intersection` (NumPy arrays, float64).
    """
    if not isinstance(config, IntersectionConfig):
        raise ValueError(f"intersection: config must be an IntersectionConfig, got {type(config).__name__}")
    config.validate()
    feature_names = tuple(feature_names)
    if not feature_names:
        raise ValueError("intersection: feature_names must name at least one feature")
    for name in feature_names:
        if name not in FEATURE_NAMES:
            raise ValueError(f"intersection: unknown feature {name!r}; choose from {FEATURE_NAMES}")
    if len(set(feature_names)) != len(feature_names):
        raise ValueError(f"intersection: feature_names has duplicates: {feature_names}")

    step = config.step_m
    n = _num_cells(config)
    stop = _stop_cell(config)
    view = _view_cell(config)

    cells, phases = [], []
    for i in range(n + 1):
        if view <= i <= stop:
            cells += [i, i]
            phases += [RED, GREEN]
        else:
            cells.append(i)
            phases.append(NONE)
    cell = np.asarray(cells, dtype=np.int32)
    phase = np.asarray(phases, dtype=np.int32)
    num_states = cell.size
    index = {(int(c), int(p)): s for s, (c, p) in enumerate(zip(cell, phase))}

    p_stay, p_red = float(config.p_stay), float(config.p_red_on_view)
    transitions = np.zeros((num_states, 2, num_states))

    def light_next(next_cell, current_phase):
        """Distribution over the observed light at ``next_cell`` given the current one."""
        if not view <= next_cell <= stop:
            return {NONE: 1.0}
        if current_phase == NONE:  # the light comes into view
            return {RED: p_red, GREEN: 1.0 - p_red}
        other = GREEN if current_phase == RED else RED
        return {current_phase: p_stay, other: 1.0 - p_stay}

    for s in range(num_states):
        i, ph = int(cell[s]), int(phase[s])
        if i == n:  # destination: absorbing
            transitions[s, :, s] = 1.0
            continue
        for a, nxt in ((DRIVE, i + 1), (BRAKE, i)):
            for p_next, prob in light_next(nxt, ph).items():
                if prob > 0:
                    transitions[s, a, index[(nxt, p_next)]] += prob

    terminal = cell == n
    initial = np.zeros(num_states)
    initial[index[(0, NONE)]] = 1.0

    x = cell * step
    remaining = np.clip(config.route_length_m - x, 0.0, None)
    columns = {
        "red": (phase == RED).astype(np.float64),
        "distance": np.round(remaining / config.route_length_m, 3),
        "red_gap": np.where(
            phase == RED, np.round(np.clip(config.light_m - x, 0, None) / config.view_distance_m, 3), 0.0
        ),
    }
    features = np.stack([columns[name] for name in feature_names], axis=1)
    return Intersection(
        transitions=transitions,
        initial=initial,
        features=features,
        terminal=terminal,
        cell=cell,
        phase=phase,
        feature_names=feature_names,
        config=config,
        stop_cell=stop,
        view_cell=view,
        num_cells=n,
    )


# --------------------------------------------------------------------------------------------
# Policies
# --------------------------------------------------------------------------------------------


def expert_policy(env: Intersection) -> np.ndarray:
    """The thesis' expert: brake whenever a red light is observed, drive otherwise.

    Returns:
      ``[S, A]`` one-hot stationary policy (rows of terminal states drive; they are never used).
    """
    policy = np.zeros((env.num_states, 2))
    brake = env.phase == RED
    policy[brake, BRAKE] = 1.0
    policy[~brake, DRIVE] = 1.0
    return policy


def greedy_policy(q) -> np.ndarray:
    """One-hot argmax policy of Q values ``[..., S, A]`` (ties go to ``DRIVE``)."""
    q = np.asarray(q)
    out = np.zeros(q.shape)
    np.put_along_axis(out, np.argmax(q, axis=-1)[..., None], 1.0, axis=-1)
    return out


class Rollouts(NamedTuple):
    """Simulated runs (NumPy): ``N`` runs of at most ``T`` decisions.

    Attributes:
      states: int ``[N, T + 1]`` (padded with the last state).
      actions: int ``[N, T]`` (padded with 0).
      lengths: int ``[N]`` number of decisions taken (a run stops at the destination or at T).
      arrived: bool ``[N]`` reached the destination.
      arrival_time_s: ``[N]`` seconds to the destination (NaN when not arrived).
      violations: int ``[N]`` times the vehicle drove over the stop line while the light was red.
      stops: int ``[N]`` number of times the vehicle came to a stop (runs of consecutive brakes).
      stopped_time_s: ``[N]`` total time spent braking.
      brake_cells: list of int arrays, the cells where each run braked.
      saw_red: bool ``[N]`` a red light was observed at least once.
    """

    states: np.ndarray
    actions: np.ndarray
    lengths: np.ndarray
    arrived: np.ndarray
    arrival_time_s: np.ndarray
    violations: np.ndarray
    stops: np.ndarray
    stopped_time_s: np.ndarray
    brake_cells: list
    saw_red: np.ndarray

    def summary(self) -> dict:
        """Mean metrics over runs (rates in [0, 1], times in seconds)."""
        arrived = self.arrived
        return {
            "runs": int(self.lengths.size),
            "red_light_violation_rate": float(np.mean(self.violations > 0)),
            "violations_per_run": float(np.mean(self.violations)),
            "arrival_rate": float(np.mean(arrived)),
            "mean_arrival_time_s": float(np.nanmean(self.arrival_time_s)) if arrived.any() else float("nan"),
            "mean_stops": float(np.mean(self.stops)),
            "mean_stopped_time_s": float(np.mean(self.stopped_time_s)),
            "saw_red_rate": float(np.mean(self.saw_red)),
        }


def rollout(
    env: Intersection, policy, *, num_runs: int, max_steps: int, seed: int = 0, demo_dynamics: str = "model"
) -> Rollouts:
    """Simulate ``num_runs`` runs of ``policy`` from the start (independent NumPy simulator).

    Args:
      env: the intersection.
      policy: ``[S, A]`` stationary or ``[T, S, A]`` time-indexed action probabilities
        (a time-indexed policy with ``T < max_steps`` keeps using its last row).
      num_runs: number of runs.
      max_steps: decisions per run at most.
      seed: NumPy random seed.
      demo_dynamics: ``"model"`` (the MDP's own light dynamics) or ``"first_view"`` (a light seen
        green stays green until the vehicle passes it, as in the thesis' recorded data).

    Returns:
      :class:`Rollouts`.
    """
    policy = np.asarray(policy, dtype=np.float64)
    S = env.num_states
    if policy.ndim == 2:
        policy = policy[None]
    if policy.ndim != 3 or policy.shape[1:] != (S, 2):
        raise ValueError(f"rollout: policy must be [S, A] or [T, S, A] with S={S}, A=2; got {policy.shape}")
    if not np.all(np.isfinite(policy)) or np.any(policy < 0):
        raise ValueError("rollout: policy has negative or non-finite entries")
    if int(num_runs) < 1 or int(max_steps) < 1:
        raise ValueError(f"rollout: num_runs and max_steps must be >= 1, got {num_runs}, {max_steps}")
    if demo_dynamics not in ("model", "first_view"):
        raise ValueError(f"rollout: demo_dynamics must be 'model' or 'first_view', got {demo_dynamics!r}")
    policy = policy / np.clip(policy.sum(-1, keepdims=True), 1e-300, None)

    transitions = env.transitions
    if demo_dynamics == "first_view":
        # Hold green lights: green -> red switches get probability 0 (mass back on green).
        transitions = transitions.copy()
        for s in np.flatnonzero(env.phase == GREEN):
            for a in (DRIVE, BRAKE):
                row = transitions[s, a]
                to_red = np.flatnonzero((row > 0) & (env.phase == RED))
                to_green = np.flatnonzero((row > 0) & (env.phase == GREEN))
                if to_red.size and to_green.size:
                    row[to_green[0]] += row[to_red].sum()
                    row[to_red] = 0.0
    cum_t = np.cumsum(transitions, axis=-1)

    rng = np.random.default_rng(seed)
    N, T = int(num_runs), int(max_steps)
    start = int(np.argmax(env.initial))
    states = np.full((N, T + 1), start, dtype=np.int64)
    actions = np.zeros((N, T), dtype=np.int64)
    lengths = np.full(N, T, dtype=np.int64)
    alive = np.ones(N, dtype=bool)
    s = np.full(N, start, dtype=np.int64)
    for t in range(T):
        alive &= ~env.terminal[s]
        if not alive.any():
            break
        p = policy[min(t, policy.shape[0] - 1)][s]  # [N, A]
        a = (rng.random(N)[:, None] > np.cumsum(p, axis=-1)).sum(-1)
        a = np.minimum(a, 1)
        u = rng.random(N)
        nxt = (u[:, None] > cum_t[s, a]).sum(-1)
        nxt = np.minimum(nxt, S - 1)
        a = np.where(alive, a, 0)
        nxt = np.where(alive, nxt, s)
        actions[:, t] = a
        states[:, t + 1] = nxt
        just_done = alive & env.terminal[nxt]
        lengths = np.where(just_done, t + 1, lengths)
        s = nxt
    # Runs that never arrived keep lengths = T; runs that arrived have lengths = arrival step.
    arrived = env.terminal[states[np.arange(N), lengths]]
    dt = env.config.dt_s
    arrival = np.where(arrived, lengths * dt, np.nan)
    step_mask = np.arange(T)[None, :] < lengths[:, None]
    st = states[:, :-1]
    violations = ((actions == DRIVE) & (env.cell[st] == env.stop_cell) & (env.phase[st] == RED) & step_mask).sum(1)
    braking = (actions == BRAKE) & step_mask
    prev = np.concatenate([np.zeros((N, 1), bool), braking[:, :-1]], axis=1)
    stops = (braking & ~prev).sum(1)
    saw_red = ((env.phase[states] == RED) & (np.arange(T + 1)[None, :] <= lengths[:, None])).any(1)
    brake_cells = [np.unique(env.cell[st[i][braking[i]]]) for i in range(N)]
    return Rollouts(
        states=states,
        actions=actions,
        lengths=lengths,
        arrived=arrived,
        arrival_time_s=arrival,
        violations=violations,
        stops=stops,
        stopped_time_s=braking.sum(1) * dt,
        brake_cells=brake_cells,
        saw_red=saw_red,
    )


def brake_profile(env: Intersection, policy) -> dict:
    """Where a stationary one-hot policy brakes at red: the set of red cells with ``BRAKE``.

    Returns a dict with ``"red_brake_cells"`` (sorted cells where it brakes on red),
    ``"first_red_brake_cell"`` (None if it never brakes on red), ``"drives_on_red_at_stop"``.
    """
    policy = np.asarray(policy)
    if policy.ndim == 3:
        policy = policy[0]
    red = np.flatnonzero(env.phase == RED)
    brakes = [int(env.cell[s]) for s in red if policy[s, BRAKE] > 0.5]
    stop_red = env.state(env.stop_cell, RED)
    return {
        "red_brake_cells": sorted(brakes),
        "first_red_brake_cell": min(brakes) if brakes else None,
        "drives_on_red_at_stop": bool(policy[stop_red, DRIVE] > 0.5),
    }
