"""Synthetic city generator: a road hierarchy on a jittered grid, vectorised NumPy.

The city is a ``rows x cols`` grid of junctions. Every street line (a grid row or column) has a
class: every ``highway_every``-th line is an expressway (80-100 km/h, 2-3 lanes), every
``arterial_every``-th a primary arterial (50-60 km/h, 2-3 lanes), the line halfway between
arterials a one-way local street (alternating direction), the rest two-way local streets
(30-40 km/h, 1-2 lanes); speed and lanes are drawn per line. Junctions of two major lines have traffic lights. Turn
restrictions: U-turns only on two-way local streets away from signals (or where nothing else
is possible), no left turns off an
expressway, and a random fraction ``ban_left`` of left turns at signalled junctions banned.

``make_city(rows=294, cols=294)`` gives about 300,000 segments and 900,000 transitions (the size
of the Pittsburgh network in Ziebart et al. 2008); :func:`city_for_size` picks the grid.
"""

from __future__ import annotations

import math

import numpy as np

from .network import LEFT, ROAD_CLASSES, UTURN, RoadNetwork, classify_turns

__all__ = ["city_for_size", "make_city"]

_HIGHWAY, _ARTERIAL, _LOCAL = (
    ROAD_CLASSES.index("motorway"),
    ROAD_CLASSES.index("primary"),
    ROAD_CLASSES.index("local"),
)


def _line_classes(n: int, highway_every: int, arterial_every: int):
    i = np.arange(n)
    cls = np.full(n, _LOCAL)
    cls[i % arterial_every == 0] = _ARTERIAL
    cls[i % highway_every == 0] = _HIGHWAY
    half = arterial_every // 2
    oneway = (cls == _LOCAL) & (half > 0) & (i % arterial_every == half)
    direction = np.where((i // arterial_every) % 2 == 0, 1, -1)  # +1: increasing index
    return cls, oneway, direction


def make_city(
    rows: int = 24,
    cols: int = 24,
    *,
    spacing: float = 150.0,
    jitter: float = 20.0,
    highway_every: int = 12,
    arterial_every: int = 4,
    ban_left: float = 0.1,
    seed: int = 0,
) -> RoadNetwork:
    """Generate a synthetic city (see module doc). Returns a validated :class:`RoadNetwork`."""
    if rows < 2 or cols < 2:
        raise ValueError(f"make_city: rows and cols must be >= 2, got rows={rows}, cols={cols}")
    if spacing <= 0 or jitter < 0 or jitter >= spacing / 2:
        raise ValueError("make_city: need spacing > 0 and 0 <= jitter < spacing / 2")
    if highway_every < 1 or arterial_every < 1:
        raise ValueError("make_city: highway_every and arterial_every must be >= 1")
    if not 0.0 <= ban_left <= 1.0:
        raise ValueError(f"make_city: ban_left must lie in [0, 1], got {ban_left}")
    rng = np.random.default_rng(seed)
    n_nodes = rows * cols
    rr, cc = np.divmod(np.arange(n_nodes), cols)
    pos = np.stack([cc * spacing, rr * spacing], 1) + rng.uniform(-jitter, jitter, (n_nodes, 2))
    row_cls, row_oneway, row_dir = _line_classes(rows, highway_every, arterial_every)
    col_cls, col_oneway, col_dir = _line_classes(cols, highway_every, arterial_every)
    # per line: speed and lanes vary within a class, so the three feature groups differ
    line_speed = {_HIGHWAY: [80.0, 100.0], _ARTERIAL: [50.0, 60.0], _LOCAL: [30.0, 40.0]}
    line_lanes = {_HIGHWAY: [2, 3], _ARTERIAL: [2, 3], _LOCAL: [1, 1, 2]}

    def line_props(classes):
        speed = np.array([rng.choice(line_speed[c]) for c in classes])
        lanes = np.array([rng.choice(line_lanes[c]) for c in classes])
        return speed, lanes

    row_speed, row_lanes = line_props(row_cls)
    col_speed, col_lanes = line_props(col_cls)

    # undirected pieces: horizontal (r, c)-(r, c+1) on row line r, vertical (r, c)-(r+1, c)
    hr, hc = np.divmod(np.arange(rows * (cols - 1)), cols - 1)
    h_a, h_b = hr * cols + hc, hr * cols + hc + 1
    vr, vc = np.divmod(np.arange((rows - 1) * cols), cols)
    v_a, v_b = vr * cols + vc, (vr + 1) * cols + vc
    a = np.concatenate([h_a, v_a])
    b = np.concatenate([h_b, v_b])
    cls = np.concatenate([row_cls[hr], col_cls[vc]])
    oneway = np.concatenate([row_oneway[hr], col_oneway[vc]])
    direction = np.concatenate([row_dir[hr], col_dir[vc]])
    piece_speed = np.concatenate([row_speed[hr], col_speed[vc]])
    piece_lanes = np.concatenate([row_lanes[hr], col_lanes[vc]])

    fwd = ~oneway | (direction > 0)
    bwd = ~oneway | (direction < 0)
    u = np.concatenate([a[fwd], b[bwd]])
    v = np.concatenate([b[fwd], a[bwd]])
    seg_cls = np.concatenate([cls[fwd], cls[bwd]])
    speed_kmh = np.concatenate([piece_speed[fwd], piece_speed[bwd]])
    lanes = np.concatenate([piece_lanes[fwd], piece_lanes[bwd]])
    start_xy, end_xy = pos[u], pos[v]
    length = np.linalg.norm(end_xy - start_xy, axis=1)
    n_seg = u.size

    # junction control: both crossing lines major
    major_node = (row_cls[rr] != _LOCAL) & (col_cls[cc] != _LOCAL)

    # candidate transitions: segment s (ending at node v[s]) -> every segment leaving v[s]
    order = np.argsort(u, kind="stable")
    out_count = np.bincount(u, minlength=n_nodes)
    out_start = np.concatenate([[0], np.cumsum(out_count)[:-1]])
    k = out_count[v]
    src = np.repeat(np.arange(n_seg), k)
    offs = np.arange(src.size) - np.repeat(np.cumsum(k) - k, k)
    dst = order[out_start[v[src]] + offs]
    turn = classify_turns(start_xy, end_xy, src, dst)
    turn = np.where(v[dst] == u[src], UTURN, turn)
    # U-turns only on two-way local streets, or where no other move exists
    other = np.bincount(src, weights=(turn != UTURN), minlength=n_seg)
    two_way_local = (seg_cls == _LOCAL) & np.concatenate([~oneway[fwd], ~oneway[bwd]])
    keep = (turn != UTURN) | (other[src] == 0) | (two_way_local[src] & ~major_node[v[src]])
    keep &= ~((seg_cls[src] == _HIGHWAY) & (turn == LEFT))
    signal = major_node[v[src]]
    banned = signal & (turn == LEFT) & (rng.random(src.size) < ban_left)
    keep &= ~banned
    # never strand a segment: if all its moves got banned, restore them
    left_over = np.bincount(src, weights=keep, minlength=n_seg)
    keep |= left_over[src] == 0
    ids = np.char.add(np.char.add(u.astype(str), ">"), v.astype(str)).astype(object)
    return RoadNetwork(
        segment_ids=ids,
        length=length,
        speed=speed_kmh / 3.6,
        lanes=lanes.astype(np.int64),
        road_class=seg_cls.astype(np.int64),
        start_xy=start_xy,
        end_xy=end_xy,
        src=src[keep].astype(np.int64),
        dst=dst[keep].astype(np.int64),
        turn=turn[keep].astype(np.int64),
        signal=signal[keep],
        shapes=None,
        name=f"city{rows}x{cols}",
    ).validate()


def city_for_size(num_segments: int, **kwargs) -> RoadNetwork:
    """A square city with at least about ``num_segments`` segments (about 3.48 per junction)."""
    side = max(2, int(math.ceil(math.sqrt(num_segments / 3.48))))
    return make_city(rows=side, cols=side, **kwargs)
