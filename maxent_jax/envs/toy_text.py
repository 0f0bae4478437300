"""MDPs of gymnasium's toy_text environments (FrozenLake, CliffWalking, Taxi) from ``env.unwrapped.P``.

``P[s][a]`` is a list of ``(probability, next_state, reward, terminated)`` outcomes. The adapter

* adds the probabilities of duplicate successors (FrozenLake's slippery moves into a wall list
  the same next state twice) instead of overwriting them;
* treats reward and termination as properties of the transition: the reward of ``(s, a)`` is
  ``Σ p · reward`` over its outcomes, and a state is terminal when the transitions into it end the
  episode. Where a state is entered both by terminating and by non-terminating transitions (or is
  also a start state), the terminating ones go to an extra absorbing copy of it, so no transition
  changes its meaning (``terminal_index`` maps an observed final state to its model state);
* makes terminal states absorbing: a self-loop with no reward and no features. In ``P`` they are
  not: CliffWalking's goal and Taxi's drop-off states keep their moves.

State-action features (``features=``):

* ``"outcomes"`` (default): one feature per distinct reward value v_k of the environment,
  ``f[s, a, k] = P(reward = v_k | s, a)``. The transition rewards are then exactly linear in the
  features: ``features @ reward_values == reward`` (FrozenLake ``[0, 1]``, CliffWalking
  ``[-100, -1]``, Taxi ``[-10, -1, 20]``).
* ``"state"``: one-hot of the state ``[S, A, S]`` (broadcast over actions).
* ``"state_action"``: one-hot of the pair ``[S, A, S * A]`` (any reward is linear in them).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from maxent_jax._gymnasium import FEATURE_KINDS, toy_text_arrays
from maxent_jax.demonstrations import Demonstrations
from maxent_jax.mdp import TabularMDP

__all__ = [
    "FEATURE_KINDS",
    "ToyTextModel",
    "evaluate",
    "from_gymnasium",
    "record_demonstrations",
    "rollout",
    "toy_text_model",
]


class ToyTextModel(NamedTuple):
    """A toy_text environment as a maxent_jax MDP.

    Attributes:
      mdp: ``TabularMDP`` with ``transitions`` ``[S, A, S]``, ``initial`` ``[S]``, state-action
        ``features`` ``[S, A, K]`` and ``terminal`` ``[S]``; S >= the environment's state count
        (extra absorbing copies at the end, see the module docstring).
      reward: ``[S, A]`` expected transition reward (0 at terminal states).
      reward_weights: ``[K]`` with ``features @ reward_weights == reward`` for ``"outcomes"``
        features, else None.
      terminal_index: int ``[S_env]``: the model state of an observation that ended an episode
        (-1 where no transition ends there).
      horizon: the environment's ``max_episode_steps`` (None when it has no time limit).
      feature_names: one name per feature.
    """

    mdp: TabularMDP
    reward: np.ndarray
    reward_weights: Optional[np.ndarray]
    terminal_index: np.ndarray
    horizon: Optional[int]
    feature_names: tuple


def toy_text_model(env, *, features: str = "outcomes") -> ToyTextModel:
    """Build the :class:`ToyTextModel` of a toy_text environment (see the module docstring)."""
    x = toy_text_arrays(env, features=features)
    mdp = TabularMDP(x.transitions, x.initial, features=x.features, terminal=x.terminal)
    return ToyTextModel(mdp, x.reward, x.reward_weights, x.terminal_index, x.horizon, x.feature_names)


def from_gymnasium(env, *, features: str = "outcomes") -> TabularMDP:
    """``TabularMDP`` of a gymnasium toy_text environment (FrozenLake, CliffWalking, Taxi).

    The transition rewards are carried by the default ``"outcomes"`` state-action features
    (``features @ toy_text_model(env).reward_weights`` is the expected transition reward); see
    :func:`toy_text_model` for the reward array itself and the module docstring for the rules.
    """
    return toy_text_model(env, features=features).mdp


# --------------------------------------------------------------------------------------------
# Acting in the real environment.


def _policy_row(policy, t: int, s: int) -> np.ndarray:
    if policy.ndim == 3:
        return policy[min(t, policy.shape[0] - 1), s]
    return policy[s]


def rollout(env, model: ToyTextModel, policy, *, seed: int, max_steps: Optional[int] = None):
    """One episode of the real environment (``env.reset`` / ``env.step``) under ``policy``.

    Args:
      policy: ``[T, S, A]`` time-indexed or ``[S, A]`` stationary action probabilities over the
        model's states (row t is used at step t; the last row after T).
      seed: seeds ``env.reset`` and the action sampling.
      max_steps: stop after this many steps (default: until terminated or truncated).

    Returns:
      ``(states, actions, rewards, terminated)``: model states s_0..s_n (a terminating final
      observation mapped through ``terminal_index``), actions, env rewards, and whether the
      episode terminated (rather than being truncated or cut at ``max_steps``).
    """
    policy = np.asarray(policy, dtype=np.float64)
    S = model.mdp.num_states
    if policy.ndim not in (2, 3) or policy.shape[-2:] != (S, model.mdp.num_actions):
        raise ValueError(
            f"policy must be [T, S, A] or [S, A] with S={S}, A={model.mdp.num_actions}, got {policy.shape}"
        )
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=int(seed))
    states, actions, rewards = [int(obs)], [], []
    terminated = False
    while max_steps is None or len(actions) < max_steps:
        row = _policy_row(policy, len(actions), states[-1])
        row = row / row.sum()
        a = int(rng.choice(row.size, p=row))
        obs, r, terminated, truncated, _ = env.step(a)
        s2 = int(obs)
        if terminated:
            s2 = int(model.terminal_index[s2])
            if s2 < 0:
                raise ValueError(
                    f"the environment terminated in state {obs}, which the model "
                    "never enters by a terminating transition"
                )
        states.append(s2)
        actions.append(a)
        rewards.append(float(r))
        if terminated or truncated:
            break
    return np.asarray(states), np.asarray(actions, np.int64), np.asarray(rewards), bool(terminated)


def record_demonstrations(
    env, model: ToyTextModel, policy, *, num_episodes: int, seed: int = 0, max_steps: Optional[int] = None
) -> Demonstrations:
    """``Demonstrations`` recorded by running ``policy`` in the real environment with ``env.step``.

    Episode i uses seed ``seed + i``. The result is validated against ``model.mdp``.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    states, actions = [], []
    for i in range(num_episodes):
        s, a, _, _ = rollout(env, model, policy, seed=seed + i, max_steps=max_steps)
        states.append(s)
        actions.append(a)
    demos = Demonstrations(states, actions)
    demos.validate(model.mdp)
    return demos


def evaluate(
    env,
    model: ToyTextModel,
    policy,
    *,
    num_episodes: int,
    seed: int = 0,
    max_steps: Optional[int] = None,
    success_reward: Optional[float] = None,
) -> dict:
    """Mean env return, episode length, termination rate (and success rate) over real episodes.

    ``success_reward``: an episode counts as a success when it terminates with this last reward
    (FrozenLake: 1, Taxi: 20); CliffWalking's goal is simply termination.
    """
    returns, lengths, term, success = [], [], [], []
    for i in range(num_episodes):
        _, a, r, t = rollout(env, model, policy, seed=seed + i, max_steps=max_steps)
        returns.append(r.sum())
        lengths.append(len(a))
        term.append(t)
        success.append(t and (success_reward is None or (len(r) > 0 and r[-1] == success_reward)))
    se = lambda x: float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0  # noqa: E731
    return {
        "return": float(np.mean(returns)),
        "return_se": se(returns),
        "length": float(np.mean(lengths)),
        "terminated": float(np.mean(term)),
        "success": float(np.mean(success)),
        "success_se": se(np.asarray(success, float)),
        "episodes": int(num_episodes),
    }
