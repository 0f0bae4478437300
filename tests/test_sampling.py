"""sample_demonstrations(..., goal=): trajectories that stop at their goal.

The reference is exhaustive: on a tiny deterministic MDP every path to the goal of at most T moves
is enumerated, and the route sampler's law (maxent_jax.routing.drivers._sample_boltzmann_routes:
P(route) ∝ exp(Σ rewards) over the routes of <= T moves that end at the goal, drawn by stepping
the goal-conditioned ziebart2008 policy) is compared with the sampled frequencies.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj

S, A, T = 4, 2, 4


def _line():
    """4 states on a line; action 0 steps left, 1 steps right (clipped at the ends)."""
    P = np.zeros((S, A, S))
    for s in range(S):
        P[s, 0, max(s - 1, 0)] = 1.0
        P[s, 1, min(s + 1, S - 1)] = 1.0
    init = np.zeros(S)
    init[0] = 1.0
    return mj.TabularMDP(P, init)


def _route_law(P, r, start, goal):
    """Every action sequence of <= T moves from start that first reaches goal at its end, with
    weight exp(Σ r(s_t, a_t)): the route sampler's P(route) ∝ exp(reward)."""
    law = {}
    for L in range(1, T + 1):
        for acts in itertools.product(range(A), repeat=L):
            s, path, w, ok = start, [start], 0.0, True
            for t, a in enumerate(acts):
                if s == goal:
                    ok = False
                    break
                w += r[s, a]
                s = int(np.argmax(P[s, a]))
                path.append(s)
            if ok and s == goal and goal not in path[:-1]:
                law[tuple(path)] = law.get(tuple(path), 0.0) + np.exp(w)
    z = sum(law.values())
    return {k: v / z for k, v in law.items()}


def test_goal_stops_trajectories_and_matches_the_route_law():
    mdp = _line()
    rng = np.random.default_rng(0)
    r = rng.normal(size=(S, A))
    goal = 2
    sv = mj.soft_value_iteration(mdp, jnp.asarray(r), horizon=T, method="ziebart2008", boundary="goal", goal=goal)
    N = 4000
    demos = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, sv.policy, num_trajectories=N, goal=goal)
    assert demos.goals is None  # an int goal: the MDP with that goal terminal scores them
    states, lengths = np.asarray(demos.states), np.asarray(demos.lengths)
    # each trajectory stops where it first reaches the goal, and then stays there
    for s, L in zip(states, lengths):
        assert s[L] == goal and goal not in s[:L].tolist() and np.all(s[L:] == goal)
    law = _route_law(np.asarray(mdp.transitions), r, 0, goal)
    counts = {}
    for s, L in zip(states, lengths):
        counts[tuple(s[: L + 1].tolist())] = counts.get(tuple(s[: L + 1].tolist()), 0) + 1
    assert set(counts) <= set(law)
    for path, p in law.items():
        se = np.sqrt(p * (1 - p) / N)
        assert abs(counts.get(path, 0) / N - p) < 4 * se + 1e-3, path
    # the same demonstrations are valid on the MDP whose terminal state is the goal
    mj.Demonstrations(demos.states, demos.actions, demos.lengths).validate(
        mdp.replace(terminal=jnp.arange(S) == goal), horizon=T
    )
    # without goal= the uniform policy at the goal runs past it
    past = mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, sv.policy, num_trajectories=200)
    assert np.all(np.asarray(past.lengths) == T)


def test_per_trajectory_goals_carry_goals_and_policies():
    mdp = _line()
    r = jnp.asarray(np.random.default_rng(1).normal(size=(S, A)))
    goals = np.array([1, 3, 2, 3, 1, 2])
    sv = mj.soft_value_iteration(mdp, r, horizon=T, boundary="goal", goal=jnp.asarray(goals))
    assert sv.policy.shape == (6, T, S, A)
    demos = mj.sample_demonstrations(jax.random.PRNGKey(2), mdp, sv.policy, num_trajectories=6, goal=goals)
    np.testing.assert_array_equal(demos.goals, goals)
    for s, L, g in zip(np.asarray(demos.states), np.asarray(demos.lengths), goals):
        assert s[L] == g and g not in s[:L].tolist()
    demos.validate(mdp, horizon=T)  # goals absorb: nothing runs past its goal
    ll = mj.log_likelihood(mdp, r, demos, horizon=T, boundary="goal")
    assert np.isfinite(float(ll))
    # a shared policy with per-trajectory goals
    shared = mj.sample_demonstrations(jax.random.PRNGKey(3), mdp, sv.policy[0], num_trajectories=6, goal=goals)
    for s, L, g in zip(np.asarray(shared.states), np.asarray(shared.lengths), goals):
        assert g not in s[:L].tolist() and (L == T or s[L] == g)


def test_goal_bad_input():
    mdp = _line()
    pol = mj.soft_value_iteration(mdp, jnp.zeros(S), horizon=T).policy
    kw = dict(num_trajectories=3)
    with pytest.raises(ValueError, match=r"goal = 7 is out of range \[0, 4\)"):
        mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, goal=7, **kw)
    with pytest.raises(ValueError, match=r"goal\[1\] = -1 is out of range"):
        mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, goal=np.array([0, -1, 2]), **kw)
    with pytest.raises(ValueError, match="N = num_trajectories = 3"):
        mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, goal=np.array([0, 1]), **kw)
    with pytest.raises(ValueError, match="int or an int array"):
        mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, pol, goal=1.5, **kw)
    with pytest.raises(ValueError, match=r"per-trajectory policy \[N, T, S, A\]"):
        mj.sample_demonstrations(jax.random.PRNGKey(0), mdp, jnp.stack([pol] * 2), goal=np.array([0, 1, 2]), **kw)
