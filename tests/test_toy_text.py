"""gymnasium toy_text adapter: dynamics against env.unwrapped.P and env.step, terminals, learning."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import maxent_jax as mj
from maxent_jax.envs import toy_text as tt

UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3  # CliffWalking
FL_LEFT, FL_DOWN, FL_RIGHT, FL_UP = 0, 1, 2, 3  # FrozenLake


def _ref_from_P(P, S, A):
    """Plain-loop reference of the accumulated dynamics and expected reward (no terminal rules)."""
    T = np.zeros((S, A, S))
    R = np.zeros((S, A))
    for s in range(S):
        for a in range(A):
            for p, s2, r, _ in P[s][a]:
                T[s, a, s2] = T[s, a, s2] + p
                R[s, a] = R[s, a] + p * r
    return T, R


@pytest.mark.parametrize(
    "env_id,kwargs",
    [
        ("FrozenLake-v1", {}),
        ("FrozenLake-v1", {"is_slippery": False}),
        ("FrozenLake8x8-v1", {}),
        ("CliffWalkingSlippery-v1", {}),
        ("CliffWalking-v1", {}),
        ("Taxi-v4", {}),
        ("Taxi-v4", {"is_rainy": True}),
    ],
)
def test_dynamics_and_rewards_match_P_outside_terminals(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    u = env.unwrapped
    S, A = u.observation_space.n, u.action_space.n
    model = tt.toy_text_model(env)
    P = np.asarray(model.mdp.transitions, dtype=np.float64)
    np.testing.assert_allclose(P.sum(-1), 1.0, atol=1e-6)
    T_ref, R_ref = _ref_from_P(u.P, S, A)
    term = np.asarray(model.mdp.terminal)
    assert model.mdp.num_states == S  # no copies needed for these environments
    live = ~term
    np.testing.assert_allclose(P[live], T_ref[live], atol=1e-6)
    np.testing.assert_allclose(model.reward[live], R_ref[live], atol=1e-5)
    # the transition rewards are exactly linear in the "outcomes" features
    np.testing.assert_allclose(np.asarray(model.mdp.features) @ model.reward_weights, model.reward, atol=1e-5)
    # terminal states are absorbing, with no reward and no features
    for s in np.flatnonzero(term):
        np.testing.assert_allclose(P[s, :, s], 1.0)
    assert np.all(model.reward[term] == 0) and np.all(np.asarray(model.mdp.features)[term] == 0)
    assert model.horizon == env.spec.max_episode_steps


def test_duplicate_successors_add_up():
    env = gym.make("FrozenLake-v1")  # slippery: from the top-left corner LEFT stays put via two slips
    u = env.unwrapped
    listed = [s2 for _, s2, _, _ in u.P[0][FL_LEFT]]
    assert listed.count(0) == 2  # the duplicate the adapter must add, not overwrite
    P = np.asarray(tt.from_gymnasium(env).transitions)
    np.testing.assert_allclose(P[0, FL_LEFT, 0], 2 / 3, atol=1e-6)
    np.testing.assert_allclose(P[0, FL_LEFT, 4], 1 / 3, atol=1e-6)


def test_transitions_match_env_step_frequencies():
    env = gym.make("FrozenLake-v1")
    u = env.unwrapped
    model = tt.toy_text_model(env)
    P = np.asarray(model.mdp.transitions, dtype=np.float64)
    env.reset(seed=0)
    n = 3000
    for s, a in [(0, FL_LEFT), (6, FL_DOWN), (14, FL_RIGHT)]:
        counts = np.zeros(16)
        for _ in range(n):
            u.s = s
            s2, _, _, _, _ = env.step(a)
            counts[s2] += 1
        # 4.5 standard errors of a frequency of 1/3 over 3000 draws is 0.039
        np.testing.assert_allclose(counts / n, P[s, a, :16], atol=0.04)


def test_cliffwalking_goal_and_cliff():
    env = gym.make("CliffWalking-v1")
    u = env.unwrapped
    model = tt.toy_text_model(env)
    P = np.asarray(model.mdp.transitions)
    term = np.asarray(model.mdp.terminal)
    assert np.flatnonzero(term).tolist() == [47]
    # in env.unwrapped.P the goal is not absorbing: UP from 47 goes to 35
    assert u.P[47][UP][0][1] == 35
    np.testing.assert_allclose(P[47, :, 47], 1.0)
    # stepping into the cliff: reward -100, back to the start, no termination (reward on the transition)
    assert u.P[36][RIGHT][0] == (1.0, 36, -100, False)
    assert P[36, RIGHT, 36] == 1.0 and model.reward[36, RIGHT] == -100
    assert model.reward[46, RIGHT] == -1 and P[46, RIGHT, 47] == 1.0
    assert np.asarray(model.mdp.initial)[36] == 1.0
    assert model.reward_weights.tolist() == [-100.0, -1.0]


def test_taxi_dropoff_states_are_the_terminals():
    env = gym.make("Taxi-v4")
    u = env.unwrapped
    model = tt.toy_text_model(env)
    term = np.flatnonzero(np.asarray(model.mdp.terminal))
    expected = sorted(u.encode(r, c, d, d) for d, (r, c) in enumerate(u.locs))
    assert term.tolist() == expected
    P = np.asarray(model.mdp.transitions)
    for d, (r, c) in enumerate(u.locs):
        s = u.encode(r, c, 4, d)  # passenger in the taxi, at its destination
        goal = u.encode(r, c, d, d)
        assert P[s, 5, goal] == 1.0 and model.reward[s, 5] == 20
        # in P the drop-off state keeps its moves; here it is absorbing
        assert any(s2 != goal for a in range(4) for _, s2, _, _ in u.P[goal][a])
        np.testing.assert_allclose(P[goal, :, goal], 1.0)
    assert sorted(model.reward_weights.tolist()) == [-10.0, -1.0, 20.0]


class _TwoWayEnv:
    """A 3-state table where state 2 is entered by a terminating move (from 0) and by a
    non-terminating one (from 1): the terminating one must go to an absorbing copy."""

    def __init__(self):
        self.observation_space = spaces.Discrete(3)
        self.action_space = spaces.Discrete(2)
        self.initial_state_distrib = np.array([1.0, 0.0, 0.0])
        self.P = {
            0: {0: [(1.0, 2, 5.0, True)], 1: [(0.5, 1, 0.0, False), (0.5, 1, 0.0, False)]},
            1: {0: [(1.0, 2, -1.0, False)], 1: [(1.0, 0, 0.0, False)]},
            2: {0: [(1.0, 2, 0.0, False)], 1: [(0.7, 0, 0.0, False), (0.3, 2, 1.0, True)]},
        }
        self.unwrapped = self
        self.spec = None
        self.s = 0

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)
        self.s = 0
        return 0, {}

    def step(self, a):
        outs = self.P[self.s][a]
        k = self.rng.choice(len(outs), p=[o[0] for o in outs])
        _, s2, r, d = outs[k]
        self.s = s2
        return s2, r, d, False, {}


def test_state_entered_both_ways_gets_an_absorbing_copy():
    env = _TwoWayEnv()
    model = tt.toy_text_model(env)
    P = np.asarray(model.mdp.transitions)
    assert model.mdp.num_states == 4
    assert np.asarray(model.mdp.terminal).tolist() == [False, False, False, True]
    assert model.terminal_index.tolist() == [-1, -1, 3]
    assert P[0, 0, 3] == 1.0 and model.reward[0, 0] == 5.0  # terminating entry -> copy
    assert P[1, 0, 2] == 1.0 and model.reward[1, 0] == -1.0  # live entry -> the state itself
    np.testing.assert_allclose(P[2, 1], [0.7, 0.0, 0.0, 0.3])  # state 2 still acts
    np.testing.assert_allclose(P[0, 1, 1], 1.0)  # duplicates added
    np.testing.assert_allclose(model.reward[2, 1], 0.3)
    # an episode that terminates in state 2 ends in the copy
    always0 = np.tile(np.array([1.0, 0.0]), (4, 1))
    states, actions, rewards, terminated = tt.rollout(env, model, always0, seed=0)
    assert states.tolist() == [0, 3] and terminated and rewards.tolist() == [5.0]
    demos = tt.record_demonstrations(env, model, always0, num_episodes=2)
    assert np.asarray(demos.lengths).tolist() == [1, 1]


def test_from_gymnasium_through_tabular_mdp_and_feature_kinds():
    env = gym.make("FrozenLake-v1", is_slippery=False)
    a = mj.TabularMDP.from_gymnasium(env)
    b = tt.from_gymnasium(env)
    np.testing.assert_array_equal(np.asarray(a.transitions), np.asarray(b.transitions))
    assert a.features.shape == (16, 4, 2)
    f = np.asarray(tt.from_gymnasium(env, features="state").features)
    assert f.shape == (16, 4, 16) and f[3, 2, 3] == 1.0 and f.sum() == 4 * 11  # 5 terminals zeroed
    f = np.asarray(tt.from_gymnasium(env, features="state_action").features)
    assert f.shape == (16, 4, 64) and f[3, 2, 3 * 4 + 2] == 1.0


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="toy_text"):
        tt.from_gymnasium(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="fickle"):
        tt.from_gymnasium(gym.make("Taxi-v4", fickle_passenger=True))
    with pytest.raises(ValueError, match="features"):
        tt.from_gymnasium(gym.make("FrozenLake-v1"), features="pixels")
    env = _TwoWayEnv()
    env.P[1][1] = [(0.5, 0, 0.0, False)]
    with pytest.raises(ValueError, match=r"P\[1\]\[1\] probabilities sum to 0.5"):
        tt.from_gymnasium(env)
    model = tt.toy_text_model(gym.make("FrozenLake-v1"))
    with pytest.raises(ValueError, match="policy must be"):
        tt.rollout(gym.make("FrozenLake-v1"), model, np.ones((3, 4)), seed=0)


def test_learn_from_env_step_demonstrations_cliffwalking():
    """Record the optimal walk with env.step, fit, and the learned reward walks it too."""
    env = gym.make("CliffWalking-v1")
    model = tt.toy_text_model(env)
    H = 30
    mdp = mj.SparseMDP.from_dense(model.mdp)
    expert = np.asarray(mj.value_iteration(mdp, model.reward, horizon=H).policy)
    demos = tt.record_demonstrations(env, model, expert, num_episodes=3, max_steps=H)
    assert np.asarray(demos.lengths).tolist() == [13, 13, 13]
    assert np.asarray(demos.states)[0, 13] == 47  # ends in the goal
    res = mj.fit(mdp, demos, horizon=H, steps=150, learning_rate=0.1)
    w = np.asarray(res.params)
    assert w[1] < 0  # every step costs
    learned = np.asarray(mj.value_iteration(mdp, res.reward, horizon=H).policy)
    ev = tt.evaluate(env, model, learned, num_episodes=3, max_steps=H)
    assert ev["success"] == 1.0 and ev["return"] == -13.0
    rnd = tt.evaluate(env, model, np.full((48, 4), 0.25), num_episodes=3, max_steps=H)
    assert rnd["return"] < -13.0
    evd = float(mj.expected_value_difference(mdp, model.reward, res.reward, horizon=H))
    assert abs(evd) < 1e-3


@pytest.mark.slow
def test_learn_frozenlake_slippery_and_taxi():
    """Slippery FrozenLake (stochastic) and Taxi: the learned agent beats random in the real env."""
    env = gym.make("FrozenLake-v1")
    model = tt.toy_text_model(env)
    H, gamma = 100, 0.99
    mdp = mj.SparseMDP.from_dense(model.mdp)
    expert = np.asarray(mj.value_iteration(mdp, model.reward, horizon=H, discount=gamma).policy)
    demos = tt.record_demonstrations(env, model, expert, num_episodes=20, max_steps=H)
    res = mj.fit(mdp, demos, horizon=H, discount=gamma, steps=100, learning_rate=0.1)
    assert np.asarray(res.params)[1] > np.asarray(res.params)[0]  # the goal is worth more
    learned = np.asarray(mj.value_iteration(mdp, res.reward, horizon=H, discount=gamma).policy)
    ev = tt.evaluate(env, model, learned, num_episodes=100, seed=1000, max_steps=H, success_reward=1.0)
    rnd = tt.evaluate(env, model, np.full((16, 4), 0.25), num_episodes=100, seed=1000, max_steps=H, success_reward=1.0)
    assert ev["success"] > 0.5 > 0.1 > rnd["success"]

    env = gym.make("Taxi-v4")
    model = tt.toy_text_model(env)
    H = 30
    mdp = mj.SparseMDP.from_dense(model.mdp)
    expert = np.asarray(mj.value_iteration(mdp, model.reward, horizon=H).policy)
    demos = tt.record_demonstrations(env, model, expert, num_episodes=10, max_steps=H)
    res = mj.fit(mdp, demos, horizon=H, steps=60, learning_rate=0.1)
    learned = np.asarray(mj.value_iteration(mdp, res.reward, horizon=H).policy)
    ev = tt.evaluate(env, model, learned, num_episodes=20, seed=1000, max_steps=H, success_reward=20.0)
    assert ev["success"] == 1.0
