"""Lanes and junctions of the urban grid: road lanes along the streets, then per junction the
straight / left / right connector lanes, opposing lanes, signal groups, corner kerbs and
crosswalks. Left turns come from the leftmost lane, right turns from the kerb lane."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Tuple

import numpy as np

from apekit.data.synthetic.roads.curves import offset_polylines, sample_beziers, tangent_bezier
from apekit.data.synthetic.roads.network import TurnKind
from apekit.data.synthetic.roads.polylines import PolylineSet, wrap_angle
from apekit.typing import NDArrayFloat, NDArrayInt


@dataclass(frozen=True)
class Grid:
    """Nodes (grid junctions first, then stub ends) and the street segments between them.

    ``seg_n`` is the number of lanes per direction, ``seg_axis`` 0 for a street along a grid
    row and 1 along a column (it is also the street's signal group).
    """

    node_xy: NDArrayFloat
    n_grid: int
    seg_a: NDArrayInt
    seg_b: NDArrayInt
    seg_n: NDArrayInt
    seg_axis: NDArrayInt
    lane_width_m: float


@dataclass(frozen=True)
class RoadLanes:
    """The street lanes: per segment, direction +1 (A->B) lanes k = 0 (kerb) .. n-1, then
    direction -1; with their neighbours and end poses."""

    points_m: NDArrayFloat
    counts: NDArrayInt
    first_of_seg: NDArrayInt
    seg_n: NDArrayInt
    left: NDArrayInt
    right: NDArrayInt
    end_xy: NDArrayFloat
    start_xy: NDArrayFloat
    end_h: NDArrayFloat
    start_h: NDArrayFloat

    @property
    def count(self) -> int:
        return int(self.counts.shape[0])

    def group(self, seg: int, direction: int) -> np.ndarray:
        """Lane rows of one (segment, direction) group, kerb lane first."""
        base = self.first_of_seg[seg] + (0 if direction > 0 else self.seg_n[seg])
        return base + np.arange(self.seg_n[seg])


@dataclass
class Junctions:
    """What the junctions add, accumulated junction by junction."""

    opposing: NDArrayInt
    conn_in: List[int] = field(default_factory=list)
    conn_out: List[int] = field(default_factory=list)
    conn_turn: List[int] = field(default_factory=list)
    ctrl_lane: List[int] = field(default_factory=list)
    ctrl_junction: List[int] = field(default_factory=list)
    ctrl_group: List[int] = field(default_factory=list)
    corners: List[Tuple[NDArrayFloat, float, NDArrayFloat, float]] = field(default_factory=list)
    crosswalks: List[NDArrayFloat] = field(default_factory=list)

    def corner_controls(self) -> NDArrayFloat:
        """``[C, 4, 2]`` Bézier controls of the corner kerbs."""
        p0, h0, p3, h3 = (np.asarray(x) for x in zip(*self.corners))
        return tangent_bezier(p0, h0, p3, h3)


def road_lanes(ref: PolylineSet, g: Grid) -> RoadLanes:
    """The lanes along every street segment, offset from its reference line."""
    nseg, w = g.seg_a.shape[0], g.lane_width_m
    lane_seg = np.repeat(np.arange(nseg), 2 * g.seg_n)
    first = np.concatenate([[0], np.cumsum(2 * g.seg_n)[:-1]])
    within = np.arange(lane_seg.shape[0]) - first[lane_seg]
    n_l = g.seg_n[lane_seg]
    lane_dir = np.where(within < n_l, 1, -1)
    lane_k = np.where(within < n_l, within, within - n_l)
    pts, counts = offset_polylines(ref, lane_seg, (n_l - lane_k - 0.5) * w, lane_dir < 0)
    n = lane_seg.shape[0]
    left = np.full(n, -1, np.int64)
    right = np.full(n, -1, np.int64)
    has_left = lane_k < n_l - 1
    left[has_left] = np.flatnonzero(has_left) + 1
    has_right = lane_k > 0
    right[has_right] = np.flatnonzero(has_right) - 1
    end_idx = np.cumsum(counts) - 1
    start_idx = end_idx - counts + 1
    d_end = pts[end_idx] - pts[end_idx - 1]
    d_start = pts[start_idx + 1] - pts[start_idx]
    return RoadLanes(pts, counts, first, g.seg_n, left, right, pts[end_idx], pts[start_idx],
                     np.arctan2(d_end[:, 1], d_end[:, 0]), np.arctan2(d_start[:, 1], d_start[:, 0]))


def build_junctions(g: Grid, ref: PolylineSet, road: RoadLanes, bike_w: float) -> Junctions:
    """Connectors, opposing lanes, signal groups, corners and crosswalks of every junction."""
    junc = Junctions(opposing=np.full((road.count, 2), -1, np.int64))
    edge_off = g.seg_n * g.lane_width_m + bike_w
    for x in range(g.n_grid):
        appr = _approaches(x, g, ref, road)
        _connect(x, appr, g, road, junc)
        _kerbs(appr, edge_off, junc)
    return junc


def _approaches(x: int, g: Grid, ref: PolylineSet, road: RoadLanes) -> list:
    """Each street meeting junction ``x`` as (segment, incoming lanes, outgoing lanes, outward
    end point, outward heading), sorted counter-clockwise by heading."""
    appr = []
    for sgi in np.flatnonzero((g.seg_a == x) | (g.seg_b == x)):
        at_a = g.seg_a[sgi] == x
        if at_a:
            e, h_out = ref.points_m[ref.offsets[sgi]], ref.heading_rad[ref.offsets[sgi]]
        else:
            last = ref.offsets[sgi + 1] - 1
            e, h_out = ref.points_m[last], ref.heading_rad[last] + np.pi
        appr.append((sgi, road.group(sgi, -1 if at_a else 1), road.group(sgi, 1 if at_a else -1),
                     e, float(h_out)))
    appr.sort(key=lambda a: np.arctan2(np.sin(a[4]), np.cos(a[4])))
    return appr


def _connect(x: int, appr: list, g: Grid, road: RoadLanes, junc: Junctions) -> None:
    """Connector lanes from each approach to every other one (no U-turns), the opposing lanes
    of straight movements and the signal group of every incoming lane."""
    for ai, (sgi, incoming, _, _, _) in enumerate(appr):
        junc.ctrl_lane.extend(incoming.tolist())
        junc.ctrl_junction.extend([x] * len(incoming))
        junc.ctrl_group.extend([g.seg_axis[sgi]] * len(incoming))
        h_in = road.end_h[incoming[0]]
        for bj, (_, opp_in, outgoing, _, _) in enumerate(appr):
            if bj == ai:
                continue
            dh = float(wrap_angle(road.start_h[outgoing[0]] - h_in))
            if abs(dh) > 0.75 * np.pi:
                continue
            if abs(dh) < 0.25 * np.pi:
                kind = TurnKind.STRAIGHT
                nout = len(outgoing)
                pairs = [(incoming[k], outgoing[min(k, nout - 1)]) for k in range(len(incoming))]
                # opp_in: the lanes entering from straight across.
                junc.opposing[incoming, : min(2, len(opp_in))] = opp_in[:2]
            elif dh > 0:
                kind = TurnKind.LEFT
                pairs = [(incoming[-1], outgoing[-1])]
            else:
                kind = TurnKind.RIGHT
                pairs = [(incoming[0], outgoing[0])]
            for a_, b_ in pairs:
                junc.conn_in.append(int(a_)), junc.conn_out.append(int(b_))
                junc.conn_turn.append(int(kind))


def _kerbs(appr: list, edge_off: NDArrayFloat, junc: Junctions) -> None:
    """A corner kerb from each approach's left edge to the next approach's right edge, and a
    crosswalk across each approach between the lane ends and the junction centre."""
    for ai, (sgi, _, _, e, h_out) in enumerate(appr):
        nxt = appr[(ai + 1) % len(appr)]
        lft = np.array([-np.sin(h_out), np.cos(h_out)])
        nh = nxt[4]
        rgt = np.array([np.sin(nh), -np.cos(nh)])
        junc.corners.append((e + edge_off[sgi] * lft, h_out + np.pi,
                             nxt[3] + edge_off[nxt[0]] * rgt, nh))
        fwd = -np.array([np.cos(h_out), np.sin(h_out)])
        half = edge_off[sgi]
        q0, q1 = e + 0.5 * fwd, e + 3.5 * fwd
        junc.crosswalks.append(np.stack([q0 + half * lft, q0 - half * lft, q1 - half * lft,
                                         q1 + half * lft, q0 + half * lft]))


def connector_lanes(road: RoadLanes, junc: Junctions, spacing_m: float
                    ) -> Tuple[PolylineSet, NDArrayInt, List[Tuple[int, int]]]:
    """All lanes (road lanes, then connectors), their turn kinds and successor pairs."""
    conn_in = np.asarray(junc.conn_in, np.int64)
    conn_out = np.asarray(junc.conn_out, np.int64)
    ctrl = tangent_bezier(road.end_xy[conn_in], road.end_h[conn_in],
                          road.start_xy[conn_out], road.start_h[conn_out])
    conn_pts, conn_counts = sample_beziers(ctrl, spacing_m)
    lanes = PolylineSet.from_points(np.concatenate([road.points_m, conn_pts]),
                                    np.concatenate([road.counts, conn_counts]))
    rows = road.count + np.arange(conn_in.shape[0])
    succ = list(zip(conn_in.tolist(), rows.tolist())) + list(zip(rows.tolist(), conn_out.tolist()))
    turn = np.concatenate([np.zeros(road.count, np.int64), np.asarray(junc.conn_turn, np.int64)])
    return lanes, turn, succ
