"""Goal-conditioned MaxEnt routes over the core: brute-force path sums, finite differences,
NumPy Bellman-Ford references for MaxEnt++ and RHIP."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maxent_jax import soft_value_iteration
from maxent_jax.routing import city, drivers as D, features as F, maxent as M


# the core's unbounded-memory settings: same numbers as its defaults, a third of the compile time
FAST = dict(checkpoint_every=None, goal_batch_size=None)


def enumerate_paths(f, origin, goal, horizon):
    """All routes origin -> goal of <= horizon moves (stopping at the first visit of goal),
    as (segments, actions) pairs."""
    out = {}
    A = f.successors.shape[1]
    for acts in itertools.product(range(A), repeat=horizon):
        s, path, used = origin, [origin], []
        for a in acts:
            if s == goal:
                break
            if not f.mask[s, a]:
                path = None
                break
            used.append(a)
            s = int(f.successors[s, a])
            path.append(s)
        if path is not None and s == goal:
            out[tuple(path)] = tuple(used)
    return list(out.items())


def cost_to_goal(f, cost, goal):
    """`[S]` shortest cost-to-go to ``goal`` by plain Bellman-Ford relaxations (inf: none)."""
    s_idx, a_idx = np.nonzero(f.mask)
    nxt = f.successors[s_idx, a_idx]
    c = np.asarray(cost, np.float64)[s_idx, a_idx]
    v = np.full(f.mask.shape[0], np.inf)
    v[goal] = 0.0
    for _ in range(f.mask.shape[0]):
        cand = np.full_like(v, np.inf)
        np.minimum.at(cand, s_idx, c + v[nxt])
        new = np.minimum(v, cand)
        new[goal] = 0.0
        if np.array_equal(new, v):
            break
        v = new
    return v


def route_cost(f, cost, route):
    """Sum of move costs along a segment route."""
    total = 0.0
    for s, nxt in zip(route[:-1], route[1:]):
        a = np.flatnonzero(f.mask[s] & (f.successors[s] == nxt))[0]
        total += float(cost[s, a])
    return total


@pytest.fixture(scope="module")
def tiny():
    net = city.make_city(3, 3, seed=0)
    return net, F.route_features(net)


@pytest.fixture(scope="module")
def small():
    net = city.make_city(6, 6, seed=1)
    f = F.route_features(net)
    dr = D.simulate_drivers(f, num_drivers=3, temperature=(3.0, 5.0), seed=1)
    trips = D.simulate_trips(net, f, dr, num_trips=12, seed=2)
    return net, f, trips


def _path_reward(reward, path, acts):
    return sum(reward[s, a] for s, a in zip(path[:-1], acts))


def test_log_partition_is_logsumexp_over_enumerated_paths(tiny):
    """The route MDP + the core's goal= pass give log Z_0 = logsumexp over routes to the goal."""
    net, f = tiny
    rng = np.random.default_rng(1)
    reward = -rng.uniform(0.1, 1.0, f.successors.shape)
    T = 5
    mdp = M.route_mdp(f)
    for o, g in [(0, 11), (3, 17), (5, 5)]:
        sv = soft_value_iteration(
            mdp, jnp.asarray(reward, jnp.float32), horizon=T, method="ziebart2008", boundary="goal", goal=g
        )
        paths = enumerate_paths(f, o, g, T) if o != g else [((o,), ())]
        ref = np.log(sum(np.exp(_path_reward(reward, p, acts)) for p, acts in paths))
        assert float(sv.v[0, o]) == pytest.approx(ref, rel=1e-5, abs=1e-5)
        assert (np.asarray(sv.v[:, g]) == 0).all()


def test_route_probabilities_sum_to_one(tiny):
    net, f = tiny
    o, g, T = 2, 13, 5
    paths = enumerate_paths(f, o, g, T)
    trips = D.make_trips([p for p, _ in paths])
    theta = M.initial_costs(f) + 0.5
    lp = M.maxent_log_probs(theta, f, net, trips, horizon=T)
    assert np.exp(lp).sum() == pytest.approx(1.0, abs=1e-4)


def test_mixed_destinations_in_one_batch_match_enumeration(tiny):
    """Each trip is conditioned on its own destination (Demonstrations(goals=)) in one batch."""
    net, f = tiny
    T = 5
    theta = M.initial_costs(f) + np.linspace(0.0, 0.6, f.num_features).astype(np.float32)
    reward = -np.einsum("sak,k->sa", f.features.astype(np.float64), theta)
    pairs = [(0, 11), (3, 17), (2, 13), (0, 13)]
    routes, refs = [], []
    for o, g in pairs:
        paths = enumerate_paths(f, o, g, T)
        logz = np.log(sum(np.exp(_path_reward(reward, p, a)) for p, a in paths))
        p, a = paths[len(paths) // 2]
        routes.append(p)
        refs.append(_path_reward(reward, p, a) - logz)
    lp = M.maxent_log_probs(theta, f, net, D.make_trips(routes), horizon=T, **FAST)
    np.testing.assert_allclose(lp, refs, rtol=1e-4, atol=1e-4)


def test_gradient_is_empirical_minus_expected_counts_by_enumeration(tiny):
    """jax.grad of the core objective = (expected - demonstrated) feature counts, the classic
    MaxEnt gradient wrt the costs, with expectations summed over every enumerated route."""
    net, f = tiny
    T = 5
    theta = M.initial_costs(f) + 0.4
    reward = -np.einsum("sak,k->sa", f.features.astype(np.float64), theta)
    trips = D.make_trips([enumerate_paths(f, o, g, T)[0][0] for o, g in [(0, 11), (3, 17)]])
    vg, _ = M.objective_fn(net, f, trips, horizon=T, **FAST)
    _, grad = vg(theta)
    want = np.zeros(f.num_features)
    for r in trips.routes:
        paths = enumerate_paths(f, int(r[0]), int(r[-1]), T)
        w = np.array([np.exp(_path_reward(reward, p, a)) for p, a in paths])
        counts = np.array([sum(f.features[s, x] for s, x in zip(p[:-1], a)) for p, a in paths])
        demo = counts[[p for p, _ in paths].index(tuple(r))]
        want += (w / w.sum()) @ counts - demo
    np.testing.assert_allclose(grad, want / len(trips), rtol=1e-4, atol=1e-4)


def test_gradient_matches_finite_differences(small):
    net, f, trips = small
    theta = M.initial_costs(f) + 0.3 * np.arange(f.num_features) / f.num_features
    with jax.enable_x64(True):
        f64 = dataclasses.replace(f, features=f.features.astype(np.float64))
        vg, _ = M.objective_fn(net, f64, trips, **FAST)
        th = np.asarray(theta, np.float64)
        _, grad = vg(jnp.asarray(th))
        for k in (0, f.index("turn:left"), f.num_features - 1):
            e = np.zeros_like(th)
            e[k] = 1e-5
            fd = (float(vg(jnp.asarray(th + e))[0]) - float(vg(jnp.asarray(th - e))[0])) / 2e-5
            assert float(grad[k]) == pytest.approx(fd, rel=1e-5, abs=1e-7)


def test_best_routes_are_shortest_paths(small):
    net, f, trips = small
    rng = np.random.default_rng(0)
    cost = rng.uniform(0.5, 2.0, f.successors.shape)
    T = 40
    routes = M.best_routes(f, cost, trips.origins, trips.destinations, horizon=T)
    for r, o, d in zip(routes, trips.origins, trips.destinations):
        assert r[0] == o and r[-1] == d
        assert route_cost(f, cost, r) == pytest.approx(cost_to_goal(f, cost, int(d))[o], rel=1e-5)


def test_fit_reaches_the_maximum_likelihood(small):
    net, f, _ = small
    dr = D.simulate_drivers(f, num_drivers=1, weight_noise=0.0, temperature=(4.0, 4.0))
    trips = D.simulate_trips(net, f, dr, num_trips=30, seed=5)
    res = M.fit_maxent(net, f, trips, steps=50, l2=0.0, **FAST)
    truth = M.maxent_log_probs(dr.weights[0] / 4.0, f, net, trips, horizon=res.horizon).mean()
    fitted = M.maxent_log_probs(res.theta, f, net, trips, horizon=res.horizon).mean()
    assert fitted >= truth - 1e-4  # the MLE is at least as likely as the generating costs
    assert res.grad_norm[-1] < 1e-2 * res.grad_norm[0]


def test_looping_route_cannot_reach_the_fit(small):
    """The issue's case: a route that passes its destination and goes on used to get a
    log-probability above 0; now it is rejected before any fitting, naming the trip and step."""
    net, f, trips = small
    r = trips.routes[0]
    nxt = int(f.successors[r[-1]][f.mask[r[-1]]][0])
    back = D.shortest_routes(net, np.ones(net.num_transitions), [nxt], [int(r[-1])])[0]
    bad = D.make_trips(list(trips.routes) + [np.concatenate([r, back])])
    with pytest.raises(
        ValueError,
        match=rf"trip {len(trips)}: the route reaches its "
        rf"destination .* at step {r.size - 1} and goes on",
    ):
        M.fit_maxent(net, f, bad, steps=2)


def test_maxent_plus_plus_reaches_maxent_with_a_long_horizon(tiny):
    """boundary="shortest_path" and boundary="goal" reach the same fixed point as T grows."""
    net, f = tiny
    theta = M.initial_costs(f, per_minute=5.0) + 0.1  # about 1 nat per move: many routes count
    trips = D.make_trips([enumerate_paths(f, 0, 11, 5)[0][0], enumerate_paths(f, 3, 17, 5)[0][0]])
    a = M.maxent_log_probs(theta, f, net, trips, horizon=80, **FAST)
    b = M.maxent_log_probs(theta, f, net, trips, horizon=80, boundary="shortest_path", **FAST)
    np.testing.assert_allclose(a, b, atol=1e-4)
    pp = M.maxent_log_probs(theta, f, net, trips, horizon=6, boundary="shortest_path", **FAST)
    plain = M.maxent_log_probs(theta, f, net, trips, horizon=6, **FAST)
    assert np.abs(plain - a).max() > 1e-3  # T = 6 is not converged: the comparison can fail
    assert np.abs(pp - a).max() < np.abs(plain - a).max()  # MaxEnt++ starts closer


def test_rhip_one_step_matches_numpy_reference(tiny):
    """RHIP with H = 1: log pi(a|s) ∝ r(s, a) + V_sp(s'), V_sp the best total reward to the goal
    (Bellman-Ford), summed over the route's moves (re-planned at every step)."""
    net, f = tiny
    theta = M.initial_costs(f) + np.linspace(0.0, 0.6, f.num_features).astype(np.float32)
    cost = np.einsum("sak,k->sa", f.features.astype(np.float64), theta)
    routes = [enumerate_paths(f, 0, 11, 6)[-1][0], enumerate_paths(f, 3, 17, 5)[0][0]]
    lp = M.maxent_log_probs(
        theta, f, net, D.make_trips(routes), horizon=1, boundary="shortest_path", receding=True, **FAST
    )
    for r, got in zip(routes, lp):
        v = -cost_to_goal(f, cost, int(r[-1]))
        ref = 0.0
        for s, nxt in zip(r[:-1], r[1:]):
            ok = f.mask[s] & np.isfinite(v[f.successors[s]])
            q = np.where(ok, -cost[s] + np.where(ok, v[f.successors[s]], 0.0), -np.inf)
            a = int(np.flatnonzero(f.mask[s] & (f.successors[s] == nxt))[0])
            ref += q[a] - np.log(np.exp(q - q[ok].max()).sum()) - q[ok].max()
        assert float(got) == pytest.approx(ref, rel=1e-4, abs=1e-4)


def test_horizon_and_option_errors(small):
    net, f, trips = small
    with pytest.raises(ValueError, match="horizon 2 is shorter than the longest trip"):
        M.make_batch(trips, net, f, horizon=2)
    with pytest.raises(ValueError, match="receding=True .* needs"):
        M.fit_maxent(net, f, trips, receding=True, boundary="shortest_path")
    with pytest.raises(ValueError, match="steps must be >= 1"):
        M.fit_maxent(net, f, trips, steps=0)
