"""The thesis' intersection MDP, its simulator, the learned agents and the experiment/CLI.

References are independent of the code under test: transition rules written out per state,
absorbing-chain algebra for expected arrival times, a NumPy soft Bellman recursion for the
causal log-likelihood with finite differences for its gradient.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from conftest import llvm_level

from maxent_jax.envs import intersection as ix
from maxent_jax.experiments import intersection as exp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A short intersection with a faster light (mean red wait 20 steps) so fits take seconds.
SMALL = ix.IntersectionConfig(route_length_m=30.0, light_m=20.0, view_distance_m=8.0, p_stay=0.95)
SMALL_UNSEEN = ix.IntersectionConfig(route_length_m=36.0, light_m=24.0, view_distance_m=6.0, p_stay=0.95)
HORIZON = 120


def test_thesis_constants():
    c = ix.SCENARIO_1
    assert c.step_m == pytest.approx(1.0)  # 30 km/h for 0.12 s
    assert (c.speed_kmh, c.dt_s, c.p_stay, c.p_red_on_view) == (30.0, 0.12, 0.99, 0.5)
    for config, drop in ((ix.SCENARIO_1, 0.010), (ix.SCENARIO_2, 0.011)):
        env = ix.intersection(config)
        d = env.features[:, env.feature_names.index("distance")]
        assert np.array_equal(d, np.round(d, 3))
        assert d.min() == 0.0 and d.max() == 1.0
        by_cell = np.array([d[env.cell == c][0] for c in range(env.num_cells + 1)])
        steps = -np.diff(by_cell)
        assert np.all(np.abs(steps - drop) <= 0.0015)  # the thesis: 0.009 - 0.011 per step
        red = env.features[:, env.feature_names.index("red")]
        np.testing.assert_array_equal(red, (env.phase == ix.RED).astype(float))
    assert ix.THESIS_WEIGHTS == (6.25, -138.11)


@pytest.mark.parametrize("config", [ix.SCENARIO_1, SMALL])
def test_transitions_follow_the_rules(config):
    env = ix.intersection(config)
    P = env.transitions
    np.testing.assert_allclose(P.sum(-1), 1.0)
    v, k, n = env.view_cell, env.stop_cell, env.num_cells
    p = config.p_stay
    for s in range(env.num_states):
        i, ph = int(env.cell[s]), int(env.phase[s])
        for a, nxt in ((ix.DRIVE, i + 1), (ix.BRAKE, i)):
            if i == n:
                expect = {(i, ph): 1.0}
            elif not v <= nxt <= k:
                expect = {(nxt, ix.NONE): 1.0}
            elif ph == ix.NONE:
                expect = {(nxt, ix.RED): 0.5, (nxt, ix.GREEN): 0.5}
            else:
                other = ix.GREEN if ph == ix.RED else ix.RED
                expect = {(nxt, ph): p, (nxt, other): 1 - p}
            got = {(int(env.cell[t]), int(env.phase[t])): P[s, a, t] for t in np.flatnonzero(P[s, a])}
            assert got.keys() == expect.keys(), (s, a)
            for key in expect:
                assert got[key] == pytest.approx(expect[key])
    assert env.terminal.sum() == 1 and env.cell[env.terminal][0] == n
    assert env.initial[env.state(0)] == 1.0
    # The sparse MDP equals the dense one.
    np.testing.assert_allclose(np.asarray(env.to_mdp().to_dense().transitions), P, atol=1e-6)


def absorbing_steps(env, policy):
    """Expected decisions until the destination from the start, by the fundamental matrix."""
    P = np.einsum("sa,sat->st", policy, env.transitions)
    live = ~env.terminal
    Q = P[np.ix_(live, live)]
    t = np.linalg.solve(np.eye(live.sum()) - Q, np.ones(live.sum()))
    return t[np.flatnonzero(live).tolist().index(env.state(0))]


def test_rollout_matches_exact_chain():
    env = ix.intersection(SMALL)
    expert = ix.expert_policy(env)
    ro = ix.rollout(env, expert, num_runs=4000, max_steps=2000, seed=0)
    assert ro.arrived.all() and ro.violations.sum() == 0
    exact = absorbing_steps(env, expert) * SMALL.dt_s
    se = ro.arrival_time_s.std() / np.sqrt(ro.arrival_time_s.size)
    assert abs(ro.arrival_time_s.mean() - exact) < 4 * se
    # Always driving: 30 steps, and a violation exactly when the light is red at the stop cell.
    drive = np.zeros_like(expert)
    drive[:, ix.DRIVE] = 1
    ro = ix.rollout(env, drive, num_runs=4000, max_steps=100, seed=1)
    assert np.all(ro.arrival_time_s == pytest.approx(env.num_cells * SMALL.dt_s))
    assert ro.stops.sum() == 0
    d = np.zeros(env.num_states)
    d[env.state(0)] = 1.0
    for _ in range(env.stop_cell):
        d = d @ env.transitions[:, ix.DRIVE]
    p_red = d[env.state(env.stop_cell, ix.RED)]
    assert p_red == pytest.approx(0.5)  # symmetric light: red half the time
    assert abs(ro.violations.mean() - p_red) < 4 * np.sqrt(p_red * (1 - p_red) / 4000)


def test_first_view_demonstrations_brake_only_where_red_is_first_seen():
    env = ix.intersection(ix.SCENARIO_1)
    demos, ro = exp.demonstrations(env, num=199, horizon=400, seed=1)
    assert demos.num_trajectories == 199
    red = [c for c, s in zip(ro.brake_cells, ro.saw_red) if s]
    assert 70 < len(red) < 130  # about half, as the thesis' 98 of 199
    assert all(set(c.tolist()) == {env.view_cell} for c in red)
    _, ro2 = exp.demonstrations(env, num=199, horizon=400, seed=1, brake_from="several")
    cells = set(np.concatenate(ro2.brake_cells).tolist())
    assert len(cells) > 5 and env.view_cell in cells  # the expert brakes from several distances


def test_lookahead_matches_brute_force():
    env = ix.intersection(SMALL, feature_names=("red", "distance", "red_gap"))
    rng = np.random.default_rng(0)
    for _ in range(5):
        w = rng.normal(size=3) * 5
        pol = exp.lookahead_policy(env, w)
        for s in range(env.num_states):
            value = [
                sum(env.transitions[s, a, t] * float(env.features[t] @ w) for t in range(env.num_states))
                for a in range(2)
            ]
            if abs(value[0] - value[1]) > 1e-9:
                assert pol[s, int(np.argmax(value))] == 1.0


@pytest.mark.parametrize("config", [ix.SCENARIO_1, ix.SCENARIO_2])
def test_thesis_weights_drive_to_the_light_and_wait(config):
    env = ix.intersection(config)
    pol = exp.lookahead_policy(env, ix.THESIS_WEIGHTS)
    assert ix.brake_profile(env, pol)["red_brake_cells"] == [env.stop_cell]
    assert not pol[env.phase != ix.RED, ix.BRAKE].any()  # never brakes at green or with no light
    ro = ix.rollout(env, pol, num_runs=500, max_steps=3000, seed=2)
    assert ro.violations.sum() == 0 and ro.arrived.all()


def numpy_causal_loglik(env, w, demos, horizon):
    """Mean Σ_t log π_t(a_t|s_t) by a plain NumPy soft Bellman recursion (fixed boundary)."""
    r = env.features @ w
    v = np.zeros(env.num_states)
    logpi = np.zeros((horizon, env.num_states, 2))
    for t in reversed(range(horizon)):
        q = r[:, None] + env.transitions @ v
        m = q.max(1, keepdims=True)
        vt = (m + np.log(np.exp(q - m).sum(1, keepdims=True)))[:, 0]
        logpi[t] = q - vt[:, None]
        v = np.where(env.terminal, 0.0, vt)
    S, A = np.asarray(demos.states), np.asarray(demos.actions)
    mask = np.asarray(demos.step_mask)
    t = np.arange(A.shape[1])[None]
    return float((logpi[t, S[:, :-1], A] * mask).sum() / S.shape[0])


# One worker runs every test of the module fixture small_fits (~15-20 s to set up), not each
# worker its own copy: --dist loadgroup (pyproject.toml).
@pytest.fixture(scope="module")
def small_fits():
    env = ix.intersection(SMALL)
    demos, _ = exp.demonstrations(env, num=120, horizon=HORIZON, seed=3)
    with llvm_level(1):  # 250-step fits at this horizon: running, not compiling, dominates
        fits = {m: exp.learn(env, demos, method=m, horizon=HORIZON, steps=250, learning_rate=0.1) for m in exp.METHODS}
    return env, demos, fits


@pytest.mark.xdist_group("small_fits")
def test_learned_weights_signs_and_likelihood(small_fits):
    env, demos, fits = small_fits
    for method, fit in fits.items():
        w_red, w_dist = fit["weights"]
        assert w_red > 0 and w_dist < 0, (method, fit["weights"])  # the thesis' signs
    w = fits["causal"]["weights"]
    ll = numpy_causal_loglik(env, w, demos, HORIZON)
    assert ll == pytest.approx(fits["causal"]["log_likelihood"], rel=1e-4, abs=1e-3)
    # Stationary point of the NumPy likelihood (central differences).
    for k in range(2):
        e = np.zeros(2)
        e[k] = 1e-3
        g = (numpy_causal_loglik(env, w + e, demos, HORIZON) - numpy_causal_loglik(env, w - e, demos, HORIZON)) / 2e-3
        assert abs(g) < 0.05, (k, g)
    # Standard errors: the inverse of minus the central-difference Hessian of the NumPy total
    # log-likelihood (N times the mean; step 1e-2, truncation ~1e-4 relative; the library's
    # Hessian is float32 over N·T = 14400 steps, so 1e-2).
    N, h = demos.num_trajectories, 1e-2
    f = lambda x: N * numpy_causal_loglik(env, x, demos, HORIZON)  # noqa: E731
    E = np.eye(2) * h
    H = np.array(
        [
            [
                (f(w + E[i] + E[j]) - f(w + E[i] - E[j]) - f(w - E[i] + E[j]) + f(w - E[i] - E[j])) / (4 * h * h)
                for j in range(2)
            ]
            for i in range(2)
        ]
    )
    se = fits["causal"]["standard_errors"]
    np.testing.assert_allclose(se, np.sqrt(np.diag(np.linalg.inv(-H))), rtol=1e-2)


@pytest.mark.xdist_group("small_fits")
@pytest.mark.parametrize("config", [SMALL, SMALL_UNSEEN])
def test_learned_agents_never_cross_on_red(small_fits, config):
    _, _, fits = small_fits
    env = ix.intersection(config)
    checked = {}
    for method, fit in fits.items():
        checked[f"{method}/lookahead"] = exp.lookahead_policy(env, fit["weights"])
    checked["causal/planner"] = exp.planner_policy(env, fits["causal"]["weights"], horizon=HORIZON)
    for name, pol in checked.items():
        # The thesis' finding: drive on to the last position before the light, wait there.
        assert ix.brake_profile(env, pol)["red_brake_cells"] == [env.stop_cell], name
        ro = ix.rollout(env, pol, num_runs=1000, max_steps=600, seed=4)
        assert ro.violations.sum() == 0, name
        assert ro.arrived.mean() > 0.99, name
        assert ro.saw_red.mean() > 0.4, name  # many runs did meet a red light


def test_red_gap_feature_and_varied_demos_make_the_agent_brake_at_once():
    env = ix.intersection(SMALL, feature_names=("red", "distance", "red_gap"))
    demos, _ = exp.demonstrations(env, num=120, horizon=HORIZON, seed=5, brake_from="several")
    fit = exp.learn(
        env, demos, method="causal", horizon=HORIZON, steps=250, learning_rate=0.1, starts=[(1.0, -1.0, 0.0)]
    )
    assert fit["weights"][2] > 0  # prefers being far from the light while it is red
    for name, pol in (
        ("lookahead", exp.lookahead_policy(env, fit["weights"])),
        ("planner", exp.planner_policy(env, fit["weights"], horizon=HORIZON)),
    ):
        cells = ix.brake_profile(env, pol)["red_brake_cells"]
        assert cells == list(range(env.view_cell, env.stop_cell + 1)), (name, cells)
        assert ix.rollout(env, pol, num_runs=500, max_steps=600, seed=6).violations.sum() == 0


def test_bad_input_raises():
    with pytest.raises(ValueError, match="light_m"):
        ix.intersection(ix.IntersectionConfig(route_length_m=50, light_m=60))
    with pytest.raises(ValueError, match="never seen"):
        ix.intersection(ix.IntersectionConfig(light_m=60.5, view_distance_m=0.2))
    with pytest.raises(ValueError, match="p_stay"):
        ix.intersection(ix.IntersectionConfig(p_stay=1.5))
    with pytest.raises(ValueError, match="unknown feature"):
        ix.intersection(SMALL, feature_names=("red", "speed"))
    env = ix.intersection(SMALL)
    with pytest.raises(ValueError, match="policy must be"):
        ix.rollout(env, np.ones((3, 2)), num_runs=2, max_steps=5)
    with pytest.raises(ValueError, match="brake_from"):
        exp.demonstrations(env, num=2, horizon=5, brake_from="sometimes")
    with pytest.raises(ValueError, match="no state"):
        env.state(0, ix.RED)


def test_cli_help_and_tiny_run(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        exp.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for option in ("--demos", "--horizon", "--brake-from", "--features", "--methods", "--runs", "--json"):
        assert option in out
    path = tmp_path / "r.json"
    rc = exp.main(
        [
            "--demos",
            "20",
            "--horizon",
            "60",
            "--steps",
            "5",
            "--runs",
            "20",
            "--methods",
            "causal",
            "--route-1",
            "30",
            "--light-1",
            "20",
            "--view-1",
            "8",
            "--route-2",
            "36",
            "--light-2",
            "24",
            "--view-2",
            "6",
            "--json",
            str(path),
        ]
    )
    assert rc == 0 and path.stat().st_size > 100
    out = capsys.readouterr().out
    assert "causal/lookahead" in out and "scenario 2" in out
    with pytest.raises(SystemExit):
        exp.main(["--light-1", "500"])


# notebooks/intersection.ipynb runs in tests/test_notebooks.py (every notebook); its cells assert
# the thesis' finding and zero red-light violations on scenario 2.
