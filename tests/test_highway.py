"""highway-env TTC MDPs: dynamics and rewards against highway-env's definitions, batching, IRL, driving."""

from __future__ import annotations

import itertools
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from maxent_jax.envs import highway as hw
from maxent_jax.experiments import highway as exp

ROOT = pathlib.Path(__file__).resolve().parents[1]
W_TRUE = np.array([-1.0, 0.1, 0.4, 0.0])  # highway-fast-v0's collision, right lane, speed, lane change


def _random_grid(rng, V=3, L=3, T=10):
    return rng.choice([0.0, 0.0, 0.0, 0.5, 1.0], size=(V, L, T))


def _ref_successor(h, i, j, a, V, L, T):
    """highway-env's transition_model, rewritten from its docstring (not called)."""
    j2 = min(j + 1, T - 1)
    if a == hw.LANE_LEFT:
        return h, max(i - 1, 0), j2
    if a == hw.LANE_RIGHT:
        return h, min(i + 1, L - 1), j2
    if a == hw.FASTER and j == 0:
        return min(h + 1, V - 1), i, j2
    if a == hw.SLOWER and j == 0:
        return max(h - 1, 0), i, j2
    return h, i, j2


def test_ttc_arrays_dynamics_features_mask():
    rng = np.random.default_rng(0)
    V, L, T = 3, 4, 6
    grid = _random_grid(rng, V, L, T)
    arr = hw.ttc_arrays(grid, 1, 2, discount=0.9)
    assert arr.state == np.ravel_multi_index((1, 2, 0), grid.shape)
    for h, i, j in itertools.product(range(V), range(L), range(T)):
        s = np.ravel_multi_index((h, i, j), grid.shape)
        term = (grid[h, i, j] == 1 and j > 0) or j == T - 1
        assert arr.terminal[s] == term
        if term:
            assert np.all(arr.features[s] == 0)
            continue
        idle = _ref_successor(h, i, j, hw.IDLE, V, L, T)
        for a in range(5):
            nxt = _ref_successor(h, i, j, a, V, L, T)
            s2 = np.ravel_multi_index(nxt, grid.shape)
            assert arr.successors[s, a] == s2
            assert arr.action_mask[s, a] == (a == hw.IDLE or nxt != idle)
            t2 = (grid[nxt] == 1 and nxt[2] > 0) or nxt[2] == T - 1
            phi = lambda c: np.array([grid[c], c[1] / (L - 1), c[0] / (V - 1)])  # noqa: E731
            want = phi((h, i, j)) + (0.9 * phi(nxt) if t2 else 0.0)
            np.testing.assert_allclose(arr.features[s, a, :3], want)
            assert arr.features[s, a, 3] == float(a in (0, 2) and nxt[1] != i)


@pytest.mark.parametrize("discount", [1.0, 0.8])
def test_values_equal_brute_force_over_highway_finite_mdp(discount):
    """Hard value iteration on our SparseMDP = the best action sequence of highway-env's finite MDP
    (state reward + action reward at every step, the terminal cell's reward collected once)."""
    rng = np.random.default_rng(1)
    V, L, T = 3, 3, 5
    w = np.array([-1.0, 0.1, 0.4, -0.05])
    for trial in range(3):
        grid = _random_grid(rng, V, L, T)
        grid[:, :, 0] = 0.0
        h0, i0 = int(rng.integers(V)), int(rng.integers(L))
        mdp = hw.arrays_to_mdp(hw.ttc_arrays(grid, h0, i0, discount=discount))
        vals = mj.value_iteration(
            mdp, mdp.features @ jnp.asarray(w, mdp.features.dtype), horizon=T - 1, discount=discount
        )
        s0 = np.ravel_multi_index((h0, i0, 0), grid.shape)

        def state_reward(c):
            return w[0] * grid[c] + w[1] * c[1] / (L - 1) + w[2] * c[0] / (V - 1)

        best = -np.inf
        for seq in itertools.product(range(5), repeat=T):
            c, total = (h0, i0, 0), 0.0
            for t, a in enumerate(seq):
                total += discount**t * (state_reward(c) + (w[3] if a in (0, 2) else 0.0))
                if (grid[c] == 1 and c[2] > 0) or c[2] == T - 1:
                    break
                c = _ref_successor(*c, a, V, L, T)
            best = max(best, total)
        np.testing.assert_allclose(float(vals.v[0, s0]), best, rtol=1e-5, atol=1e-5)


def test_live_mdp_matches_simulator():
    env = exp.make_env(duration=3)
    env.reset(seed=3)
    u = env.unwrapped
    from highway_env.envs.common.finite_mdp import compute_ttc_grid

    for _ in range(3):
        step = hw.ttc_mdp(env)
        np.testing.assert_array_equal(step.grid, compute_ttc_grid(u, 1.0, 10.0))
        assert step.state == np.ravel_multi_index((u.vehicle.speed_index, u.vehicle.lane_index[2], 0), step.grid.shape)
        assert step.mdp.num_states == 90 and hw.planning_horizon(step) == 9
        valid = set(np.flatnonzero(np.asarray(step.mdp.mask[step.state])).tolist())
        assert valid == set(u.action_type.get_available_actions())
        _, _, term, trunc, _ = env.step(hw.plan_action(step, W_TRUE))
        if term or trunc:
            break
    np.testing.assert_array_equal(hw.reward_weights(env), W_TRUE)
    env.close()


def test_pad_and_stack_keep_likelihoods(x64):
    rng = np.random.default_rng(2)
    small = hw.arrays_to_mdp(hw.ttc_arrays(_random_grid(rng, 3, 2, 6), 0, 1))
    big = hw.arrays_to_mdp(hw.ttc_arrays(_random_grid(rng, 3, 4, 6), 2, 0))
    theta = jnp.asarray([-2.0, 0.5, 1.0, -0.3])
    demos = [mj.Demonstrations([[int(np.argmax(m.initial)), 0]], [[hw.IDLE]]) for m in (small, big)]
    demos = [
        d.replace(states=d.states.at[0, 1].set(int(m.successors[d.states[0, 0], hw.IDLE, 0])))
        for d, m in zip(demos, (small, big))
    ]
    direct = [float(mj.log_likelihood(m, m.features @ theta, d, horizon=5)) for m, d in zip((small, big), demos)]
    padded = hw.pad_mdp(small, big.num_states)
    assert padded.num_states == big.num_states
    np.testing.assert_allclose(
        float(mj.log_likelihood(padded, padded.features @ theta, demos[0], horizon=5)), direct[0], rtol=1e-10
    )
    batch = hw.stack_mdps([small, big])
    dbatch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *demos)
    ll = float(exp.batch_log_likelihood(theta, batch, dbatch, horizon=5))
    assert batch.features.dtype == jnp.float64
    np.testing.assert_allclose(ll, np.mean(direct), rtol=1e-10)
    with pytest.raises(ValueError, match="pad"):
        hw.pad_mdp(big, small.num_states)


def _synthetic_batch(rng, theta, n, *, discount=0.8):
    """n random TTC MDPs with one action each sampled from the soft-optimal policy of theta."""
    arrs = [
        hw.ttc_arrays(_random_grid(rng), int(rng.integers(3)), int(rng.integers(3)), discount=discount)
        for _ in range(n)
    ]
    mdps = hw.stack_mdps([hw.arrays_to_mdp(a) for a in arrs])
    theta = jnp.asarray(theta, mdps.features.dtype)
    policy = jax.jit(
        jax.vmap(lambda m: mj.soft_value_iteration(m, m.features @ theta, horizon=9, discount=discount).policy[0])
    )(mdps)
    policy = np.asarray(policy, dtype=np.float64)
    demos = []
    for k, arr in enumerate(arrs):
        p = policy[k, arr.state]
        a = int(rng.choice(5, p=p / p.sum()))
        demos.append(mj.Demonstrations([[arr.state, int(arr.successors[arr.state, a])]], [[a]]))
    return mdps, jax.tree_util.tree_map(lambda *x: jnp.stack(x), *demos)


def test_batch_gradient_matches_finite_differences(x64):
    rng = np.random.default_rng(4)
    theta0 = np.array([-3.0, 1.0, 2.0, -0.5])
    mdps, demos = _synthetic_batch(rng, theta0, 6)
    f = jax.jit(lambda t: exp.batch_log_likelihood(t, mdps, demos, horizon=9, discount=0.8))
    t = jnp.asarray([-1.0, 0.3, 0.7, 0.2])
    g = np.asarray(jax.grad(f)(t))
    eps = 1e-6
    fd = [(float(f(t.at[k].add(eps))) - float(f(t.at[k].add(-eps)))) / (2 * eps) for k in range(4)]
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)
    # deterministic MDPs: Ziebart 2008's backup gives the causal likelihood
    z = exp.batch_log_likelihood(t, mdps, demos, horizon=9, discount=0.8, method="ziebart2008")
    np.testing.assert_allclose(float(z), float(f(t)), rtol=1e-10)


@pytest.mark.llvm_optimized  # 150 MDPs x 150 Adam steps: running, not compiling, dominates
def test_fit_weights_recovers_planted_weights():
    rng = np.random.default_rng(5)
    theta_star = np.array([-4.0, 1.0, 2.0, -1.0])
    mdps, demos = _synthetic_batch(rng, theta_star, 150)
    theta, losses = exp.fit_weights(mdps, demos, horizon=9, discount=0.8, steps=150, learning_rate=0.15)
    theta = np.asarray(theta)
    assert float(losses[-1]) < float(losses[0])
    ll_fit = float(exp.batch_log_likelihood(jnp.asarray(theta), mdps, demos, horizon=9, discount=0.8))
    ll_star = float(
        exp.batch_log_likelihood(jnp.asarray(theta_star, theta.dtype), mdps, demos, horizon=9, discount=0.8)
    )
    assert ll_fit >= ll_star - 1e-4  # the maximiser is at least as likely as the truth
    assert exp.cosine(theta, theta_star) > 0.95, theta
    np.testing.assert_array_equal(np.sign(theta), np.sign(theta_star))


def test_greedy_action_tie_breaks_to_idle():
    mask = np.ones(5, bool)
    assert hw.greedy_action(np.array([1.0, 1.0, 0.0, 0.0, 0.0]), mask) == hw.IDLE
    assert hw.greedy_action(np.array([1.0, 0.5, 1.0, 0.0, 0.0]), mask) == 0
    mask[0] = False
    assert hw.greedy_action(np.array([9.0, 0.5, 1.0, 0.0, 0.0]), mask) == 2


def test_bad_inputs_raise():
    import gymnasium as gym

    with pytest.raises(ValueError, match="highway-env"):
        hw.ttc_mdp(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="grid"):
        hw.ttc_arrays(np.zeros((3, 3)), 0, 0)
    with pytest.raises(ValueError, match="outside the grid"):
        hw.ttc_arrays(np.zeros((3, 3, 4)), 3, 0)
    with pytest.raises(ValueError, match="weights"):
        hw.reward_policy([1.0, 2.0])
    with pytest.raises(ValueError, match="policies"):
        exp.run(policies=("expert", "oracle"))


def test_drive_records_consistent_episode():
    env = exp.make_env(duration=4)
    rec = hw.drive(env, hw.reward_policy(W_TRUE, discount=0.8), seed=7, discount=0.8)
    n = len(rec.actions)
    assert 1 <= n <= 4 and len(rec.steps) == len(rec.rewards) == len(rec.speeds) == n
    m = hw.episode_metrics(rec, num_lanes=3)
    np.testing.assert_allclose(m["return"], rec.rewards.sum())
    assert 0 <= m["right_lane_share"] <= 1 and m["steps"] == n
    again = hw.drive(env, hw.reward_policy(W_TRUE, discount=0.8), seed=7, discount=0.8)
    np.testing.assert_array_equal(again.actions, rec.actions)  # env.reset(seed) makes it repeatable
    np.testing.assert_array_equal(again.rewards, rec.rewards)
    idle = hw.drive(env, hw.idle_policy, seed=7, max_steps=2)
    assert idle.actions.tolist() == [hw.IDLE] * len(idle.actions)
    s, a = hw.step_demonstration(rec.steps[0], rec.actions[0])
    mj.Demonstrations([s], [a]).validate(rec.steps[0].mdp)
    env.close()


@pytest.mark.slow
def test_experiment_main_end_to_end(tmp_path):
    out = tmp_path / "hw.json"
    rc = exp.main(
        [
            "--train-episodes",
            "2",
            "--eval-episodes",
            "2",
            "--duration",
            "5",
            "--steps",
            "60",
            "--policies",
            "expert,learned,idle",
            "--no-progress",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["decisions"] >= 2 and res["num_states"] == 90 and res["horizon"] == 9
    assert np.all(np.isfinite(res["learned_weights"]))
    assert res["loss_first_last"][1] < res["loss_first_last"][0]
    assert set(res["results"]) == {"expert", "learned", "idle"}
    for r in res["results"].values():
        assert r["episodes"] == 2 and 0 <= r["crashed"] <= 1
