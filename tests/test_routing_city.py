"""Synthetic city: hierarchy, one-way streets, turn restrictions, signals, size."""

import numpy as np
import pytest
from scipy.sparse import csgraph

from maxent_jax.routing import city, network as N


def test_small_city_structure():
    net = city.make_city(13, 13, seed=1)
    n, _ = csgraph.connected_components(net.adjacency(), directed=True, connection="strong")
    assert n == 1
    classes = set(net.road_class.tolist())
    assert {N.ROAD_CLASSES.index(c) for c in ("motorway", "primary", "local")} == classes
    # one-way streets: some segments have no reverse twin
    pairs = {(tuple(np.round(a)), tuple(np.round(b))) for a, b in zip(net.start_xy, net.end_xy)}
    one_way = [(a, b) for a, b in pairs if (b, a) not in pairs]
    assert len(one_way) > 0
    hw = N.ROAD_CLASSES.index("motorway")
    hw_left = (net.road_class[net.src] == hw) & (net.turn == N.LEFT)
    # a left turn off an expressway survives only where it is the segment's one way on
    for s in np.unique(net.src[hw_left]):
        assert set(net.turn[net.src == s].tolist()) <= {N.LEFT, N.UTURN}
    assert hw_left.sum() < 0.05 * (net.road_class[net.src] == hw).sum()
    local = N.ROAD_CLASSES.index("local")
    u = net.turn == N.UTURN
    assert u.any()
    for s in np.unique(net.src[u & (net.road_class[net.src] != local)]):
        # only where every other move is banned (the generator then restores them)
        assert set(net.turn[net.src == s].tolist()) <= {N.LEFT, N.UTURN}
    assert net.signal.any() and not net.signal[net.road_class[net.src] == local].all()
    gap = np.linalg.norm(net.end_xy[net.src] - net.start_xy[net.dst], axis=1)
    assert gap.max() < 1e-9


def test_city_is_deterministic_per_seed():
    a, b = city.make_city(6, 7, seed=3), city.make_city(6, 7, seed=3)
    assert np.array_equal(a.dst, b.dst) and np.allclose(a.length, b.length)


def test_city_bad_input():
    with pytest.raises(ValueError, match="rows and cols"):
        city.make_city(1, 5)
    with pytest.raises(ValueError, match="ban_left"):
        city.make_city(4, 4, ban_left=2.0)


def test_city_scales_to_pittsburgh_size():
    net = city.city_for_size(300_000)
    assert net.num_segments >= 300_000 and net.num_transitions >= 900_000
