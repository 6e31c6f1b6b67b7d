"""The urban grid generator: a jittered grid of signalised junctions (see docs/synthetic.md).

:func:`build_urban_grid` draws the layout and the street reference lines here; the lanes, the
junction connectors, kerbs and crosswalks come from :mod:`~.urban_junctions`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from apekit.data.schema import MapFeatureType
from apekit.data.synthetic.roads.curves import offset_polylines, sample_beziers
from apekit.data.synthetic.roads.network import RoadNetwork, SignalPlan, successor_table
from apekit.data.synthetic.roads.polylines import PolylineSet, concat_sets, decimate, empty_set
from apekit.data.synthetic.roads.urban_junctions import (
    Grid,
    Junctions,
    RoadLanes,
    build_junctions,
    connector_lanes,
    road_lanes,
)
from apekit.typing import NDArrayFloat


@dataclass(frozen=True)
class UrbanGridParams:
    """What :func:`build_urban_grid` draws (ranges are sampled uniformly per network)."""

    nodes_per_side: Tuple[int, int] = (3, 4)
    block_length_m: Tuple[float, float] = (60.0, 120.0)
    two_lane_street_probability: float = 0.4  # a street has 2 lanes per direction, else 1
    lane_width_m: Tuple[float, float] = (3.1, 3.6)
    node_jitter_m: float = 3.0
    bowed_street_probability: float = 0.25
    bow_m: Tuple[float, float] = (2.0, 7.0)
    stub_length_m: float = 100.0
    junction_margin_m: Tuple[float, float] = (3.0, 5.0)
    bike_lanes: bool = True
    bike_lane_width_m: float = 1.5
    sidewalk_offset_m: float = 2.0
    signal_green_s: Tuple[float, float] = (15.0, 30.0)
    yellow_s: float = 3.0
    all_red_s: float = 1.0
    spacing_m: float = 0.5  # lane centre lines
    feature_spacing_m: float = 1.0  # road lines, edges, bike lanes, sidewalks
    # Variations (the defaults draw nothing): green time of the column streets' phase (else
    # signal_green_s, as for the rows); one more lane per direction on a street; grid columns
    # sheared by this angle (random sign) so streets cross obliquely; a diagonal street across
    # a block (between opposite corners), making 5- to 8-way junctions.
    cross_green_s: Optional[Tuple[float, float]] = None
    extra_lane_probability: float = 0.0
    skew_rad: Tuple[float, float] = (0.0, 0.0)
    diagonal_probability: float = 0.0

    @property
    def irregular(self) -> bool:
        """Junctions may have other than four approaches at right angles."""
        return self.skew_rad[1] > 0 or self.diagonal_probability > 0


def build_urban_grid(params: UrbanGridParams, rng: np.random.Generator) -> RoadNetwork:
    """A jittered grid of signalised junctions, 4-way unless the parameters ask for skewed or
    diagonal streets (see docs/synthetic.md)."""
    p = params
    grid = _layout(p, rng)
    bike_w = p.bike_lane_width_m if p.bike_lanes else 0.0
    ref, coarse = _street_references(p, grid, bike_w, rng)
    road = road_lanes(ref, grid)
    junc = build_junctions(grid, ref, road, bike_w)
    lanes, turn, succ_pairs = connector_lanes(road, junc, p.spacing_m)
    features, feature_type = _street_features(p, grid, coarse, junc, bike_w)
    bike, walk = _paths(p, grid, coarse, bike_w)
    signals = _signal_plan(p, grid, junc, rng)
    # Ego focus: an approach to a junction near the middle of the grid.
    node_xy = grid.node_xy[:grid.n_grid]
    mid = int(np.argmin(np.linalg.norm(node_xy - node_xy.mean(axis=0), axis=1)))
    focus = grid.node_xy[mid] + rng.normal(0, 25.0, 2)
    return _assemble(grid, road, junc, lanes, turn, succ_pairs, features, feature_type,
                     bike, walk, signals, focus)


def _layout(p: UrbanGridParams, rng: np.random.Generator) -> Grid:
    """Junction nodes (jittered grid, then one stub end per street end) and street segments."""
    nx = int(rng.integers(p.nodes_per_side[0], p.nodes_per_side[1] + 1))
    ny = int(rng.integers(p.nodes_per_side[0], p.nodes_per_side[1] + 1))
    gx = np.concatenate([[0.0], np.cumsum(rng.uniform(*p.block_length_m, nx - 1))])
    gy = np.concatenate([[0.0], np.cumsum(rng.uniform(*p.block_length_m, ny - 1))])
    gx -= gx.mean()
    gy -= gy.mean()
    w = float(rng.uniform(*p.lane_width_m))
    lanes_col = np.where(rng.random(nx) < p.two_lane_street_probability, 2, 1)  # streets along y
    lanes_row = np.where(rng.random(ny) < p.two_lane_street_probability, 2, 1)  # streets along x
    if p.extra_lane_probability > 0:
        lanes_col = lanes_col + (rng.random(nx) < p.extra_lane_probability)
        lanes_row = lanes_row + (rng.random(ny) < p.extra_lane_probability)
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    skew = float(rng.uniform(*p.skew_rad) * rng.choice([-1.0, 1.0])) if p.skew_rad[1] > 0 else 0.0
    if skew:
        X = X + Y * np.tan(skew)
    grid = np.stack([X, Y], axis=-1).reshape(-1, 2) + rng.normal(0, p.node_jitter_m, (nx * ny, 2))
    # Streets (grid node id i * ny + j): rows west -> east, then columns south -> north, each
    # with a stub road beyond both ends of the grid.
    col_dir = (np.sin(skew), np.cos(skew)) if skew else (0.0, 1.0)
    streets = [([i * ny + j for i in range(nx)], (1.0, 0.0), int(lanes_row[j]), 0) for j in range(ny)]
    streets += [([i * ny + j for j in range(ny)], col_dir, int(lanes_col[i]), 1) for i in range(nx)]
    stubs: List[NDArrayFloat] = []
    seg: List[Tuple[int, int, int, int]] = []  # (node a, node b, lanes per direction, axis)
    nid = nx * ny
    for chain, direction, n_lanes, axis in streets:
        step = p.stub_length_m * np.asarray(direction)
        stubs += [grid[chain[0]] - step, grid[chain[-1]] + step]
        chain = [nid] + chain + [nid + 1]
        nid += 2
        seg += [(a, b, n_lanes, axis) for a, b in zip(chain[:-1], chain[1:])]
    if p.diagonal_probability > 0:
        seg += _diagonals(p, nx, ny, rng)
    node_xy = np.concatenate([grid, np.asarray(stubs)], axis=0)
    theta = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    a, b, n, ax = (np.asarray(col) for col in zip(*seg))
    return Grid(node_xy=node_xy @ rot.T, n_grid=nx * ny, seg_a=a, seg_b=b, seg_n=n, seg_axis=ax,
                lane_width_m=w)


def _diagonals(p: UrbanGridParams, nx: int, ny: int, rng: np.random.Generator
               ) -> List[Tuple[int, int, int, int]]:
    """One-lane diagonal streets across some blocks, either between the block's south-west and
    north-east corners (signal group 0) or its south-east and north-west ones (group 1)."""
    i, j = (a.ravel() for a in np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij"))
    has = rng.random(i.size) < p.diagonal_probability
    rising = rng.random(i.size) < 0.5
    out = []
    for ii, jj, up in zip(i[has], j[has], rising[has]):
        if up:
            out.append((int(ii * ny + jj), int((ii + 1) * ny + jj + 1), 1, 0))
        else:
            out.append((int((ii + 1) * ny + jj), int(ii * ny + jj + 1), 1, 1))
    return out


def _junction_radius(p: UrbanGridParams, g: Grid, bike_w: float, rng: np.random.Generator
                     ) -> NDArrayFloat:
    """``[nodes]`` distance from each junction centre at which its streets start: half the
    widest crossing road (over the tangent of half the narrowest angle between neighbouring
    streets, on irregular grids) plus a margin; stub ends have none."""
    w = g.lane_width_m
    widest = np.zeros(g.node_xy.shape[0])
    np.maximum.at(widest, g.seg_a, g.seg_n * w + bike_w)
    np.maximum.at(widest, g.seg_b, g.seg_n * w + bike_w)
    if p.irregular:
        widest = widest / np.tan(0.5 * _narrowest_angle(g))
    radius = widest + rng.uniform(*p.junction_margin_m, g.node_xy.shape[0])
    radius[g.n_grid:] = 0.0
    return radius


def _narrowest_angle(g: Grid) -> NDArrayFloat:
    """``[nodes]`` smallest angle between neighbouring streets at each node (pi if fewer than
    two streets)."""
    out = np.full(g.node_xy.shape[0], np.pi)
    d = g.node_xy[g.seg_b] - g.node_xy[g.seg_a]
    for x in range(g.n_grid):
        h = np.sort(np.concatenate([np.arctan2(d[g.seg_a == x, 1], d[g.seg_a == x, 0]),
                                    np.arctan2(-d[g.seg_b == x, 1], -d[g.seg_b == x, 0])]))
        if h.size >= 2:
            out[x] = np.diff(np.concatenate([h, [h[0] + 2 * np.pi]])).min()
    return np.clip(out, 0.3, np.pi)


def _street_references(p: UrbanGridParams, g: Grid, bike_w: float, rng: np.random.Generator
                       ) -> Tuple[PolylineSet, PolylineSet]:
    """Street reference lines trimmed at the junctions (some bowed), at lane and at feature
    spacing."""
    nseg = g.seg_a.shape[0]
    radius = _junction_radius(p, g, bike_w, rng)
    A, B = g.node_xy[g.seg_a], g.node_xy[g.seg_b]
    u = B - A
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    P0 = A + radius[g.seg_a][:, None] * u
    P3 = B - radius[g.seg_b][:, None] * u
    left = np.stack([-u[:, 1], u[:, 0]], axis=1)
    bow = np.where(rng.random(nseg) < p.bowed_street_probability,
                   rng.uniform(*p.bow_m, nseg) * rng.choice([-1.0, 1.0], nseg), 0.0)
    bow = np.where(g.seg_a >= g.n_grid, 0.0, bow)  # stubs stay straight
    bow = np.where(g.seg_b >= g.n_grid, 0.0, bow)
    ctrl = np.stack([P0, P0 + (P3 - P0) / 3 + 0.75 * bow[:, None] * left,
                     P0 + 2 * (P3 - P0) / 3 + 0.75 * bow[:, None] * left, P3], axis=1)
    return (PolylineSet.from_points(*sample_beziers(ctrl, p.spacing_m)),
            PolylineSet.from_points(*sample_beziers(ctrl, p.feature_spacing_m)))


def _street_features(p: UrbanGridParams, g: Grid, coarse: PolylineSet, junc: Junctions,
                     bike_w: float) -> Tuple[PolylineSet, np.ndarray]:
    """Road lines and edges along each street, corner kerbs and crosswalks, with their types."""
    w = g.lane_width_m
    # Offsets to the right of A->B (negative: left).
    line_seg, line_off, line_type = [], [], []

    def line(sgi: int, off: float, kind: MapFeatureType) -> None:
        line_seg.append(sgi), line_off.append(off), line_type.append(kind)

    for sgi in range(g.seg_a.shape[0]):
        n = int(g.seg_n[sgi])
        line(sgi, 0.0, MapFeatureType.ROAD_LINE_SOLID_DOUBLE_YELLOW)
        for k in range(1, n):
            for sgn in (1.0, -1.0):
                line(sgi, sgn * k * w, MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE)
        for sgn in (1.0, -1.0):
            if p.bike_lanes:
                line(sgi, sgn * n * w, MapFeatureType.ROAD_LINE_SOLID_SINGLE_WHITE)
            line(sgi, sgn * (n * w + bike_w), MapFeatureType.ROAD_EDGE_BOUNDARY)
    line_pts, line_counts = offset_polylines(coarse, np.asarray(line_seg), np.asarray(line_off))
    corner_pts, corner_counts = sample_beziers(junc.corner_controls(), p.feature_spacing_m)
    cw_pts = np.concatenate(junc.crosswalks)
    cw_counts = np.full(len(junc.crosswalks), 5, np.int64)
    features = concat_sets([(line_pts, line_counts), (corner_pts, corner_counts),
                            (cw_pts, cw_counts)])
    feature_type = np.concatenate([
        np.asarray(line_type, np.int64),
        np.full(len(corner_counts), MapFeatureType.ROAD_EDGE_BOUNDARY, np.int64),
        np.full(len(junc.crosswalks), MapFeatureType.CROSSWALK, np.int64),
    ])
    return features, feature_type


def _paths(p: UrbanGridParams, g: Grid, coarse: PolylineSet, bike_w: float
           ) -> Tuple[PolylineSet, PolylineSet]:
    """Bike lanes (per direction, beside the kerb lane) and sidewalks (both sides)."""
    nseg = g.seg_a.shape[0]
    both = np.repeat(np.arange(nseg), 2)
    rev = np.tile([False, True], nseg)
    kerb = g.seg_n[both] * g.lane_width_m
    if p.bike_lanes:
        bike = PolylineSet.from_points(*offset_polylines(coarse, both, kerb + bike_w / 2, rev))
    else:
        bike = empty_set()
    walk = PolylineSet.from_points(*decimate(*offset_polylines(
        coarse, both, kerb + bike_w + p.sidewalk_offset_m, rev), 2))
    return bike, walk


def _signal_plan(p: UrbanGridParams, g: Grid, junc: Junctions, rng: np.random.Generator
                 ) -> SignalPlan:
    """Fixed-time two-phase signals, one group per street axis, random green times and offsets."""
    green = rng.uniform(*p.signal_green_s, (g.n_grid, 2))
    if p.cross_green_s is not None:
        green[:, 1] = rng.uniform(*p.cross_green_s, g.n_grid)
    cycle = green.sum(axis=1) + 2 * (p.yellow_s + p.all_red_s)
    return SignalPlan(
        lane=np.asarray(junc.ctrl_lane, np.int64), junction=np.asarray(junc.ctrl_junction, np.int64),
        group=np.asarray(junc.ctrl_group, np.int64), green_s=green,
        offset_s=rng.uniform(0, 1, g.n_grid) * cycle, yellow_s=p.yellow_s, all_red_s=p.all_red_s,
    )


def _assemble(g: Grid, road: RoadLanes, junc: Junctions, lanes: PolylineSet, turn, succ_pairs,
              features, feature_type, bike, walk, signals, focus) -> RoadNetwork:
    L = lanes.num_polylines
    nconn = L - road.count
    pad = np.full(nconn, -1, np.int64)
    return RoadNetwork(
        kind="urban_grid",
        lanes=lanes,
        lane_type=np.full(L, MapFeatureType.LANE_SURFACE_STREET, np.int64),
        lane_width_m=np.full(L, g.lane_width_m),
        turn=turn,
        is_junction=np.concatenate([np.zeros(road.count, bool), np.ones(nconn, bool)]),
        successors=successor_table(succ_pairs, L),
        left_neighbor=np.concatenate([road.left, pad]),
        right_neighbor=np.concatenate([road.right, pad]),
        lane_ends=np.zeros(L, bool),
        opposing=np.concatenate([junc.opposing, np.full((nconn, 2), -1, np.int64)]),
        features=features,
        feature_type=feature_type,
        bike_lanes=bike,
        walkways=walk,
        signals=signals,
        focus_m=focus,
    )
