"""Destination posterior against brute-force enumeration of routes through the prefix."""

import numpy as np
import pytest

from maxent_jax.routing import city, destination as DST, drivers as D, features as F
from maxent_jax.routing import maxent as M
from test_routing_maxent import enumerate_paths


def test_posterior_matches_path_enumeration():
    net = city.make_city(3, 3, seed=0)
    f = F.route_features(net)
    theta = M.initial_costs(f) + 0.2
    cands = np.array([9, 13, 16])
    prior = np.array([0.5, 0.3, 0.2])
    o, T = 0, 5
    logz = DST.candidate_log_partitions(theta, f, cands, horizon=T)
    route = enumerate_paths(f, o, 13, T)[0][0]
    reward = -np.einsum("sak,k->sa", f.features, theta)
    for m in range(len(route)):
        prefix = route[: m + 1]
        post = DST.destination_posterior(logz, cands, prior, prefix)
        ref = []
        for g, pg in zip(cands, prior):
            paths = enumerate_paths(f, o, int(g), T)

            def w(pa):
                p, acts = pa
                return np.exp(sum(reward[s, a] for s, a in zip(p[:-1], acts)))

            z = sum(w(pa) for pa in paths)
            through = sum(w(pa) for pa in paths if pa[0][: m + 1] == tuple(prefix))
            ref.append(pg * through / z)
        ref = np.array(ref) / np.sum(ref)
        np.testing.assert_allclose(post, ref, rtol=1e-4, atol=1e-6)


def test_accuracy_improves_with_observed_fraction():
    net = city.make_city(6, 6, seed=2)
    f = F.route_features(net)
    dr = D.simulate_drivers(f, num_drivers=2, temperature=(2.0, 3.0), seed=0)
    cands, prior = D.popular_destinations(net, 5, seed=1)
    trips = D.simulate_trips(net, f, dr, num_trips=25, destinations=cands, destination_prior=prior, seed=3, min_steps=6)
    theta = dr.weights.mean(0) / 2.5
    res = DST.destination_accuracy(theta, net, f, trips, cands, prior, fractions=(0.0, 0.9))
    assert res["maxent"][1] > res["maxent"][0]
    assert res["mean_true_probability"][1] > 0.8
    with pytest.raises(ValueError, match="trip 0 ends at segment .*not a candidate"):
        DST.destination_accuracy(theta, net, f, trips, cands[trips.destinations[0] != cands], prior[:4])
