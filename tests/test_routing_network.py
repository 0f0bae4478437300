"""Road networks: validation, SUMO and pyrosm loaders checked against their sources."""

import numpy as np
import pytest
from scipy.sparse import csgraph

from maxent_jax.routing import network as N


def _records():
    segs = [
        dict(id=i, length=100.0, speed=10.0, lanes=1, highway="residential", start=s, end=e)
        for i, (s, e) in enumerate(
            [((0, 0), (1, 0)), ((1, 0), (2, 0)), ((1, 0), (1, 1)), ((1, 0), (1, -1)), ((1, 0), (0, 0))]
        )
    ]
    trans = [{"from": 0, "to": k} for k in (1, 2, 3, 4)]
    return segs, trans


def test_classify_turns_cross_junction():
    segs, trans = _records()
    net = N.from_records(segs, trans)
    # 0 heads east; 1 east (straight), 2 north (left), 3 south (right), 4 back west (U-turn)
    assert net.turn.tolist() == [N.STRAIGHT, N.LEFT, N.RIGHT, N.UTURN]


def test_dangling_reference_names_transition_and_segment():
    segs, trans = _records()
    trans.append({"from": 2, "to": 99})
    with pytest.raises(ValueError, match=r"transition 4 .*segment 99 does not exist"):
        N.from_records(segs, trans)


def test_validate_rejects_dangling_index_and_bad_speed():
    segs, trans = _records()
    net = N.from_records(segs, trans)
    bad = net.__class__(**{**net.__dict__, "dst": np.array([1, 2, 3, 7])})
    with pytest.raises(ValueError, match="transition 3 has dangling dst segment index 7"):
        bad.validate()
    bad = net.__class__(**{**net.__dict__, "speed": np.array([10.0, 0.0, 1, 1, 1])})
    with pytest.raises(ValueError, match="segment 1 has speed"):
        bad.validate()


def test_successor_table_matches_transitions():
    segs, trans = _records()
    net = N.from_records(segs, trans)
    succ, mask, edge = net.successors()
    assert succ.shape == (5, 4) and mask[0].all() and not mask[1:].any()
    for s, a in zip(*np.nonzero(mask)):
        e = edge[s, a]
        assert net.src[e] == s and net.dst[e] == succ[s, a]
    assert (succ[~mask] == np.nonzero(~mask)[0]).all()


def test_load_sumo_drt_matches_sumolib_connections():
    net = N.load_sumo()
    assert 600 < net.num_segments < 1943 and net.num_transitions > net.num_segments
    sumolib = N._import_sumolib()
    ref = sumolib.net.readNet(N.default_sumo_net_path())
    pairs = set()
    for e in ref.getEdges():
        for to, conns in e.getOutgoing().items():
            for c in conns:
                if c.getFromLane().allows("passenger") and c.getToLane().allows("passenger"):
                    pairs.add((e.getID(), to.getID(), c.getDirection(), bool(c.getTLSID())))
    ids = net.segment_ids
    ours = {(ids[s], ids[d]) for s, d in zip(net.src, net.dst)}
    assert ours <= {(a, b) for a, b, _, _ in pairs}
    code = {"s": N.STRAIGHT, "l": N.LEFT, "L": N.LEFT, "r": N.RIGHT, "R": N.RIGHT, "t": N.UTURN}
    for s, d, t, sig in zip(net.src, net.dst, net.turn, net.signal):
        dirs = {code[x] for a, b, x, _ in pairs if (a, b) == (ids[s], ids[d])}
        assert t in dirs
        assert sig == any(g for a, b, _, g in pairs if (a, b) == (ids[s], ids[d]))
    assert net.signal.any() and len(np.unique(net.road_class)) >= 3
    n, _ = csgraph.connected_components(net.adjacency(), directed=True, connection="strong")
    assert n == 1
    for i in range(0, net.num_segments, 97):
        e = ref.getEdge(ids[i])
        assert e.allows("passenger")
        assert net.speed[i] == pytest.approx(e.getSpeed())
        assert net.lanes[i] == e.getLaneNumber()


def test_load_sumo_missing_file():
    with pytest.raises(ValueError, match="no SUMO network"):
        N.load_sumo("/nonexistent/x.net.xml")


def test_load_helsinki_from_installed_pyrosm():
    net = N.load_helsinki()
    assert net.num_segments > 1000 and net.signal.any()
    assert (net.speed > 0).all() and set(np.round(net.speed * 3.6)) <= {30.0, 40.0}
    n, _ = csgraph.connected_components(net.adjacency(), directed=True, connection="strong")
    assert n == 1
    # consecutive segments meet at a shared junction
    gap = np.linalg.norm(net.end_xy[net.src] - net.start_xy[net.dst], axis=1)
    assert gap.max() < 1e-6
    # a two-way street's reverse twin is a U-turn
    rev = np.linalg.norm(net.end_xy[net.dst] - net.start_xy[net.src], axis=1) < 1e-6
    assert (net.turn[rev] == N.UTURN).all()


def test_largest_strongly_connected_drops_dead_end():
    segs, trans = _records()
    net = N.from_records(segs, trans + [{"from": 4, "to": 0}])
    sub = net.largest_strongly_connected()
    assert sorted(sub.segment_ids.tolist()) == ["0", "4"]


def test_from_records_unknown_road_class_lists_accepted_names():
    segs, trans = _records()
    segs[2]["highway"] = "resdential"
    with pytest.raises(
        ValueError,
        match=r"segment '2': unknown road class 'resdential'; "
        r"accepted names: .*\bresidential\b.*\btertiary\b",
    ):
        N.from_records(segs, trans)
    segs[2]["highway"] = "trunk_link"  # an OSM type maps onto its class
    segs[3]["highway"] = "highway.secondary"
    net = N.from_records(segs, trans)
    assert [net.road_classes[c] for c in net.road_class[2:4]] == ["motorway", "secondary"]


def test_from_records_unknown_turn_lists_accepted_names():
    segs, trans = _records()
    trans[1]["turn"] = "lft"
    with pytest.raises(
        ValueError,
        match=r"transition 1 \(0 -> 2\): unknown turn 'lft'; "
        r"accepted names: straight, left, right, U-turn",
    ):
        N.from_records(segs, trans)
    trans[1]["turn"] = 7
    with pytest.raises(ValueError, match=r"transition 1 .*turn 7 must be 0..3"):
        N.from_records(segs, trans)
    trans[1]["turn"] = "right"  # an explicit name overrides the geometry (left here)
    assert N.from_records(segs, trans).turn[1] == N.RIGHT


def test_from_records_speed_in_kmh_is_rejected():
    segs, trans = _records()
    segs[4]["speed"] = 90.0  # km/h given where m/s is documented
    with pytest.raises(ValueError, match=r"segment '4' has speed 90; speeds are in m/s"):
        N.from_records(segs, trans)
