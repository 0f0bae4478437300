"""Objectworld (Levine et al. 2011) and binaryworld (Wulfmeier et al. 2016): definitions checked
against brute-force loops, EVD under the true reward, and a tiny run of the benchmark script."""

from __future__ import annotations

import itertools
import math
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_jax as mj
from maxent_jax.envs.binaryworld import binaryworld, binaryworld_from_grid
from maxent_jax.envs.objectworld import MOVES, objectworld, objectworld_from_objects

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def brute_grid_transitions(n, determinism):
    """P[s, a, s'] by walking every cell and action (independent of grid_successors)."""
    P = np.zeros((n * n, 5, n * n))
    for y, x in itertools.product(range(n), range(n)):
        s = y * n + x
        for a in range(5):
            for m, (dx, dy) in enumerate(MOVES):
                p = determinism if m == a else (1 - determinism) / 4
                nx, ny = x + dx, y + dy
                if not (0 <= nx < n and 0 <= ny < n):
                    nx, ny = x, y
                P[s, a, ny * n + nx] += p
    return P


@pytest.mark.parametrize("det", [0.7, 1.0])
def test_grid_dynamics_match_brute_force(det):
    env = objectworld(4, num_objects=3, determinism=det, seed=1)
    np.testing.assert_allclose(env.transitions, brute_grid_transitions(4, det), atol=1e-12)
    np.testing.assert_allclose(env.transitions.sum(-1), 1.0)
    # The sparse MDP and the dense one agree.
    sp, de = env.to_mdp(sparse=True), env.to_mdp(sparse=False)
    np.testing.assert_allclose(np.asarray(sp.to_dense().transitions), np.asarray(de.transitions), atol=1e-6)


def test_objectworld_reward_and_features_match_brute_force():
    n = 9
    objects = np.array([[1, 1, 0, 1], [3, 1, 1, 0], [7, 7, 0, 0], [5, 4, 1, 1], [0, 8, 1, 0]])
    env = objectworld_from_objects(n, objects, num_colours=2)
    cont = objectworld_from_objects(n, objects, num_colours=2, feature_type="continuous")
    for y, x in itertools.product(range(n), range(n)):
        s = y * n + x
        dist = lambda colour, col: min(  # noqa: E731
            [math.hypot(x - ox, y - oy) for ox, oy, o, i in objects if (o, i)[col] == colour] or [math.sqrt(2) * n]
        )
        d_out = [dist(c, 0) for c in range(2)]
        d_in = [dist(c, 1) for c in range(2)]
        expect = 1.0 if (d_out[0] < 3 and d_out[1] < 2) else (-1.0 if d_out[0] < 3 else 0.0)
        assert env.reward[s] == expect, (x, y)
        np.testing.assert_allclose(cont.features[s], d_out + d_in, atol=1e-12)
        disc = [float(d_out[c] < d) for c in range(2) for d in range(1, n)]
        disc += [float(d_in[c] < d) for c in range(2) for d in range(1, n)]
        np.testing.assert_array_equal(env.features[s], disc)
    assert env.features.shape == (n * n, 2 * 2 * (n - 1))
    assert set(np.unique(env.reward)) == {-1.0, 0.0, 1.0}


def test_objectworld_random_placement_and_errors():
    env = objectworld(8, num_objects=20, num_colours=3, seed=3)
    obj = env.info["objects"]
    assert obj.shape == (20, 4) and len({(x, y) for x, y, _, _ in obj}) == 20
    assert env.features.shape == (64, 2 * 3 * 7)
    np.testing.assert_allclose(env.initial.sum(), 1.0)
    with pytest.raises(ValueError, match="num_objects"):
        objectworld(3, num_objects=10)
    with pytest.raises(ValueError, match="feature_type"):
        objectworld(4, num_objects=2, feature_type="rgb")
    with pytest.raises(ValueError, match="share a cell"):
        objectworld_from_objects(4, np.array([[1, 1, 0, 0], [1, 1, 1, 1]]))
    with pytest.raises(ValueError, match="colours"):
        objectworld_from_objects(4, np.array([[1, 1, 2, 0]]), num_colours=2)
    with pytest.raises(ValueError, match="determinism"):
        objectworld(4, num_objects=2, determinism=1.5)


def test_binaryworld_matches_brute_force():
    rng = np.random.default_rng(0)
    n = 7
    blue = rng.random((n, n)) < 0.5
    env = binaryworld_from_grid(blue)
    for y, x in itertools.product(range(n), range(n)):
        s = y * n + x
        window = [
            bool(blue[y + dy, x + dx]) if (0 <= y + dy < n and 0 <= x + dx < n) else False
            for dy in (-1, 0, 1)
            for dx in (-1, 0, 1)
        ]
        np.testing.assert_array_equal(env.features[s], np.asarray(window, float))
        k = sum(window)
        assert env.reward[s] == (1.0 if k == 4 else -1.0 if k == 5 else 0.0)
    # The reward is not linear in the features: no least-squares fit reproduces it.
    F = np.c_[env.features, np.ones(n * n)]
    w, *_ = np.linalg.lstsq(F, env.reward, rcond=None)
    assert np.abs(F @ w - env.reward).max() > 0.5
    assert binaryworld(6, seed=1).features.shape == (36, 9)
    with pytest.raises(ValueError, match="square"):
        binaryworld_from_grid(np.zeros((3, 4), bool))
    with pytest.raises(ValueError, match="p_blue"):
        binaryworld(4, p_blue=2.0)


def brute_evd(P, true_r, learned_r, gamma, d0):
    """EVD by exact linear solves (NumPy): V*(true) - V^{π_learned}(true) from d0."""
    S, A, _ = P.shape

    def optimal(r):
        v = np.zeros(S)
        for _ in range(2000):
            q = r[:, None] + gamma * P @ v
            v = q.max(1)
        return np.argmax(q, 1)

    def value(pi, r):
        Ppi = P[np.arange(S), pi]
        return np.linalg.solve(np.eye(S) - gamma * Ppi, r)

    return d0 @ value(optimal(true_r), true_r) - d0 @ value(optimal(learned_r), true_r)


def test_evd_matches_brute_force_and_learning_reduces_it(x64):
    env = objectworld(6, num_objects=8, seed=2)
    mdp = env.to_mdp()
    true_r = jnp.asarray(env.reward)
    P = env.transitions
    rng = np.random.default_rng(0)
    other = rng.normal(size=env.num_states)
    for learned in (env.reward, other, np.zeros(env.num_states)):
        evd = float(mj.expected_value_difference(mdp, true_r, jnp.asarray(learned), horizon=None, discount=0.9))
        ref = brute_evd(P, env.reward, learned, 0.9, env.initial)
        assert evd == pytest.approx(ref, rel=1e-5, abs=1e-5)  # value iteration stops at tol 1e-6
        assert evd >= -1e-9
    # Learning from demonstrations of the optimal policy lowers the EVD of the zero reward.
    expert = mj.value_iteration(mdp, true_r, horizon=None, discount=0.9).policy
    demos = mj.sample_demonstrations(
        jax.random.PRNGKey(0), mdp, jnp.broadcast_to(expert, (10,) + expert.shape), num_trajectories=128
    )
    res = mj.fit(mdp, demos, horizon=None, discount=0.9, learning_rate=0.05, steps=100, l2=1e-3)
    zero = float(mj.expected_value_difference(mdp, true_r, jnp.zeros_like(true_r), horizon=None, discount=0.9))
    learned = float(mj.expected_value_difference(mdp, true_r, res.reward, horizon=None, discount=0.9))
    assert zero > 0.5
    assert learned < 0.5 * zero


def test_benchmark_script_tiny(tmp_path):
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    try:
        import irl_benchmarks
    finally:
        sys.path.pop(0)
    out = tmp_path / "img"
    rc = irl_benchmarks.main(
        [
            "--worlds-kind",
            "binaryworld",
            "--size",
            "4",
            "--worlds",
            "1",
            "--demos",
            "3",
            "--steps",
            "3",
            "--out",
            str(out),
            "--json",
            str(tmp_path / "rows.json"),
        ]
    )
    assert rc == 0
    assert (out / "irl_benchmarks_binaryworld.png").stat().st_size > 1000
