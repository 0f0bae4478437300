"""Baselines: loss-augmented planning, action-based model, against brute force and Bellman-Ford."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maxent_jax.routing import baselines as B, city, drivers as D, features as F, maxent as M
from test_routing_maxent import cost_to_goal, enumerate_paths


@pytest.fixture(scope="module")
def tiny():
    net = city.make_city(3, 3, seed=0)
    f = F.route_features(net)
    theta = M.initial_costs(f) + np.linspace(0.1, 1.0, f.num_features).astype(np.float32)
    return net, f, theta


def _path_counts(f, path, acts):
    return sum(f.features[s, a] for s, a in zip(path[:-1], acts))


def test_loss_augmented_planning_is_brute_force_argmin(tiny):
    net, f, theta = tiny
    o, g, T = 0, 13, 5
    paths = enumerate_paths(f, o, g, T)
    demo = max(paths, key=lambda pa: len(pa[0]))  # a long, clearly suboptimal demonstration
    trips = D.make_trips([demo[0]])
    demos, _ = M.make_batch(trips, net, f, horizon=T)
    loss_per_km = 3.0
    mdp = M.route_mdp(f)
    grad, hinge = B._mmp_subgradient(
        jnp.asarray(theta),
        mdp,
        demos,
        B._route_counts(demos, mdp.features),
        jnp.asarray(net.length / 1e3, jnp.float32),
        jnp.float32(loss_per_km),
        horizon=T,
    )
    on = set(demo[0])

    def aug(pa):
        p, acts = pa
        loss = sum(loss_per_km * net.length[s] / 1e3 for s in p[1:] if s not in on)
        return _path_counts(f, p, acts) @ theta - loss

    best = min(paths, key=aug)
    demo_cost = _path_counts(f, *demo) @ theta
    assert float(hinge) == pytest.approx(demo_cost - aug(best), rel=1e-4)
    np.testing.assert_allclose(grad, _path_counts(f, *demo) - _path_counts(f, *best), rtol=1e-4, atol=1e-5)


def test_action_model_matches_bellman_ford_values_and_finite_differences(tiny):
    net, f, theta = tiny
    dr = D.simulate_drivers(f, num_drivers=2, seed=0)
    trips = D.simulate_trips(net, f, dr, num_trips=6, seed=1, min_steps=2)
    demos, T = M.make_batch(trips, net, f, horizon=12)
    args = (M.route_mdp(f), demos, *B._goal_index(demos))
    lp = np.asarray(B.action_log_probs(jnp.asarray(theta), *args, horizon=T))
    cost = np.einsum("sak,k->sa", f.features, theta)
    for i, r in enumerate(trips.routes):
        vv = cost_to_goal(f, cost, int(r[-1]))
        v = {k: vv[k] for k in np.flatnonzero(np.isfinite(vv))}
        ref = 0.0
        for s, nxt in zip(r[:-1], r[1:]):
            # moves into segments that cannot reach the destination are excluded
            acts = [
                int(f.successors[s, a])
                for a in range(f.successors.shape[1])
                if f.mask[s, a] and int(f.successors[s, a]) in v
            ]
            q = np.array(
                [
                    -(cost[s, a] + v[int(f.successors[s, a])])
                    for a in range(f.successors.shape[1])
                    if f.mask[s, a] and int(f.successors[s, a]) in v
                ]
            )
            ref += q[acts.index(int(nxt))] - np.log(np.exp(q - q.max()).sum()) - q.max()
        assert lp[i] == pytest.approx(ref, rel=1e-4, abs=1e-4)
    grad = jax.grad(lambda x: B.action_log_probs(x, *args, horizon=T).sum())(jnp.asarray(theta))
    for k in (0, f.num_features - 1):
        e = np.zeros_like(theta)
        e[k] = 1e-3
        fd = (
            B.action_log_probs(jnp.asarray(theta + e), *args, horizon=T).sum()
            - B.action_log_probs(jnp.asarray(theta - e), *args, horizon=T).sum()
        ) / 2e-3
        assert float(grad[k]) == pytest.approx(float(fd), rel=2e-2, abs=2e-3)


def test_action_most_likely_route_is_brute_force_max(tiny):
    net, f, theta = tiny
    o, g, T = 1, 16, 5
    paths = enumerate_paths(f, o, g, T)
    trips = D.make_trips([p for p, _ in paths])
    lp = B.action_route_log_probs(theta, f, net, trips, horizon=T)
    best = paths[int(np.argmax(lp))][0]
    got = B.action_best_routes(theta, f, [o], [g], horizon=T)[0]
    assert tuple(got) == best


def test_fits_improve_their_objectives():
    net = city.make_city(5, 5, seed=3)
    f = F.route_features(net)
    dr = D.simulate_drivers(f, num_drivers=2, seed=0)
    trips = D.simulate_trips(net, f, dr, num_trips=10, seed=2)
    mmp = B.fit_mmp(net, f, trips, steps=30, learning_rate=0.5)
    demos, T = M.make_batch(trips, net, f)
    mdp = M.route_mdp(f)
    args = (
        mdp,
        demos,
        B._route_counts(demos, mdp.features),
        jnp.asarray(net.length / 1e3, jnp.float32),
        jnp.float32(5.0),
    )

    def objective(th):  # the regularised structured hinge loss MMP minimises
        _, hinge = B._mmp_subgradient(jnp.asarray(th, jnp.float32), *args, horizon=T)
        return float(hinge) + 0.5 * 1e-2 * float(np.dot(th, th))

    assert objective(mmp.theta) < objective(M.initial_costs(f))
    act = B.fit_action(net, f, trips, steps=15)
    assert act.history[-1] > act.history[0]
    assert B.time_costs(f).shape == f.mask.shape
    with pytest.raises(ValueError, match="steps"):
        B.fit_mmp(net, f, trips, steps=0)
