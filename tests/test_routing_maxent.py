"""Goal-conditioned MaxEnt routes: brute-force path sums, core engine, finite differences."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maxent_jax.routing import city, drivers as D, features as F, maxent as M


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


def test_log_partition_is_logsumexp_over_enumerated_paths(tiny):
    net, f = tiny
    rng = np.random.default_rng(1)
    reward = -rng.uniform(0.1, 1.0, f.successors.shape)
    T = 5
    for o, g in [(0, 11), (3, 17), (5, 5)]:
        logz = M.log_partition(jnp.asarray(f.successors), jnp.asarray(f.mask),
                               jnp.asarray(reward, jnp.float32), g, horizon=T)
        paths = enumerate_paths(f, o, g, T) if o != g else [((o,), ())]
        ref = np.log(sum(np.exp(sum(reward[s, a] for s, a in zip(p[:-1], acts)))
                         for p, acts in paths))
        assert float(logz[0, o]) == pytest.approx(ref, rel=1e-5, abs=1e-5)
        assert (np.asarray(logz[:, g]) == 0).all()


def test_route_probabilities_sum_to_one(tiny):
    net, f = tiny
    o, g, T = 2, 13, 5
    paths = enumerate_paths(f, o, g, T)
    trips = D.make_trips([p for p, _ in paths])
    theta = M.initial_costs(f) + 0.5
    lp = M.maxent_log_probs(theta, f, net, trips, horizon=T)
    assert np.exp(lp).sum() == pytest.approx(1.0, abs=1e-4)


def test_fast_engine_matches_core_engine_and_autodiff(small):
    net, f, trips = small
    batch, T = M.make_batch(trips, net, f)
    theta = jnp.asarray(M.initial_costs(f) + 0.3 * np.arange(f.num_features) / f.num_features)
    succ, mask, feat = jnp.asarray(f.successors), jnp.asarray(f.mask), jnp.asarray(f.features)
    preds = jnp.asarray(M.predecessors(f.successors, f.mask))
    lp_fast, g_fast = M.fast_objective(theta, succ, mask, preds, feat, batch, horizon=T)
    lp_core, g_core = M.core_objective(theta, M.route_mdp(f), batch, horizon=T)
    assert float(lp_fast) == pytest.approx(float(lp_core), rel=1e-5)
    np.testing.assert_allclose(g_fast, g_core, rtol=2e-3, atol=2e-4)
    # and central finite differences of the mean log-probability (float64)
    with jax.enable_x64(True):
        th = np.asarray(theta, np.float64)
        def value(x):
            v, _ = M.fast_objective(jnp.asarray(x), succ, mask, preds,
                                    jnp.asarray(f.features, jnp.float64),
                                    batch, horizon=T, with_grad=False)
            return float(v)
        for k in (0, f.index("turn:left"), f.num_features - 1):
            e = np.zeros_like(th)
            e[k] = 1e-4
            fd = (value(th + e) - value(th - e)) / 2e-4
            assert float(g_fast[k]) == pytest.approx(fd, rel=2e-3, abs=2e-4)


def test_best_routes_are_shortest_paths(small):
    net, f, trips = small
    rng = np.random.default_rng(0)
    cost = rng.uniform(0.5, 2.0, f.successors.shape)
    T = 40
    routes = M.best_routes(f, cost, trips.origins, trips.destinations, horizon=T)
    for r, o, d in zip(routes, trips.origins, trips.destinations):
        assert r[0] == o and r[-1] == d
        assert route_cost(f, cost, r) == pytest.approx(cost_to_goal(f, cost, int(d))[o],
                                                       rel=1e-5)


def test_fit_reaches_the_maximum_likelihood(small):
    net, f, _ = small
    dr = D.simulate_drivers(f, num_drivers=1, weight_noise=0.0, temperature=(4.0, 4.0))
    trips = D.simulate_trips(net, f, dr, num_trips=30, seed=5)
    res = M.fit_maxent(net, f, trips, steps=50, l2=0.0)
    truth = M.maxent_log_probs(dr.weights[0] / 4.0, f, net, trips, horizon=res.horizon).mean()
    fitted = M.maxent_log_probs(res.theta, f, net, trips, horizon=res.horizon).mean()
    assert fitted >= truth - 1e-4  # the MLE is at least as likely as the generating costs
    assert res.grad_norm[-1] < 1e-2 * res.grad_norm[0]


def test_horizon_and_engine_errors(small):
    net, f, trips = small
    with pytest.raises(ValueError, match="horizon 2 is shorter than the longest trip"):
        M.make_batch(trips, net, f, horizon=2)
    with pytest.raises(ValueError, match="engine must be"):
        M.fit_maxent(net, f, trips, engine="gpu")
