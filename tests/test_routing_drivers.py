"""Trips: validation errors, file round trip, simulated drivers against references."""

import itertools

import numpy as np
import pytest

from maxent_jax.routing import city, drivers as D, features as F, network as N
from test_routing_maxent import cost_to_goal, route_cost


@pytest.fixture(scope="module")
def small():
    net = city.make_city(5, 6, seed=4)
    return net, F.route_features(net)


def test_disconnected_trip_names_trip_and_segments(small):
    net, f = small
    s = 0
    far = next(x for x in range(net.num_segments) if x not in f.successors[s][f.mask[s]])
    good = D.shortest_routes(net, np.ones(net.num_transitions), [0], [7])[0]
    trips = D.make_trips([good, [s, far]])
    with pytest.raises(
        ValueError,
        match=rf"trip 1: segments {net.segment_ids[s]} -> "
        rf"{net.segment_ids[far]} \(step 0\) are not connected",
    ):
        D.validate_trips(trips, net, f)
    with pytest.raises(ValueError, match="trip 0: step 1 names segment index 9999"):
        D.validate_trips(D.make_trips([[0, 9999]]), net, f)


def test_unreachable_destination_names_trip_and_segment():
    segs = [dict(id=k, length=50.0, speed=10.0, start=(k, 0), end=(k + 1, 0)) for k in range(3)]
    net = N.from_records(segs, [{"from": 0, "to": 1}, {"from": 1, "to": 2}])
    with pytest.raises(ValueError, match="trip 1: destination segment 0 is unreachable from origin segment 2"):
        D.check_reachable(net, [0, 2], [2, 0])


def test_noise_free_driver_takes_the_cheapest_route(small):
    net, f = small
    dr = D.simulate_drivers(f, num_drivers=1, weight_noise=0.0, sigma=(0.0, 0.0))
    trips = D.simulate_trips(net, f, dr, num_trips=15, model="perturbed", seed=3)
    cost = np.einsum("sak,k->sa", f.features.astype(float), dr.weights[0])
    for r in trips.routes:
        assert route_cost(f, cost, r) == pytest.approx(cost_to_goal(f, cost, int(r[-1]))[r[0]], rel=1e-6)
    D.validate_trips(trips, net, f)


def test_boltzmann_driver_matches_path_enumeration():
    net = city.make_city(3, 3, seed=0)
    f = F.route_features(net)
    rng = np.random.default_rng(0)
    reward = -rng.uniform(0.2, 1.0, f.successors.shape)
    o, g, T = 0, 11, 5
    probs = {}
    for acts in itertools.product(range(f.successors.shape[1]), repeat=T):
        s, path, r = o, [o], 0.0
        for a in acts:
            if s == g:
                break
            if not f.mask[s, a]:
                path = None
                break
            r += reward[s, a]
            s = int(f.successors[s, a])
            path.append(s)
        if path is not None and s == g:
            probs[tuple(path)] = np.exp(r)  # each prefix reaching g counted once below
    z = sum(probs.values())
    n = 1500
    paths, _ = D._sample_boltzmann_routes(f, [reward] * n, [o] * n, [g] * n, T, seed=1)
    seen = {}
    for p in paths:
        k = tuple(p[: np.flatnonzero(p == g)[0] + 1])
        seen[k] = seen.get(k, 0) + 1
    assert set(seen) <= set(probs)
    for k, p in probs.items():
        assert seen.get(k, 0) / n == pytest.approx(p / z, abs=4 * np.sqrt(p / z / n) + 1e-3)


def test_trip_file_roundtrip(tmp_path, small):
    net, f = small
    dr = D.simulate_drivers(f, num_drivers=2)
    trips = D.simulate_trips(net, f, dr, num_trips=5, seed=0)
    path = tmp_path / "trips.txt"
    D.save_trips(str(path), trips, net)
    back = D.load_trips(str(path), net, f)
    assert all(np.array_equal(a, b) for a, b in zip(trips.routes, back.routes))
    assert np.array_equal(trips.driver, back.driver)
    path.write_text(" ".join(net.segment_ids[[0]]) + " nosuchsegment\n")
    with pytest.raises(ValueError, match="trip 0: .*unknown segment id 'nosuchsegment'"):
        D.load_trips(str(path), net, f)


def test_simulation_bad_input(small):
    net, f = small
    dr = D.simulate_drivers(f, num_drivers=2)
    with pytest.raises(ValueError, match="model must be"):
        D.simulate_trips(net, f, dr, num_trips=2, model="psychic")
    with pytest.raises(ValueError, match="destination 0 is segment index"):
        D.simulate_trips(net, f, dr, num_trips=2, destinations=[10**6])
    with pytest.raises(ValueError, match="num_drivers"):
        D.simulate_drivers(f, num_drivers=0)


def _looping_route(net, f):
    """A route that reaches its destination, leaves it and comes back (and its first arrival)."""
    unit = np.ones(net.num_transitions)
    first = D.shortest_routes(net, unit, [0], [7])[0]
    nxt = int(f.successors[7][f.mask[7]][0])
    back = D.shortest_routes(net, unit, [nxt], [7])[0]
    return np.concatenate([first, back]), first


def test_route_going_on_after_its_destination_is_rejected(small, tmp_path):
    net, f = small
    loop, first = _looping_route(net, f)
    t = first.size - 1
    trips = D.make_trips([first, loop])
    with pytest.raises(
        ValueError,
        match=rf"trip 1: the route reaches its destination "
        rf"{net.segment_ids[7]} at step {t} and goes on",
    ):
        D.validate_trips(trips, net, f)
    path = tmp_path / "loop.txt"
    D.save_trips(str(path), trips, net)
    with pytest.raises(ValueError, match=rf"trip 1: .* at step {t} "):
        D.load_trips(str(path), net)  # rejected even without features


def test_trips_from_matched_cleans_and_reports(small):
    net, f = small
    loop, first = _looping_route(net, f)
    other = D.shortest_routes(net, np.ones(net.num_transitions), [20], [3])[0]
    assert not (f.successors[loop[-1]][f.mask[loop[-1]]] == other[0]).any()  # a real gap
    noisy = np.concatenate([[loop[0]], loop[:3], [loop[2]], loop[3:], other])  # 2 repeats
    ids = [net.segment_ids[s] for s in noisy]
    out = D.trips_from_matched([ids, [net.segment_ids[s] for s in other], ids[:1]], net, f)
    assert [r.tolist() for r in out.trips.routes] == [first.tolist(), other.tolist(), other.tolist()]
    assert out.source.tolist() == [0, 0, 1]
    assert out.changed.tolist() == [True, False, True]
    assert out.report[0].startswith(
        "sequence 0: dropped 2 consecutive duplicate(s); split at "
        f"1 gap(s) (not connected: {net.segment_ids[loop[-1]]} -> "
        f"{net.segment_ids[other[0]]})"
    )
    assert (
        f"piece 0: cut at the first arrival at its destination {net.segment_ids[7]} "
        f"(step {first.size - 1}; dropped {loop.size - first.size} later move(s))" in out.report[0]
    )
    assert out.report[0].endswith("-> 2 trip(s)")
    assert out.report[1] == "sequence 1: unchanged"
    assert "the route: dropped (0 move(s), fewer than 1)" in out.report[2]
    D.validate_trips(out.trips, net, f)
    with pytest.raises(ValueError, match="sequence 1, position 0: .*unknown segment id 'x'"):
        D.trips_from_matched([ids, ["x"]], net, f)
