"""Route features: values against the network's attributes, costs in seconds."""

import numpy as np
import pytest

from maxent_jax.routing import city, features as F, network as N


@pytest.fixture(scope="module")
def net():
    return city.make_city(7, 9, seed=2)


def test_feature_values_match_network(net):
    f = F.route_features(net)
    assert f.features.shape == f.successors.shape + (len(f.names),)
    assert (f.features[~f.mask] == 0).all()
    t, left, sig = f.index("time"), f.index("turn:left"), f.index("signal")
    for s, a in zip(*np.nonzero(f.mask)):
        nxt, e = f.successors[s, a], f.edge[s, a]
        assert net.src[e] == s and net.dst[e] == nxt
        assert f.features[s, a, t] == pytest.approx(net.length[nxt] / net.speed[nxt] / 60, 1e-5)
        assert f.features[s, a, left] == float(net.turn[e] == N.LEFT)
        assert f.features[s, a, sig] == float(net.signal[e])
        cls = net.road_classes[net.road_class[nxt]]
        assert f.features[s, a, f.index(f"road:{cls}")] == pytest.approx(net.length[nxt] / 1e3, 1e-5)


def test_edge_features_in_transition_order(net):
    f = F.route_features(net)
    ef = f.edge_features()
    assert ef.shape == (net.num_transitions, len(f.names))
    np.testing.assert_allclose(ef[:, f.index("time")], net.length[net.dst] / net.speed[net.dst] / 60, rtol=1e-5)


def test_costs_in_seconds_roundtrip(net):
    f = F.route_features(net)
    want = {"time": 60.0, "turn:left": 7.0, "road:local": 30.0, "signal": 11.0}
    out = F.costs_in_seconds(3.0 * f.weights(want), f)
    assert out["turn:left"] == (pytest.approx(7.0), "s")
    assert out["road:local"] == (pytest.approx(30.0), "s/km")
    assert out["signal"][0] == pytest.approx(11.0)
    with pytest.raises(ValueError, match="time weight"):
        F.costs_in_seconds(-f.weights(want), f)
    with pytest.raises(ValueError, match="unknown feature"):
        f.weights({"colour": 1.0})


def test_seconds_standard_errors_are_the_delta_method(net):
    """Against Var c_k = g^T Σ g with g the central-difference gradient of costs_in_seconds."""
    f = F.route_features(net)
    w = f.weights({"time": 60.0, "turn:left": 7.0, "road:local": 30.0, "signal": 11.0})
    rng = np.random.default_rng(0)
    L = rng.normal(size=(w.size, w.size))
    cov = 0.1 * L @ L.T
    se = F.seconds_standard_errors(w, cov, f)
    assert set(se) == set(F.costs_in_seconds(w, f))
    h = 1e-6
    names = list(se)

    def seconds(x):
        out = F.costs_in_seconds(x, f)
        return np.array([out[n][0] for n in names])

    jac = np.stack([(seconds(w + h * e) - seconds(w - h * e)) / (2 * h) for e in np.eye(w.size)], 1)
    want = np.sqrt(np.einsum("nk,kl,nl->n", jac, cov, jac))
    np.testing.assert_allclose([se[n] for n in names], want, rtol=1e-6)
    with pytest.raises(ValueError, match="covariance"):
        F.seconds_standard_errors(w, cov[:-1], f)
    with pytest.raises(ValueError, match="time weight"):
        F.seconds_standard_errors(-w, cov, f)


def test_identical_columns_warn_where_costs_are_reported():
    # every left turn and only left turns have a light: the two costs are not identifiable
    segs = [
        dict(id=i, length=100.0 + 10 * i, speed=10.0, start=s, end=e)
        for i, (s, e) in enumerate([((0, 0), (1, 0)), ((1, 0), (2, 0)), ((1, 0), (1, 1)), ((1, 0), (1, -1))])
    ]
    trans = [{"from": 0, "to": 1}, {"from": 0, "to": 2, "signal": True}, {"from": 0, "to": 3}]
    f = F.route_features(N.from_records(segs, trans))
    assert f.identical_columns() == [("turn:left", "signal")]
    w = f.weights({"time": 60.0, "turn:left": 5.0, "signal": 5.0})
    with pytest.warns(UserWarning, match="features turn:left, signal are identical"):
        F.costs_in_seconds(w, f)
    trans[2]["signal"] = True  # now the light is also on a right turn: identifiable again
    assert F.route_features(N.from_records(segs, trans)).identical_columns() == []
