"""highway-env's time-to-collision (TTC) MDP, rebuilt at every decision as a ``SparseMDP``.

highway-env 1.12 ships ``AbstractEnv.to_finite_mdp()``, which needs the ``finite_mdp`` package
(not on PyPI). Its two building blocks do run: ``compute_ttc_grid`` (a ``[V, L, T]`` grid of
predicted collisions for each ego target speed V, lane L and time step T, under the hypothesis
that the other vehicles keep their speed and lane) and ``transition_model`` (the deterministic
moves of the ego vehicle through that grid under the 5 meta-actions). This module turns them into
a :class:`maxent_jax.SparseMDP` (``B = 1``) with state-action features

  ``collision_risk``  grid value of the cell (0, 0.5 near a collision, 1 at a collision)
  ``right_lane``      lane / (L - 1)   (highway-env's lanes are numbered left to right)
  ``speed``           speed index / (V - 1)
  ``lane_change``     1 when the action moves the ego vehicle to another lane

so that ``features @ reward_weights(env.config)`` is exactly the reward of highway-env's
``finite_mdp`` conversion (``collision_reward * grid + right_lane_reward * lane + high_speed_reward
* speed + lane_change_reward * [LANE_LEFT or LANE_RIGHT]``).

State, time and terminal conventions:

* state index = ``np.ravel_multi_index((speed, lane, time), grid.shape)`` (highway-env's order);
  the current state is ``(vehicle.speed_index, vehicle.lane_index[2], 0)``.
* terminal (absorbing) cells, as in ``finite_mdp``: collisions (``grid == 1``) at time > 0 and the
  last time column. A time-0 cell is never terminal: it is where the decision is taken.
* highway-env's finite MDP collects a terminal cell's state reward once, on the step out of it;
  maxent_jax's terminal states collect nothing, so that reward is moved onto the transition into
  the cell, times the discount: ``f(s, a) = phi(s) + psi(a) + discount * [s' terminal] phi(s')``.
  Planning with ``horizon = T - 1`` then gives the same values as highway-env's finite MDP.
* actions whose move equals IDLE's (a lane change at the road's edge, FASTER at the top speed, a
  speed change after time 0, where ``transition_model`` ignores it) are masked: they are the same
  decision as IDLE, and highway-env's ``get_available_actions`` leaves out the first two as well.
"""

from __future__ import annotations

from functools import partial
from typing import Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from maxent_jax.mdp import SparseMDP
from maxent_jax.planning import value_iteration

__all__ = [
    "ACTIONS",
    "FEATURE_NAMES",
    "EpisodeRecord",
    "Policy",
    "TTCArrays",
    "TTCStep",
    "arrays_to_mdp",
    "drive",
    "episode_metrics",
    "greedy_action",
    "idle_policy",
    "pad_mdp",
    "plan_action",
    "planning_horizon",
    "random_policy",
    "reward_policy",
    "reward_weights",
    "stack_mdps",
    "step_demonstration",
    "ttc_arrays",
    "ttc_grid",
    "ttc_mdp",
]

ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
FEATURE_NAMES = ("collision_risk", "right_lane", "speed", "lane_change")
_CONFIG_KEYS = ("collision_reward", "right_lane_reward", "high_speed_reward", "lane_change_reward")


class TTCStep(NamedTuple):
    """The TTC MDP of one decision step.

    Attributes:
      mdp: ``SparseMDP`` with ``successors`` ``[S, 5, 1]``, state-action ``features`` ``[S, 5, 4]``,
        ``terminal`` ``[S]``, ``action_mask`` ``[S, 5]``, ``initial`` one-hot at ``state``.
      state: index of the ego vehicle's current cell.
      grid: the ``[V, L, T]`` TTC grid it was built from.
    """

    mdp: SparseMDP
    state: int
    grid: np.ndarray


class TTCArrays(NamedTuple):
    """Plain NumPy arrays of a TTC MDP (see :func:`ttc_arrays`)."""

    successors: np.ndarray  # int [S, A]
    features: np.ndarray  # float [S, A, K]
    terminal: np.ndarray  # bool [S]
    action_mask: np.ndarray  # bool [S, A]
    state: int


# --------------------------------------------------------------------------------------------
# Checks at the boundary.


def _finite_mdp():
    """highway-env's ``finite_mdp`` module, imported at first use (the ``highway`` extra)."""
    try:
        from highway_env.envs.common import finite_mdp
    except ImportError as e:
        raise ImportError('maxent_jax.envs.highway needs highway-env: pip install "maxent-jax[highway]"') from e
    return finite_mdp


def _unwrapped(env):
    u = getattr(env, "unwrapped", env)
    if not hasattr(u, "road") or not hasattr(u, "vehicle") or not hasattr(u, "config"):
        raise ValueError(f"env must be a highway-env environment, got {type(u).__name__}")
    if u.vehicle is None:
        raise ValueError("env has no ego vehicle: call env.reset() first")
    actions = getattr(getattr(u, "action_type", None), "actions", None)
    if actions is None or tuple(actions[i] for i in sorted(actions)) != ACTIONS:
        raise ValueError(f"env must use DiscreteMetaAction with the 5 meta-actions {ACTIONS}, got {actions!r}")
    if not hasattr(u.vehicle, "speed_index") or not hasattr(u.vehicle, "target_speeds"):
        raise ValueError(f"the ego vehicle must be an MDPVehicle (with target speeds), got {type(u.vehicle).__name__}")
    return u


def reward_weights(config) -> np.ndarray:
    """highway-env's reward as weights on :data:`FEATURE_NAMES`: ``[4]``.

    ``[collision_reward, right_lane_reward, high_speed_reward, lane_change_reward]`` of the env's
    config (a dict, or an env whose ``unwrapped.config`` is read).
    """
    if not isinstance(config, dict):
        config = getattr(getattr(config, "unwrapped", config), "config", None)
        if not isinstance(config, dict):
            raise ValueError("reward_weights needs a highway-env config dict or env")
    missing = [k for k in _CONFIG_KEYS[:3] if k not in config]
    if missing:
        raise ValueError(f"highway-env config lacks {missing}")
    return np.array([float(config.get(k, 0.0)) for k in _CONFIG_KEYS])


# --------------------------------------------------------------------------------------------
# Building the MDP.


def ttc_grid(env, *, time_quantization: float = 1.0, horizon: float = 10.0) -> np.ndarray:
    """highway-env's ``compute_ttc_grid`` of the live simulation: ``[V, L, T]``, T = horizon / dt."""
    compute_ttc_grid = _finite_mdp().compute_ttc_grid

    u = _unwrapped(env)
    if not time_quantization > 0 or not horizon > time_quantization:
        raise ValueError(
            f"need 0 < time_quantization < horizon, got time_quantization={time_quantization}, horizon={horizon}"
        )
    return np.asarray(compute_ttc_grid(u, float(time_quantization), float(horizon)), dtype=np.float64)


def ttc_arrays(grid, speed_index: int, lane_index: int, *, discount: float = 1.0) -> TTCArrays:
    """The TTC MDP of a grid as NumPy arrays (no simulator needed).

    Args:
      grid: ``[V, L, T]`` time-to-collision grid with values in [0, 1], T >= 2.
      speed_index, lane_index: the ego vehicle's cell (at time 0).
      discount: the planner's discount (it weights the reward of entering a terminal cell).

    Returns:
      :class:`TTCArrays` with S = V * L * T states and A = 5 actions.
    """
    transition_model = _finite_mdp().transition_model

    grid = np.asarray(grid, dtype=np.float64)
    if grid.ndim != 3 or grid.shape[2] < 2 or min(grid.shape) < 1:
        raise ValueError(f"grid must have shape [V, L, T] with T >= 2, got {grid.shape}")
    if not np.all(np.isfinite(grid)) or grid.min() < 0 or grid.max() > 1:
        raise ValueError("grid values must be finite and in [0, 1]")
    V_, L, T = grid.shape
    if not (0 <= int(speed_index) < V_ and 0 <= int(lane_index) < L):
        raise ValueError(f"ego cell (speed {speed_index}, lane {lane_index}) is outside the grid {grid.shape}")
    if not 0 <= float(discount) <= 1:
        raise ValueError(f"discount must be in [0, 1], got {discount}")
    S, A = grid.size, len(ACTIONS)
    succ = np.fromfunction(partial(transition_model, grid=grid), grid.shape + (A,), dtype=int)
    succ = np.asarray(succ, dtype=np.int64).reshape(S, A)
    h, i, j = (x.reshape(-1) for x in np.indices(grid.shape))
    phi = np.stack([grid.reshape(-1), i / max(L - 1, 1), h / max(V_ - 1, 1)], axis=-1)  # [S, 3]
    terminal = ((grid.reshape(-1) == 1.0) & (j > 0)) | (j == T - 1)
    moves_lane = i[succ] != i[:, None]  # [S, A]
    lane_change = moves_lane & np.isin(np.arange(A), (LANE_LEFT, LANE_RIGHT))[None, :]
    state_part = phi[:, None, :] + float(discount) * terminal[succ][..., None] * phi[succ]
    features = np.concatenate([state_part, lane_change[..., None].astype(np.float64)], axis=-1)
    mask = (succ != succ[:, [IDLE]]) | (np.arange(A) == IDLE)[None, :]
    features[terminal] = 0.0
    mask[terminal] = True  # terminal rows take no decision; keep them well-formed
    state = int(np.ravel_multi_index((int(speed_index), int(lane_index), 0), grid.shape))
    return TTCArrays(succ, features, terminal, mask, state)


def arrays_to_mdp(arrays: TTCArrays) -> SparseMDP:
    """``SparseMDP`` (B = 1) of :class:`TTCArrays`, initial state one-hot at ``arrays.state``."""
    S, A = arrays.successors.shape
    initial = np.zeros(S)
    initial[arrays.state] = 1.0
    return SparseMDP(
        successors=arrays.successors[..., None],
        probabilities=np.ones((S, A, 1)),
        initial=initial,
        action_mask=arrays.action_mask,
        features=arrays.features,
        terminal=arrays.terminal,
    )


def ttc_mdp(env, *, time_quantization: float = 1.0, horizon: float = 10.0, discount: float = 1.0) -> TTCStep:
    """The TTC MDP of the live simulation at the current decision step.

    Args:
      env: a reset highway-env environment with ``DiscreteMetaAction`` (e.g. ``highway-fast-v0``).
      time_quantization: seconds per time cell (highway-fast-v0 decides once a second: 1.0).
      horizon: seconds of collision prediction; T = horizon / time_quantization cells.
      discount: the planner's discount (see the module docstring).

    Returns:
      :class:`TTCStep` ``(mdp, state, grid)``; plan with ``horizon = grid.shape[2] - 1`` decisions.
    """
    u = _unwrapped(env)
    grid = ttc_grid(u, time_quantization=time_quantization, horizon=horizon)
    lane = int(u.vehicle.lane_index[2])
    if lane >= grid.shape[1]:
        raise ValueError(f"ego lane {lane} is outside the TTC grid's {grid.shape[1]} lanes")
    arrays = ttc_arrays(grid, int(u.vehicle.speed_index), lane, discount=discount)
    return TTCStep(arrays_to_mdp(arrays), arrays.state, grid)


def planning_horizon(step: TTCStep) -> int:
    """Decisions until the last time column: ``T - 1``."""
    return int(step.grid.shape[2]) - 1


# --------------------------------------------------------------------------------------------
# Batching MDPs of different sizes.


def pad_mdp(mdp: SparseMDP, num_states: int) -> SparseMDP:
    """Append unreachable terminal states (zero features, zero initial mass) up to ``num_states``.

    Padded states are absorbing self-loops, so values, policies and likelihoods of the original
    states are unchanged; use it to stack per-step MDPs of different grids into one batch.
    """
    S, A, B = mdp.successors.shape
    if num_states < S:
        raise ValueError(f"cannot pad an MDP of {S} states down to {num_states}")
    extra = num_states - S
    if extra == 0:
        return mdp
    pad_succ = np.broadcast_to(np.arange(S, num_states)[:, None, None], (extra, A, B))
    pad_prob = np.zeros((extra, A, B))
    pad_prob[..., 0] = 1.0
    feats = np.asarray(mdp.features)
    pad_feats = np.zeros((extra,) + feats.shape[1:])
    return SparseMDP(
        successors=np.concatenate([np.asarray(mdp.successors), pad_succ]),
        probabilities=np.concatenate([np.asarray(mdp.probabilities), pad_prob]),
        initial=np.concatenate([np.asarray(mdp.initial), np.zeros(extra)]),
        action_mask=np.concatenate([np.asarray(mdp.mask), np.ones((extra, A), bool)]),
        features=np.concatenate([feats, pad_feats]),
        terminal=np.concatenate([np.asarray(mdp.terminal_mask), np.ones(extra, bool)]),
    )


def stack_mdps(mdps: Sequence[SparseMDP]) -> SparseMDP:
    """One batched ``SparseMDP`` (leading axis N) from MDPs padded to the largest state count.

    All MDPs must share A, B and K (the TTC MDPs do: 5 actions, 1 successor, 4 features).
    """
    mdps = list(mdps)
    if not mdps:
        raise ValueError("stack_mdps needs at least one MDP")
    shapes = {(m.num_actions, m.num_successors, m.num_features) for m in mdps}
    if len(shapes) != 1:
        raise ValueError(f"MDPs differ in (actions, successors, features): {sorted(shapes)}")
    S = max(m.num_states for m in mdps)
    padded = [pad_mdp(m, S) for m in mdps]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *padded)


# --------------------------------------------------------------------------------------------
# Acting in the simulator.


def greedy_action(q0: np.ndarray, mask0: np.ndarray, *, tol: float = 1e-6) -> int:
    """argmax of ``q0`` ``[A]`` over valid actions, ties (within ``tol``) to IDLE, then lowest index.

    highway-env's reward does not price lane changes (``lane_change_reward = 0``), so many
    decisions tie; preferring IDLE keeps the expert from weaving for nothing.
    """
    q = np.where(mask0, np.asarray(q0, dtype=np.float64), -np.inf)
    best = q.max()
    if mask0[IDLE] and q[IDLE] >= best - tol * max(1.0, abs(best)):
        return IDLE
    return int(np.argmax(q))


def plan_action(step: TTCStep, weights, *, discount: float = 1.0) -> int:
    """Hard value iteration on ``features @ weights`` over the step's MDP; the greedy first action."""
    mdp = step.mdp
    reward = jnp.asarray(mdp.features) @ jnp.asarray(weights, mdp.features.dtype)
    vals = value_iteration(mdp, reward, horizon=planning_horizon(step), discount=discount)
    q0 = np.asarray(vals.q[0, step.state])
    return greedy_action(q0, np.asarray(mdp.mask[step.state]))


Policy = Callable[[object, TTCStep, np.random.Generator], int]


def reward_policy(weights, *, discount: float = 1.0) -> Policy:
    """A policy that replans each step with hard value iteration on ``features @ weights``.

    With ``weights = reward_weights(env.config)`` this is the expert (highway-env's own reward).
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (len(FEATURE_NAMES),) or not np.all(np.isfinite(w)):
        raise ValueError(f"weights must be finite with shape [{len(FEATURE_NAMES)}], got {w.shape}")
    return lambda env, step, rng: plan_action(step, w, discount=discount)


def random_policy(env, step: TTCStep, rng: np.random.Generator) -> int:
    """Uniform over all 5 meta-actions."""
    return int(rng.integers(len(ACTIONS)))


def idle_policy(env, step: TTCStep, rng: np.random.Generator) -> int:
    """Always IDLE."""
    return IDLE


class EpisodeRecord(NamedTuple):
    """One episode in the simulator.

    Attributes:
      steps: the TTC MDP of each decision, ``[n]`` list of :class:`TTCStep`.
      actions: int ``[n]``: the action taken at each decision.
      rewards: ``[n]``: highway-env's rewards.
      speeds: ``[n]``: the ego speed after each step (m/s).
      lanes: int ``[n]``: the ego lane after each step.
      crashed: whether the episode ended in a collision.
      frames: rendered ``rgb_array`` frames (only with ``render=True``).
    """

    steps: list
    actions: np.ndarray
    rewards: np.ndarray
    speeds: np.ndarray
    lanes: np.ndarray
    crashed: bool
    frames: list


def drive(
    env,
    policy: Policy,
    *,
    seed: int,
    max_steps: Optional[int] = None,
    time_quantization: float = 1.0,
    horizon: float = 10.0,
    discount: float = 1.0,
    render: bool = False,
) -> EpisodeRecord:
    """Run one episode of the real simulator, building the TTC MDP before every decision.

    Args:
      env: a highway-env environment (``gym.make("highway-fast-v0")``; ``render_mode="rgb_array"``
        for ``render=True``).
      policy: ``policy(env, step, rng) -> action``.
      seed: seeds ``env.reset`` and the policy's generator.
      max_steps: stop after this many decisions (default: until terminated or truncated).
      time_quantization, horizon, discount: as in :func:`ttc_mdp`.
      render: also keep ``env.render()`` frames (first frame before the first step).
    """
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    rng = np.random.default_rng(seed)
    env.reset(seed=int(seed))
    u = _unwrapped(env)
    steps, actions, rewards, speeds, lanes, frames = [], [], [], [], [], []
    if render:
        frames.append(env.render())
    crashed = False
    while max_steps is None or len(actions) < max_steps:
        step = ttc_mdp(u, time_quantization=time_quantization, horizon=horizon, discount=discount)
        a = int(policy(env, step, rng))
        _, r, terminated, truncated, _info = env.step(a)
        steps.append(step)
        actions.append(a)
        rewards.append(float(r))
        speeds.append(float(u.vehicle.speed))
        lanes.append(int(u.vehicle.lane_index[2]))
        if render:
            frames.append(env.render())
        if terminated or truncated:
            crashed = bool(u.vehicle.crashed)
            break
    return EpisodeRecord(
        steps,
        np.asarray(actions, np.int64),
        np.asarray(rewards),
        np.asarray(speeds),
        np.asarray(lanes, np.int64),
        crashed,
        frames,
    )


def episode_metrics(record: EpisodeRecord, *, num_lanes: int) -> dict:
    """``crashed``, ``mean_speed`` (m/s), ``right_lane_share``, ``return`` (sum of env rewards), ``steps``."""
    n = max(len(record.actions), 1)
    return {
        "crashed": float(record.crashed),
        "mean_speed": float(np.mean(record.speeds)) if len(record.speeds) else 0.0,
        "right_lane_share": float(np.sum(record.lanes == num_lanes - 1) / n),
        "return": float(np.sum(record.rewards)),
        "steps": float(len(record.actions)),
    }


def step_demonstration(step: TTCStep, action: int) -> tuple[list, list]:
    """The one-step demonstration ``([s0, s1], [a])`` of an action taken at a TTC step.

    A masked action (a no-op duplicate of IDLE, see the module docstring) is recorded as IDLE.
    """
    mdp = step.mdp
    a = int(action)
    if not bool(mdp.mask[step.state, a]):
        a = IDLE
    s1 = int(mdp.successors[step.state, a, 0])
    return [step.state, s1], [a]
