"""The highway generator: a gently curving divided road with ramps (see docs/synthetic.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from apekit.data.schema import MapFeatureType
from apekit.data.synthetic.roads.curves import offset_polylines
from apekit.data.synthetic.roads.network import RoadNetwork, TurnKind, successor_table
from apekit.data.synthetic.roads.polylines import PolylineSet, concat_sets, decimate, empty_set, unit


@dataclass(frozen=True)
class HighwayParams:
    """What :func:`build_highway` draws (ranges are sampled uniformly per network)."""

    length_m: Tuple[float, float] = (1000.0, 1200.0)
    lanes_per_direction: Tuple[int, int] = (2, 4)
    lane_width_m: Tuple[float, float] = (3.5, 3.8)
    median_width_m: Tuple[float, float] = (2.0, 12.0)
    shoulder_m: float = 2.5
    min_radius_m: float = 500.0  # tightest curve of the main road
    curve_count: Tuple[int, int] = (1, 4)
    curve_width_m: Tuple[float, float] = (120.0, 300.0)  # length scale of each curvature bump
    on_ramp_probability: float = 0.6  # per carriageway
    off_ramp_probability: float = 0.6  # per carriageway
    aux_lane_length_m: Tuple[float, float] = (150.0, 250.0)
    ramp_length_m: Tuple[float, float] = (150.0, 220.0)
    ramp_angle_rad: Tuple[float, float] = (0.12, 0.25)
    spacing_m: float = 0.5  # lane centre lines
    feature_spacing_m: float = 1.0  # road lines and edges


@dataclass(frozen=True)
class _Road:
    """The drawn cross-section and the two carriageways' reference lines (c = 0 runs along
    the reference, c = 1 against it; both have ``npts`` points)."""

    ref: PolylineSet
    length: float
    npts: int
    lanes: int
    lane_width: float
    median: float

    def index_at(self, s_m: float) -> int:
        return int(np.clip(round(s_m / self.length * (self.npts - 1)), 1, self.npts - 2))


@dataclass(frozen=True)
class _RampPlan:
    """One carriageway's ramps: whether each exists, where, how long, at what angle."""

    has_on: bool
    has_off: bool
    s_on: float
    s_aux_end: float
    s_off: float
    length: np.ndarray  # [on, off]
    angle: np.ndarray  # [on, off]


@dataclass
class _Parts:
    """Lanes, successor pairs and map lines, accumulated section by section."""

    lane_pts: List[np.ndarray] = field(default_factory=list)
    lane_counts: List[np.ndarray] = field(default_factory=list)
    lane_turn: List[int] = field(default_factory=list)
    lane_ends: List[bool] = field(default_factory=list)
    left_nb: List[int] = field(default_factory=list)
    right_nb: List[int] = field(default_factory=list)
    succ: List[Tuple[int, int]] = field(default_factory=list)
    feat_parts: List[Tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    feat_types: List[int] = field(default_factory=list)
    # (kind, lane row it meets, carriageway, reference index, lateral offset, length, angle):
    # "on" meets an aux lane's start, "off" leaves a kerb lane's end.
    ramp_info: List[Tuple[str, int, int, int, float, float, float]] = field(default_factory=list)
    row: int = 0


def _highway_reference(p: HighwayParams, rng: np.random.Generator) -> Tuple[np.ndarray, float]:
    length = float(rng.uniform(*p.length_m))
    n = int(np.ceil(length / p.spacing_m)) + 1
    s = np.linspace(0.0, length, n)
    kappa = np.zeros(n)
    for _ in range(int(rng.integers(p.curve_count[0], p.curve_count[1] + 1))):
        c = rng.uniform(0.1, 0.9) * length
        width = rng.uniform(*p.curve_width_m)
        amp = rng.uniform(0.2, 1.0) / p.min_radius_m * rng.choice([-1.0, 1.0])
        kappa += amp * np.exp(-0.5 * ((s - c) / width) ** 2)
    kappa = np.clip(kappa, -1.0 / p.min_radius_m, 1.0 / p.min_radius_m)
    heading = rng.uniform(-np.pi, np.pi) + np.concatenate(
        [[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))])
    step = np.diff(s)[:, None] * unit(0.5 * (heading[1:] + heading[:-1]))
    pts = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    pts -= pts[n // 2]  # the ego focus (the middle of the road) sits at the origin
    return pts, length


def build_highway(params: HighwayParams, rng: np.random.Generator) -> RoadNetwork:
    """A divided, gently curving multi-lane road with ramps (see docs/synthetic.md)."""
    p = params
    ref_pts, length = _highway_reference(p, rng)
    npts = ref_pts.shape[0]
    n = int(rng.integers(p.lanes_per_direction[0], p.lanes_per_direction[1] + 1))
    w = float(rng.uniform(*p.lane_width_m))
    median = float(rng.uniform(*p.median_width_m))
    ref = PolylineSet.from_points(np.concatenate([ref_pts, ref_pts[::-1]]), np.array([npts, npts]))
    road = _Road(ref, length, npts, n, w, median)
    parts = _Parts()
    for c in range(2):
        _carriageway(p, road, c, _ramp_plan(p, length, rng), parts)
    return _assemble(p, road, parts)


def _ramp_plan(p: HighwayParams, length: float, rng: np.random.Generator) -> _RampPlan:
    """Draw one carriageway's ramps. The off-ramp diverges before the on-ramp starts or after
    the aux lane ends, so the two never cross."""
    has_on = rng.random() < p.on_ramp_probability
    has_off = rng.random() < p.off_ramp_probability
    ramp_len = rng.uniform(*p.ramp_length_m, 2)  # on, off
    ramp_ang = rng.uniform(*p.ramp_angle_rad, 2)
    s_on = rng.uniform(0.30, 0.50) * length
    s_aux_end = s_on + rng.uniform(*p.aux_lane_length_m)
    first_on = s_on - ramp_len[0] if has_on else s_on
    last_on = s_aux_end if has_on else s_on
    before = (0.05 * length, first_on - ramp_len[1] - 20.0)
    after = (last_on + 20.0, length - ramp_len[1] - 10.0)
    options = [r for r in (before, after) if r[1] > r[0]]
    has_off = has_off and bool(options)
    if has_off:
        lo, hi = options[int(rng.integers(len(options)))]
        s_off = rng.uniform(lo, hi)
    else:
        s_off = s_on
    return _RampPlan(has_on, has_off, s_on, s_aux_end, s_off, ramp_len, ramp_ang)


def _carriageway(p: HighwayParams, road: _Road, c: int, plan: _RampPlan, parts: _Parts) -> None:
    """The lanes and lines of carriageway ``c``, in sections between the ramp junctions."""
    i_on, i_off = road.index_at(plan.s_on), road.index_at(plan.s_off)
    breaks = sorted({0, road.npts - 1, i_on, road.index_at(plan.s_aux_end), i_off})
    prev_rows: Optional[np.ndarray] = None  # kerb-first lane rows of the previous section
    for a, b in zip(breaks[:-1], breaks[1:]):
        aux = plan.has_on and a == i_on
        main, offs = _section_lanes(road, c, a, b, aux, prev_rows, parts)
        if aux:
            parts.ramp_info.append(("on", int(main[0] - 1), c, a, float(offs[0]),
                                    float(plan.length[0]), float(plan.angle[0])))
        if plan.has_off and b == i_off:
            parts.ramp_info.append(("off", int(main[0]), c, b, float(offs[1 if aux else 0]),
                                    float(plan.length[1]), float(plan.angle[1])))
        prev_rows = main
        _section_lines(p, road, c, a, b, aux, parts)


def _section_lanes(road: _Road, c: int, a: int, b: int, aux: bool,
                   prev_rows: Optional[np.ndarray], parts: _Parts) -> Tuple[np.ndarray, np.ndarray]:
    """Lanes k = 0 (kerb) .. n-1 of one section, plus k = -1 (an aux lane) if ``aux``; returns
    the rows of the main lanes and every lane's offset from the reference."""
    n, w = road.lanes, road.lane_width
    ks = np.arange(-1 if aux else 0, n)
    offs = road.median / 2 + (n - 1 - ks + 0.5) * w
    pts, cnt = offset_polylines(road.ref, np.full(len(ks), c), offs,
                                start=np.full(len(ks), a), stop=np.full(len(ks), b))
    rows = parts.row + np.arange(len(ks))
    parts.lane_pts.append(pts), parts.lane_counts.append(cnt)
    parts.lane_turn.extend([TurnKind.ROAD] * len(ks))
    parts.lane_ends.extend([bool(aux and k == -1) for k in ks])
    parts.left_nb.extend([int(r + 1) if r + 1 <= rows[-1] else -1 for r in rows])
    parts.right_nb.extend([int(r - 1) if r - 1 >= rows[0] else -1 for r in rows])
    main = rows[1:] if aux else rows  # lanes k = 0..n-1
    if prev_rows is not None:
        parts.succ += list(zip(prev_rows.tolist(), main.tolist()))
    parts.row += len(ks)
    return main, offs


def _section_lines(p: HighwayParams, road: _Road, c: int, a: int, b: int, aux: bool,
                   parts: _Parts) -> None:
    """Median edge, inner yellow line, lane lines, edge line and road edge of one section."""
    n, w, half = road.lanes, road.lane_width, road.median / 2
    line_offs = [half - min(1.0, half), half]
    line_types = [MapFeatureType.ROAD_EDGE_MEDIAN, MapFeatureType.ROAD_LINE_SOLID_SINGLE_YELLOW]
    line_offs += [half + k * w for k in range(1, n)]
    line_types += [MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE] * (n - 1)
    outer = half + n * w
    if aux:
        line_offs += [outer, outer + w + p.shoulder_m]
        line_types += [MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE, MapFeatureType.ROAD_EDGE_BOUNDARY]
    else:
        line_offs += [outer, outer + p.shoulder_m]
        line_types += [MapFeatureType.ROAD_LINE_SOLID_SINGLE_WHITE, MapFeatureType.ROAD_EDGE_BOUNDARY]
    m = len(line_offs)
    parts.feat_parts.append(offset_polylines(road.ref, np.full(m, c), np.asarray(line_offs),
                                             start=np.full(m, a), stop=np.full(m, b)))
    parts.feat_types.extend(line_types)


def _ramp_lines(p: HighwayParams, road: _Road, parts: _Parts) -> Tuple[list, list]:
    """Ramp centre lines and which lane row each meets. A ramp follows the road's curve at a
    growing lateral distance: the lane's offset plus D (1 - u)^2 before an aux lane (u from 0
    to 1 along the ramp), plus D u^2 after a diverge, so it meets the lane tangentially and
    leaves the road at about ``ramp_angle_rad``."""
    ref = road.ref
    ramp_rows, r_parts = [], []
    for kind, r, c, i_ref, off, ramp_m, ang in parts.ramp_info:
        m = int(ramp_m / p.spacing_m)
        if kind == "on":
            idx = np.arange(max(i_ref - m, 0), i_ref + 1)
        else:
            idx = np.arange(i_ref, min(i_ref + m, road.npts - 1) + 1)
        u = (idx - idx[0]) / max(idx[-1] - idx[0], 1)
        bump = (1.0 - u) ** 2 if kind == "on" else u**2
        if idx.size < 10:
            continue
        lateral = off + 0.5 * np.tan(ang) * (idx.size - 1) * p.spacing_m * bump
        g = ref.offsets[c] + idx
        r_parts.append(np.stack([ref.points_m[g, 0] + lateral * ref.sin_h[g],
                                 ref.points_m[g, 1] - lateral * ref.cos_h[g]], axis=1))
        ramp_rows.append((kind, r))
    return r_parts, ramp_rows


def _assemble(p: HighwayParams, road: _Road, parts: _Parts) -> RoadNetwork:
    main_pts, main_counts = np.concatenate(parts.lane_pts), np.concatenate(parts.lane_counts)
    n_main = main_counts.shape[0]
    r_parts, ramp_rows = _ramp_lines(p, road, parts)
    r_pts = np.concatenate(r_parts) if r_parts else np.zeros((0, 2))
    r_cnt = np.array([len(x) for x in r_parts], np.int64)
    lanes = PolylineSet.from_points(np.concatenate([main_pts, r_pts]),
                                    np.concatenate([main_counts, r_cnt]))
    L = lanes.num_polylines
    turn = np.asarray(parts.lane_turn + [0] * len(ramp_rows), np.int64)
    succ = parts.succ
    for j, (kind, r) in enumerate(ramp_rows):
        rr = n_main + j
        turn[rr] = TurnKind.RAMP_ON if kind == "on" else TurnKind.RAMP_OFF
        succ.append((rr, r) if kind == "on" else (r, rr))
    if len(r_cnt):  # ramp edges on both sides
        ramps = PolylineSet.from_points(r_pts, r_cnt)
        k = ramps.num_polylines
        half = road.lane_width / 2 + 1.0
        parts.feat_parts.append(offset_polylines(ramps, np.repeat(np.arange(k), 2),
                                                 np.tile([half, -half], k)))
        parts.feat_types.extend([MapFeatureType.ROAD_EDGE_BOUNDARY] * (2 * k))
    every = max(int(round(p.feature_spacing_m / p.spacing_m)), 1)
    pad = np.full(len(ramp_rows), -1, np.int64)
    return RoadNetwork(
        kind="highway",
        lanes=lanes,
        lane_type=np.full(L, MapFeatureType.LANE_FREEWAY, np.int64),
        lane_width_m=np.full(L, road.lane_width),
        turn=turn,
        is_junction=np.zeros(L, bool),
        successors=successor_table(succ, L),
        left_neighbor=np.concatenate([np.asarray(parts.left_nb, np.int64), pad]),
        right_neighbor=np.concatenate([np.asarray(parts.right_nb, np.int64), pad]),
        lane_ends=np.concatenate([np.asarray(parts.lane_ends, bool), np.zeros(len(ramp_rows), bool)]),
        opposing=np.full((L, 2), -1, np.int64),
        features=concat_sets([decimate(pts, cnt, every) for pts, cnt in parts.feat_parts]),
        feature_type=np.asarray(parts.feat_types, np.int64),
        bike_lanes=empty_set(),
        walkways=empty_set(),
        signals=None,
        focus_m=np.zeros(2),
    )
