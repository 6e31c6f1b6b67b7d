"""Procedural road networks for the synthetic traffic domains.

A network is a *lane graph* (lane centre lines with successors and same-direction neighbours)
plus the map furniture a real HD map carries (road lines, road edges, crosswalks, bike lanes)
and, for urban networks, a traffic-signal plan. Everything is in metres, in a world frame with
the network roughly centred on the origin; headings are radians counter-clockwise from +x.
Traffic drives on the right (a left-hand-traffic domain is the mirror image, see
:mod:`apekit.data.synthetic.presets`).

Two generators:

- :func:`build_urban_grid`: a jittered grid of 4-way junctions every 60-120 m (block lengths
  drawn per row and column), 1-2 lanes per direction per street, some streets gently bowed,
  stub roads leaving the grid at its border. Every junction has straight, left and right
  connector lanes (cubic Béziers fitted to the lane end tangents, close to circular arcs),
  road-edge corner curves, crosswalks and a two-phase signal plan. Left turns come from the
  leftmost lane, right turns from the kerb lane.
- :func:`build_highway`: a 1-1.2 km, gently curving divided road (curvature integrated from a
  few smooth bumps, radius >= ``min_radius_m``), 2-4 lanes per direction, a median, and per
  carriageway an optional on-ramp feeding an auxiliary lane that ends (vehicles must merge) and
  an optional off-ramp diverging from the kerb lane. Ramps follow the road's curve at a
  lateral distance growing quadratically to ~15-30 m, and never cross each other.

Lane centre lines are sampled every ``spacing_m`` (0.5 m), road lines, edges and bike lanes
every ``feature_spacing_m`` (1 m). Lanes of one road section share their sampling, so a position
on a lane maps to the same cross-section on its neighbour (:meth:`PolylineSet.transfer`),
which is how lane changes move between lanes. Map feature types are UniTraj's codes
(:class:`~apekit.data.schema.MapFeatureType`): ``LANE_SURFACE_STREET`` / ``LANE_FREEWAY`` /
``LANE_BIKE_LANE``, broken single white lines between same-direction lanes, a solid double
yellow centre line (city) or solid single yellow inner line (highway), solid white edge lines,
``ROAD_EDGE_BOUNDARY`` kerbs, ``ROAD_EDGE_MEDIAN`` and ``CROSSWALK`` polygons.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import List, Optional, Sequence, Tuple

import numpy as np

from apekit.data.schema import MapFeatures, MapFeatureType
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt

#: Gap in metres between consecutive polylines on the global arc-length axis of a
#: :class:`PolylineSet` (keeps that axis strictly increasing across polylines).
_GLOBAL_GAP_M = 1.0


class TurnKind(IntEnum):
    """What a lane does, for routing: ordinary road lanes are ``ROAD``."""

    ROAD = 0
    STRAIGHT = 1  # straight junction connector
    LEFT = 2  # left-turn junction connector
    RIGHT = 3  # right-turn junction connector
    RAMP_ON = 4  # on-ramp feeding an auxiliary lane
    RAMP_OFF = 5  # off-ramp diverging from a kerb lane

    @property
    def is_turn(self) -> bool:
        return self in (TurnKind.LEFT, TurnKind.RIGHT, TurnKind.RAMP_OFF)


class SignalState(IntEnum):
    """Signal state codes, numbered as Waymo's ``TrafficSignalLaneState``."""

    UNKNOWN = 0
    STOP = 4
    CAUTION = 5
    GO = 6


# --------------------------------------------------------------------------------------------
# Polyline sets
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PolylineSet:
    """``K`` polylines, flattened, with arc length and tangent heading per point.

    Polyline ``k`` owns ``points_m[offsets[k]:offsets[k+1]]``. ``global_arc_m`` lays all
    polylines end to end on one increasing axis (``base_m[k] + arc_m``), so that a batch of
    ``(k, s)`` queries is one ``np.interp`` per coordinate.

    Attributes:
        points_m: ``[P, 2]`` x, y in metres.
        offsets: ``[K + 1]`` int64.
        arc_m: ``[P]`` arc length from the start of the point's own polyline, metres.
        heading_rad: ``[P]`` tangent direction at each point.
        length_m: ``[K]`` polyline lengths.
        base_m: ``[K]`` start of each polyline on the global axis.
        global_arc_m: ``[P]`` ``base_m[k] + arc_m``, strictly increasing.
        cos_h, sin_h: ``[P]`` cosine and sine of ``heading_rad``.
    """

    points_m: NDArrayFloat
    offsets: NDArrayInt
    arc_m: NDArrayFloat
    heading_rad: NDArrayFloat
    length_m: NDArrayFloat
    base_m: NDArrayFloat
    global_arc_m: NDArrayFloat
    cos_h: NDArrayFloat
    sin_h: NDArrayFloat

    @property
    def num_polylines(self) -> int:
        return int(self.length_m.shape[0])

    @property
    def counts(self) -> NDArrayInt:
        return np.diff(self.offsets)

    @staticmethod
    def from_points(points_m: NDArrayFloat, counts: NDArrayInt) -> "PolylineSet":
        """Build from ``[P, 2]`` flattened points and ``[K]`` per-polyline counts (each >= 2)."""
        points_m = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 2)
        counts = np.asarray(counts, dtype=np.int64).reshape(-1)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        p = points_m.shape[0]
        if p == 0:
            z = np.zeros(0)
            return PolylineSet(np.zeros((0, 2)), offsets, z, z, np.zeros(len(counts)),
                               np.zeros(len(counts)), z, z, z)
        dx = np.diff(points_m[:, 0])
        dy = np.diff(points_m[:, 1])
        joints = offsets[1:-1] - 1  # steps that cross from one polyline to the next
        dx[joints] = 0.0
        dy[joints] = 0.0
        seg = np.maximum(np.sqrt(dx * dx + dy * dy), 1e-6)
        seg[joints] = 0.0
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        arc = cum - np.repeat(cum[offsets[:-1]], counts)
        length = arc[offsets[1:] - 1]
        base = np.concatenate([[0.0], np.cumsum(length + _GLOBAL_GAP_M)[:-1]])
        # Tangent: forward plus backward difference, where each exists inside the polyline.
        tx = np.zeros(p)
        ty = np.zeros(p)
        tx[:-1] += dx
        tx[1:] += dx
        ty[:-1] += dy
        ty[1:] += dy
        heading = np.arctan2(ty, tx)
        return PolylineSet(points_m, offsets, arc, heading, length, base,
                           np.repeat(base, counts) + arc, np.cos(heading), np.sin(heading))

    def locate(self, k: NDArrayInt, s_m: NDArrayFloat, heading: bool = True):
        """Position ``[..., 2]`` and heading ``[...]`` at arc length ``s_m`` along polyline ``k``
        (the position alone if ``heading`` is false).

        ``k`` and ``s_m`` broadcast; ``s_m`` is clipped to the polyline.
        """
        k = np.asarray(k)
        g = self.base_m[k] + np.clip(s_m, 0.0, self.length_m[k])
        xy = np.stack([np.interp(g, self.global_arc_m, self.points_m[:, 0]),
                       np.interp(g, self.global_arc_m, self.points_m[:, 1])], axis=-1)
        if not heading:
            return xy
        c = np.interp(g, self.global_arc_m, self.cos_h)
        s = np.interp(g, self.global_arc_m, self.sin_h)
        return xy, np.arctan2(s, c)

    def transfer(self, s_m: NDArrayFloat, k_from: NDArrayInt, k_to: NDArrayInt) -> NDArrayFloat:
        """Arc length on ``k_to`` at the cross-section of ``s_m`` on ``k_from`` (``[n]``).

        Exact for polylines sampled from one reference with the same point count (neighbouring
        lanes of one road section); otherwise proportional to the sample index.
        """
        ga = self.global_arc_m
        n_from = self.counts[k_from]
        n_to = self.counts[k_to]
        g = self.base_m[k_from] + np.clip(s_m, 0.0, self.length_m[k_from])
        i = np.clip(np.searchsorted(ga, g, side="right") - 1, self.offsets[k_from],
                    self.offsets[k_from + 1] - 2)
        frac = i - self.offsets[k_from] + (g - ga[i]) / np.maximum(ga[i + 1] - ga[i], 1e-9)
        frac = frac * (n_to - 1) / np.maximum(n_from - 1, 1)
        j = np.clip(np.floor(frac).astype(np.int64), 0, n_to - 2)
        jj = self.offsets[k_to] + j
        g_to = ga[jj] + (frac - j) * (ga[jj + 1] - ga[jj])
        return g_to - self.base_m[k_to]

    def max_curvature(self) -> NDArrayFloat:
        """``[K]`` largest absolute curvature (1/m) along each polyline (discrete estimate)."""
        if self.points_m.shape[0] == 0:
            return np.zeros(self.num_polylines)
        dh = np.abs(_wrap(np.diff(self.heading_rad)))
        ds = np.maximum(np.diff(self.arc_m), 1e-3)
        kappa = np.zeros(self.points_m.shape[0])
        kappa[:-1] = dh / ds
        kappa[self.offsets[1:] - 1] = 0.0  # the step from one polyline to the next
        return np.maximum.reduceat(kappa, self.offsets[:-1])


def _wrap(a: NDArrayFloat) -> NDArrayFloat:
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def _unit(h: NDArrayFloat) -> NDArrayFloat:
    return np.stack([np.cos(h), np.sin(h)], axis=-1)


def decimate(points_m: NDArrayFloat, counts: NDArrayInt, every: int) -> Tuple[NDArrayFloat, NDArrayInt]:
    """Keep every ``every``-th point of each flattened polyline, and always its last one."""
    counts = np.asarray(counts, np.int64)
    if every <= 1 or counts.size == 0:
        return points_m, counts
    owner = np.repeat(np.arange(counts.size), counts)
    local = np.arange(owner.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    keep = (local % every == 0) | (local == counts[owner] - 1)
    return points_m[keep], np.bincount(owner[keep], minlength=counts.size).astype(np.int64)


def sample_beziers(ctrl: NDArrayFloat, spacing_m: float) -> Tuple[NDArrayFloat, NDArrayInt]:
    """Sample ``C`` cubic Bézier curves about every ``spacing_m`` metres.

    Args:
        ctrl: ``[C, 4, 2]`` control points.
        spacing_m: target point spacing.
    Returns:
        ``[P, 2]`` flattened points and ``[C]`` counts (each >= 2; ends exactly at the
        first and last control point).
    """
    ctrl = np.asarray(ctrl, dtype=np.float64).reshape(-1, 4, 2)
    if ctrl.shape[0] == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    chord = np.linalg.norm(ctrl[:, 3] - ctrl[:, 0], axis=-1)
    poly = np.linalg.norm(np.diff(ctrl, axis=1), axis=-1).sum(axis=1)
    approx = 0.5 * (chord + poly)
    counts = np.maximum(np.ceil(approx / spacing_m).astype(np.int64) + 1, 2)
    owner = np.repeat(np.arange(ctrl.shape[0]), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    u = (np.arange(owner.shape[0]) - starts[owner]) / (counts[owner] - 1)
    v = 1.0 - u
    basis = (v * v * v, 3.0 * u * v * v, 3.0 * u * u * v, u * u * u)
    pts = np.zeros((owner.shape[0], 2))
    for j in range(4):  # the four control points
        pts[:, 0] += basis[j] * ctrl[:, j, 0][owner]
        pts[:, 1] += basis[j] * ctrl[:, j, 1][owner]
    return pts, counts


def tangent_bezier(p0: NDArrayFloat, h0: NDArrayFloat, p3: NDArrayFloat,
                   h3: NDArrayFloat) -> NDArrayFloat:
    """``[C, 4, 2]`` cubic Béziers from ``p0`` heading ``h0`` to ``p3`` heading ``h3``.

    The handles are placed so that a symmetric turn is close to a circular arc: each handle is
    ``4/3 tan(θ/4) / tan(θ/2)`` times the distance from its end to the intersection of the two
    tangent lines (θ the turning angle); near-straight or degenerate cases fall back to a third
    of the chord.
    """
    p0 = np.asarray(p0, float).reshape(-1, 2)
    p3 = np.asarray(p3, float).reshape(-1, 2)
    t0 = _unit(np.asarray(h0, float).reshape(-1))
    t3 = _unit(np.asarray(h3, float).reshape(-1))
    d = p3 - p0
    chord = np.linalg.norm(d, axis=-1)
    det = t0[:, 0] * t3[:, 1] - t0[:, 1] * t3[:, 0]
    safe = np.where(np.abs(det) > 1e-6, det, 1.0)
    a = (d[:, 0] * t3[:, 1] - d[:, 1] * t3[:, 0]) / safe
    b = (t0[:, 0] * d[:, 1] - t0[:, 1] * d[:, 0]) / safe
    theta = np.abs(_wrap(np.asarray(h3, float).reshape(-1) - np.asarray(h0, float).reshape(-1)))
    theta = np.clip(theta, 1e-3, np.pi - 1e-3)
    f = (4.0 / 3.0) * np.tan(theta / 4.0) / np.tan(theta / 2.0)
    ok = (np.abs(det) > 1e-3) & (a > 0.05 * chord) & (b > 0.05 * chord) & (a < 2 * chord) & (b < 2 * chord)
    ha = np.where(ok, f * a, chord / 3.0)
    hb = np.where(ok, f * b, chord / 3.0)
    return np.stack([p0, p0 + ha[:, None] * t0, p3 - hb[:, None] * t3, p3], axis=1)


def offset_polylines(ref: PolylineSet, which: NDArrayInt, offset_m: NDArrayFloat,
                     reverse: Optional[NDArrayBool] = None,
                     start: Optional[NDArrayInt] = None,
                     stop: Optional[NDArrayInt] = None) -> Tuple[NDArrayFloat, NDArrayInt]:
    """Copies of reference polylines shifted sideways (all in one vectorised pass).

    Args:
        ref: the reference polylines.
        which: ``[n]`` reference polyline of each output.
        offset_m: ``[n]`` offset to the *right* of the output's direction of travel (metres),
            or ``[P_ref]``-shaped per-reference-point offsets are not supported here; use a
            scalar per output.
        reverse: ``[n]`` bool, output runs against the reference (its right is the
            reference's left).
        start, stop: ``[n]`` optional point-index window ``[start, stop]`` (inclusive) inside
            the reference polyline.
    Returns:
        ``[P, 2]`` points and ``[n]`` counts; outputs of one reference share its sampling.
    """
    which = np.asarray(which, np.int64).reshape(-1)
    n = which.shape[0]
    offset_m = np.broadcast_to(np.asarray(offset_m, float), (n,))
    reverse = np.zeros(n, bool) if reverse is None else np.asarray(reverse, bool).reshape(-1)
    ref_counts = ref.counts[which]
    start = np.zeros(n, np.int64) if start is None else np.asarray(start, np.int64)
    stop = ref_counts - 1 if stop is None else np.asarray(stop, np.int64)
    counts = stop - start + 1
    owner = np.repeat(np.arange(n), counts)
    local = np.arange(owner.shape[0]) - np.concatenate([[0], np.cumsum(counts)[:-1]])[owner]
    idx_in = np.where(reverse[owner], stop[owner] - local, start[owner] + local)
    idx = ref.offsets[which][owner] + idx_in
    off = (np.where(reverse, -1.0, 1.0) * offset_m)[owner]
    pts = np.empty((idx.shape[0], 2))
    pts[:, 0] = ref.points_m[:, 0][idx] + off * ref.sin_h[idx]  # right normal = (sin h, -cos h)
    pts[:, 1] = ref.points_m[:, 1][idx] - off * ref.cos_h[idx]
    return pts, counts


# --------------------------------------------------------------------------------------------
# The network
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SignalPlan:
    """Fixed-time two-phase signals.

    Phase group 0 gets ``green_s[j, 0]`` of green, then ``yellow_s`` of caution and
    ``all_red_s`` of all-red; then group 1 the same. ``offset_s`` shifts each junction's cycle.

    Attributes:
        lane: ``[C]`` controlled lanes (lane rows of the network; the lanes entering a
            junction, stopped at their end point).
        junction: ``[C]`` junction of each controlled lane.
        group: ``[C]`` phase group (0 or 1) of each controlled lane.
        green_s: ``[J, 2]`` green time of each group, seconds.
        offset_s: ``[J]`` cycle offset, seconds.
        yellow_s, all_red_s: seconds.
    """

    lane: NDArrayInt
    junction: NDArrayInt
    group: NDArrayInt
    green_s: NDArrayFloat
    offset_s: NDArrayFloat
    yellow_s: float = 3.0
    all_red_s: float = 1.0

    def states(self, times_s: NDArrayFloat) -> NDArrayInt:
        """``[C, T]`` int8 :class:`SignalState` codes at ``times_s`` (``[T]`` seconds)."""
        g = self.green_s[self.junction]  # [C, 2]
        y, r = self.yellow_s, self.all_red_s
        cycle = g.sum(axis=1) + 2 * (y + r)  # [C]
        tau = (np.asarray(times_s)[None, :] + self.offset_s[self.junction][:, None]) % cycle[:, None]
        # Start of this lane's green inside the cycle.
        start = np.where(self.group == 0, 0.0, g[:, 0] + y + r)[:, None]
        green = g[np.arange(len(self.group)), self.group][:, None]
        rel = (tau - start) % cycle[:, None]
        out = np.full(tau.shape, SignalState.STOP, np.int8)
        out[rel < green + y] = SignalState.CAUTION
        out[rel < green] = SignalState.GO
        return out

    def _phase(self, time_s: float) -> Tuple[NDArrayFloat, NDArrayFloat]:
        g = self.green_s[self.junction]
        cycle = g.sum(axis=1) + 2 * (self.yellow_s + self.all_red_s)
        start = np.where(self.group == 0, 0.0, g[:, 0] + self.yellow_s + self.all_red_s)
        rel = (time_s + self.offset_s[self.junction] - start) % cycle
        return rel, g[np.arange(len(self.group)), self.group]

    def red_elapsed_s(self, time_s: float) -> NDArrayFloat:
        """``[C]`` seconds since each controlled lane's green ended (0 while green)."""
        rel, green = self._phase(time_s)
        return np.maximum(rel - green, 0.0)


@dataclass(frozen=True)
class RoadNetwork:
    """A lane graph with its map furniture.

    Shapes: ``L`` lanes, ``S`` max successors, ``F`` non-lane map features.

    Attributes:
        kind: ``"urban_grid"`` or ``"highway"``.
        lanes: the lane centre lines (:class:`PolylineSet` of ``L`` polylines).
        lane_type: ``[L]`` :class:`MapFeatureType` codes.
        lane_width_m: ``[L]`` lane widths.
        turn: ``[L]`` :class:`TurnKind` codes.
        is_junction: ``[L]`` lane lies inside a junction (connector lanes).
        successors: ``[L, S]`` successor lanes, ``-1`` padded.
        left_neighbor, right_neighbor: ``[L]`` same-direction neighbour lanes sharing the
            sampling, ``-1`` if none.
        lane_ends: ``[L]`` the lane ends in a merge taper: vehicles on it must change to the
            left neighbour and treat the end as an obstacle.
        opposing: ``[L, 2]`` for lanes entering a junction: the lanes entering it from the
            opposite side (what a permissive left turn yields to), ``-1`` padded.
        features: the non-lane map features (road lines, edges, crosswalks), ``F`` polylines.
        feature_type: ``[F]`` :class:`MapFeatureType` codes.
        bike_lanes: cyclist paths (also exported as ``LANE_BIKE_LANE`` map features).
        walkways: pedestrian paths along sidewalks (not map features).
        signals: the signal plan, or ``None``.
        focus_m: ``[2]`` where the ego vehicle should start (a junction approach or a point on
            the main carriageway).
        left_hand_traffic: vehicles keep left (a :meth:`mirrored` network).
    """

    kind: str
    lanes: PolylineSet
    lane_type: NDArrayInt
    lane_width_m: NDArrayFloat
    turn: NDArrayInt
    is_junction: NDArrayBool
    successors: NDArrayInt
    left_neighbor: NDArrayInt
    right_neighbor: NDArrayInt
    lane_ends: NDArrayBool
    opposing: NDArrayInt
    features: PolylineSet
    feature_type: NDArrayInt
    bike_lanes: PolylineSet
    walkways: PolylineSet
    signals: Optional[SignalPlan]
    focus_m: NDArrayFloat
    left_hand_traffic: bool = False

    @property
    def num_lanes(self) -> int:
        return self.lanes.num_polylines

    @property
    def crossing_turn(self) -> TurnKind:
        """The turn that crosses opposing traffic (left when driving on the right)."""
        return TurnKind.RIGHT if self.left_hand_traffic else TurnKind.LEFT

    def predecessor_count(self) -> NDArrayInt:
        """``[L]`` number of lanes listing each lane as a successor."""
        s = self.successors[self.successors >= 0]
        return np.bincount(s, minlength=self.num_lanes)

    def map_features(self, near_m: Optional[NDArrayFloat] = None,
                     radius_m: float = np.inf) -> Tuple[MapFeatures, NDArrayBool]:
        """Map features: lanes (ids ``0..L-1``), bike lanes, then road lines / edges /
        crosswalks (ids continue), z = 0.

        With ``near_m`` (``[2]``), only the features with a point within ``radius_m`` of it.
        Returns the features and a mask over all feature ids (``True`` for the ones kept).
        """
        sets = [self.lanes, self.bike_lanes, self.features]
        types = np.concatenate([
            self.lane_type.astype(np.int8),
            np.full(self.bike_lanes.num_polylines, MapFeatureType.LANE_BIKE_LANE, np.int8),
            self.feature_type.astype(np.int8),
        ])
        pts = np.concatenate([s.points_m for s in sets], axis=0)
        counts = np.concatenate([s.counts for s in sets])
        if near_m is None:
            keep = np.ones(types.shape[0], bool)
        else:
            d2 = (pts[:, 0] - near_m[0]) ** 2 + (pts[:, 1] - near_m[1]) ** 2
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            keep = np.logical_or.reduceat(d2 <= radius_m**2, starts)
            pts = pts[np.repeat(keep, counts)]
            counts = counts[keep]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        pts3 = np.zeros((pts.shape[0], 3))
        pts3[:, :2] = pts
        ids = tuple(str(int(i)) for i in np.flatnonzero(keep))
        return MapFeatures(ids, types[keep], pts3, offsets), keep

    def mirrored(self) -> "RoadNetwork":
        """The mirror image across the x axis: right-hand traffic becomes left-hand traffic
        (a right turn becomes a left turn and neighbours swap sides)."""

        def flip(ps: PolylineSet) -> PolylineSet:
            return PolylineSet(ps.points_m * np.array([1.0, -1.0]), ps.offsets, ps.arc_m,
                               -ps.heading_rad, ps.length_m, ps.base_m, ps.global_arc_m,
                               ps.cos_h, -ps.sin_h)

        turn = self.turn.copy()
        turn[self.turn == TurnKind.LEFT] = TurnKind.RIGHT
        turn[self.turn == TurnKind.RIGHT] = TurnKind.LEFT
        return RoadNetwork(
            self.kind, flip(self.lanes), self.lane_type, self.lane_width_m, turn,
            self.is_junction, self.successors, self.right_neighbor, self.left_neighbor,
            self.lane_ends, self.opposing, flip(self.features), self.feature_type,
            flip(self.bike_lanes), flip(self.walkways), self.signals,
            self.focus_m * np.array([1.0, -1.0]), not self.left_hand_traffic,
        )


def _successor_table(pairs: Sequence[Tuple[int, int]], num_lanes: int) -> NDArrayInt:
    if not pairs:
        return np.full((num_lanes, 1), -1, np.int64)
    arr = np.asarray(pairs, np.int64).reshape(-1, 2)
    order = np.lexsort((arr[:, 1], arr[:, 0]))
    arr = arr[order]
    cnt = np.bincount(arr[:, 0], minlength=num_lanes)
    width = max(int(cnt.max()), 1)
    table = np.full((num_lanes, width), -1, np.int64)
    first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    slot = np.arange(arr.shape[0]) - first[arr[:, 0]]
    table[arr[:, 0], slot] = arr[:, 1]
    return table


def _empty_set() -> PolylineSet:
    return PolylineSet.from_points(np.zeros((0, 2)), np.zeros(0, np.int64))


def _concat_sets(parts: Sequence[Tuple[NDArrayFloat, NDArrayInt]]) -> PolylineSet:
    parts = [p for p in parts if len(p[1])]
    if not parts:
        return _empty_set()
    return PolylineSet.from_points(np.concatenate([p[0] for p in parts]),
                                   np.concatenate([p[1] for p in parts]))


# --------------------------------------------------------------------------------------------
# Urban grid
# --------------------------------------------------------------------------------------------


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


def build_urban_grid(params: UrbanGridParams, rng: np.random.Generator) -> RoadNetwork:
    """A jittered grid of signalised 4-way junctions (see the module docstring)."""
    p = params
    nx = int(rng.integers(p.nodes_per_side[0], p.nodes_per_side[1] + 1))
    ny = int(rng.integers(p.nodes_per_side[0], p.nodes_per_side[1] + 1))
    gx = np.concatenate([[0.0], np.cumsum(rng.uniform(*p.block_length_m, nx - 1))])
    gy = np.concatenate([[0.0], np.cumsum(rng.uniform(*p.block_length_m, ny - 1))])
    gx -= gx.mean()
    gy -= gy.mean()
    w = float(rng.uniform(*p.lane_width_m))
    lanes_col = np.where(rng.random(nx) < p.two_lane_street_probability, 2, 1)  # streets along y
    lanes_row = np.where(rng.random(ny) < p.two_lane_street_probability, 2, 1)  # streets along x

    # Nodes: grid nodes id = i * ny + j, then stubs.
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    grid = np.stack([X, Y], axis=-1).reshape(-1, 2) + rng.normal(0, p.node_jitter_m, (nx * ny, 2))
    nodes: List[np.ndarray] = [grid]
    seg_a: List[int] = []
    seg_b: List[int] = []
    seg_n: List[int] = []
    seg_axis: List[int] = []  # 0 street along x (a row), 1 street along y (a column)
    nid = nx * ny
    stubs = []
    for j in range(ny):  # rows: west stub -> (0,j) ... (nx-1,j) -> east stub
        west = grid[j] - np.array([p.stub_length_m, 0.0])
        east = grid[(nx - 1) * ny + j] + np.array([p.stub_length_m, 0.0])
        stubs += [west, east]
        chain = [nid] + [i * ny + j for i in range(nx)] + [nid + 1]
        nid += 2
        for a, b in zip(chain[:-1], chain[1:]):
            seg_a.append(a), seg_b.append(b), seg_n.append(int(lanes_row[j])), seg_axis.append(0)
    for i in range(nx):  # columns: south stub -> (i,0) ... (i,ny-1) -> north stub
        south = grid[i * ny] - np.array([0.0, p.stub_length_m])
        north = grid[i * ny + ny - 1] + np.array([0.0, p.stub_length_m])
        stubs += [south, north]
        chain = [nid] + [i * ny + j for j in range(ny)] + [nid + 1]
        nid += 2
        for a, b in zip(chain[:-1], chain[1:]):
            seg_a.append(a), seg_b.append(b), seg_n.append(int(lanes_col[i])), seg_axis.append(1)
    nodes.append(np.asarray(stubs))
    node_xy = np.concatenate(nodes, axis=0)
    theta = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    node_xy = node_xy @ rot.T
    n_grid = nx * ny
    seg_a_arr, seg_b_arr = np.asarray(seg_a), np.asarray(seg_b)
    seg_n_arr = np.asarray(seg_n)
    nseg = seg_a_arr.shape[0]

    # Junction radius: half the widest crossing road plus a margin; stubs have none.
    bike_w = p.bike_lane_width_m if p.bike_lanes else 0.0
    widest = np.zeros(node_xy.shape[0])
    np.maximum.at(widest, seg_a_arr, seg_n_arr * w + bike_w)
    np.maximum.at(widest, seg_b_arr, seg_n_arr * w + bike_w)
    radius = widest + rng.uniform(*p.junction_margin_m, node_xy.shape[0])
    radius[n_grid:] = 0.0

    # Street reference lines (trimmed at the junctions, some bowed).
    A, B = node_xy[seg_a_arr], node_xy[seg_b_arr]
    u = B - A
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    P0 = A + radius[seg_a_arr][:, None] * u
    P3 = B - radius[seg_b_arr][:, None] * u
    left = np.stack([-u[:, 1], u[:, 0]], axis=1)
    bow = np.where(rng.random(nseg) < p.bowed_street_probability,
                   rng.uniform(*p.bow_m, nseg) * rng.choice([-1.0, 1.0], nseg), 0.0)
    bow = np.where(seg_a_arr >= n_grid, 0.0, bow)  # stubs stay straight
    bow = np.where(seg_b_arr >= n_grid, 0.0, bow)
    ctrl = np.stack([P0, P0 + (P3 - P0) / 3 + 0.75 * bow[:, None] * left,
                     P0 + 2 * (P3 - P0) / 3 + 0.75 * bow[:, None] * left, P3], axis=1)
    ref = PolylineSet.from_points(*sample_beziers(ctrl, p.spacing_m))
    coarse = PolylineSet.from_points(*sample_beziers(ctrl, p.feature_spacing_m))  # for lines

    # Lanes: per segment, direction +1 (A->B) lanes k = 0 (kerb) .. n-1, then direction -1.
    lane_seg = np.repeat(np.arange(nseg), 2 * seg_n_arr)
    first_lane_of_seg = np.concatenate([[0], np.cumsum(2 * seg_n_arr)[:-1]])
    within = np.arange(lane_seg.shape[0]) - first_lane_of_seg[lane_seg]
    n_l = seg_n_arr[lane_seg]
    lane_dir = np.where(within < n_l, 1, -1)
    lane_k = np.where(within < n_l, within, within - n_l)
    lane_off = (n_l - lane_k - 0.5) * w
    road_pts, road_counts = offset_polylines(ref, lane_seg, lane_off, lane_dir < 0)
    n_road_lanes = lane_seg.shape[0]

    def group(seg: int, direction: int) -> np.ndarray:
        """Lane rows of one (segment, direction) group, kerb lane first."""
        base = first_lane_of_seg[seg] + (0 if direction > 0 else seg_n_arr[seg])
        return base + np.arange(seg_n_arr[seg])

    road_left = np.full(n_road_lanes, -1, np.int64)
    road_right = np.full(n_road_lanes, -1, np.int64)
    has_left = lane_k < n_l - 1
    road_left[has_left] = np.flatnonzero(has_left) + 1
    has_right = lane_k > 0
    road_right[has_right] = np.flatnonzero(has_right) - 1

    end_idx = np.cumsum(road_counts) - 1
    start_idx = end_idx - road_counts + 1
    lane_end_xy = road_pts[end_idx]
    lane_start_xy = road_pts[start_idx]
    d_end = lane_end_xy - road_pts[end_idx - 1]
    d_start = road_pts[start_idx + 1] - lane_start_xy
    lane_end_h = np.arctan2(d_end[:, 1], d_end[:, 0])
    lane_start_h = np.arctan2(d_start[:, 1], d_start[:, 0])

    # Junctions: connectors, opposing lanes, signal groups, corners and crosswalks.
    conn_in: List[int] = []
    conn_out: List[int] = []
    conn_turn: List[int] = []
    opposing = np.full((n_road_lanes, 2), -1, np.int64)
    ctrl_lane: List[int] = []
    ctrl_junction: List[int] = []
    ctrl_group: List[int] = []
    corner_p0: List[np.ndarray] = []
    corner_h0: List[float] = []
    corner_p3: List[np.ndarray] = []
    corner_h3: List[float] = []
    crosswalks: List[np.ndarray] = []
    edge_off = seg_n_arr * w + bike_w
    ref_start = ref.points_m[ref.offsets[:-1]]
    ref_end = ref.points_m[ref.offsets[1:] - 1]
    ref_h_start = ref.heading_rad[ref.offsets[:-1]]
    ref_h_end = ref.heading_rad[ref.offsets[1:] - 1]
    for x in range(n_grid):
        inc = np.flatnonzero((seg_a_arr == x) | (seg_b_arr == x))
        # Each approach: (segment, incoming lanes, outgoing lanes, outward point, outward heading)
        appr = []
        for sgi in inc:
            at_a = seg_a_arr[sgi] == x
            incoming = group(sgi, -1 if at_a else 1)
            outgoing = group(sgi, 1 if at_a else -1)
            e = ref_start[sgi] if at_a else ref_end[sgi]
            h_out = ref_h_start[sgi] if at_a else ref_h_end[sgi] + np.pi
            appr.append((sgi, incoming, outgoing, e, float(h_out)))
        appr.sort(key=lambda a: np.arctan2(np.sin(a[4]), np.cos(a[4])))
        m = len(appr)
        for ai, (sgi, incoming, _, e, h_out) in enumerate(appr):
            ctrl_lane.extend(incoming.tolist())
            ctrl_junction.extend([x] * len(incoming))
            ctrl_group.extend([seg_axis[sgi]] * len(incoming))
            h_in = lane_end_h[incoming[0]]
            for bj, (sgj, _, outgoing, _, _) in enumerate(appr):
                if bj == ai:
                    continue
                dh = float(_wrap(lane_start_h[outgoing[0]] - h_in))
                if abs(dh) > 0.75 * np.pi:
                    continue
                if abs(dh) < 0.25 * np.pi:
                    kind = TurnKind.STRAIGHT
                    nin, nout = len(incoming), len(outgoing)
                    pairs = [(incoming[k], outgoing[min(k, nout - 1)]) for k in range(nin)]
                    opp_in = appr[bj][1]  # lanes entering from straight across
                    opposing[incoming, : min(2, len(opp_in))] = opp_in[:2]
                elif dh > 0:
                    kind = TurnKind.LEFT
                    pairs = [(incoming[-1], outgoing[-1])]
                else:
                    kind = TurnKind.RIGHT
                    pairs = [(incoming[0], outgoing[0])]
                for a_, b_ in pairs:
                    conn_in.append(int(a_)), conn_out.append(int(b_)), conn_turn.append(int(kind))
            # Corner kerb from this approach's left edge to the next approach's right edge.
            nxt = appr[(ai + 1) % m]
            lft = np.array([-np.sin(h_out), np.cos(h_out)])
            nh = nxt[4]
            rgt = np.array([np.sin(nh), -np.cos(nh)])
            corner_p0.append(e + edge_off[sgi] * lft)
            corner_h0.append(h_out + np.pi)
            corner_p3.append(nxt[3] + edge_off[nxt[0]] * rgt)
            corner_h3.append(nh)
            # Crosswalk across the approach, between the lane ends and the junction centre.
            fwd = -np.array([np.cos(h_out), np.sin(h_out)])
            half = edge_off[sgi]
            q0, q1 = e + 0.5 * fwd, e + 3.5 * fwd
            crosswalks.append(np.stack([q0 + half * lft, q0 - half * lft, q1 - half * lft,
                                        q1 + half * lft, q0 + half * lft]))

    conn_in_a = np.asarray(conn_in, np.int64)
    conn_out_a = np.asarray(conn_out, np.int64)
    cctrl = tangent_bezier(lane_end_xy[conn_in_a], lane_end_h[conn_in_a],
                           lane_start_xy[conn_out_a], lane_start_h[conn_out_a])
    conn_pts, conn_counts = sample_beziers(cctrl, p.spacing_m)
    nconn = conn_in_a.shape[0]
    all_lanes = PolylineSet.from_points(np.concatenate([road_pts, conn_pts]),
                                        np.concatenate([road_counts, conn_counts]))
    L = n_road_lanes + nconn
    conn_rows = n_road_lanes + np.arange(nconn)
    succ_pairs = list(zip(conn_in_a.tolist(), conn_rows.tolist()))
    succ_pairs += list(zip(conn_rows.tolist(), conn_out_a.tolist()))
    turn = np.concatenate([np.zeros(n_road_lanes, np.int64), np.asarray(conn_turn, np.int64)])
    lane_width = np.full(L, w)

    # Road lines and edges along each street (offsets to the right of A->B; negative = left).
    line_seg, line_off, line_type = [], [], []
    for sgi in range(nseg):
        n = int(seg_n_arr[sgi])
        line_seg.append(sgi), line_off.append(0.0)
        line_type.append(MapFeatureType.ROAD_LINE_SOLID_DOUBLE_YELLOW)
        for k in range(1, n):
            for sgn in (1.0, -1.0):
                line_seg.append(sgi), line_off.append(sgn * k * w)
                line_type.append(MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE)
        for sgn in (1.0, -1.0):
            if p.bike_lanes:
                line_seg.append(sgi), line_off.append(sgn * n * w)
                line_type.append(MapFeatureType.ROAD_LINE_SOLID_SINGLE_WHITE)
            line_seg.append(sgi), line_off.append(sgn * (n * w + bike_w))
            line_type.append(MapFeatureType.ROAD_EDGE_BOUNDARY)
    line_pts, line_counts = offset_polylines(coarse, np.asarray(line_seg), np.asarray(line_off))
    corner_ctrl = tangent_bezier(np.asarray(corner_p0), np.asarray(corner_h0),
                                 np.asarray(corner_p3), np.asarray(corner_h3))
    corner_pts, corner_counts = sample_beziers(corner_ctrl, p.feature_spacing_m)
    cw_pts = np.concatenate(crosswalks)
    cw_counts = np.full(len(crosswalks), 5, np.int64)
    features = _concat_sets([(line_pts, line_counts), (corner_pts, corner_counts),
                             (cw_pts, cw_counts)])
    feature_type = np.concatenate([
        np.asarray(line_type, np.int64),
        np.full(len(corner_counts), MapFeatureType.ROAD_EDGE_BOUNDARY, np.int64),
        np.full(len(crosswalks), MapFeatureType.CROSSWALK, np.int64),
    ])

    # Bike lanes (per direction, beside the kerb lane) and sidewalks (both sides).
    both = np.repeat(np.arange(nseg), 2)
    rev = np.tile([False, True], nseg)
    if p.bike_lanes:
        bike = PolylineSet.from_points(*offset_polylines(
            coarse, both, seg_n_arr[both] * w + bike_w / 2, rev))
    else:
        bike = _empty_set()
    walk = PolylineSet.from_points(*decimate(*offset_polylines(
        coarse, both, seg_n_arr[both] * w + bike_w + p.sidewalk_offset_m, rev), 2))

    njunc = n_grid
    green = rng.uniform(*p.signal_green_s, (njunc, 2))
    cycle = green.sum(axis=1) + 2 * (p.yellow_s + p.all_red_s)
    signals = SignalPlan(
        lane=np.asarray(ctrl_lane, np.int64), junction=np.asarray(ctrl_junction, np.int64),
        group=np.asarray(ctrl_group, np.int64), green_s=green,
        offset_s=rng.uniform(0, 1, njunc) * cycle, yellow_s=p.yellow_s, all_red_s=p.all_red_s,
    )
    # Ego focus: an approach to a junction near the middle of the grid.
    centre = node_xy[:n_grid].mean(axis=0)
    mid = int(np.argmin(np.linalg.norm(node_xy[:n_grid] - centre, axis=1)))
    focus = node_xy[mid] + rng.normal(0, 25.0, 2)

    pad = lambda a, n: np.concatenate([a, np.full(n, -1, np.int64)])  # noqa: E731
    opp_full = np.concatenate([opposing, np.full((nconn, 2), -1, np.int64)])
    return RoadNetwork(
        kind="urban_grid",
        lanes=all_lanes,
        lane_type=np.full(L, MapFeatureType.LANE_SURFACE_STREET, np.int64),
        lane_width_m=lane_width,
        turn=turn,
        is_junction=np.concatenate([np.zeros(n_road_lanes, bool), np.ones(nconn, bool)]),
        successors=_successor_table(succ_pairs, L),
        left_neighbor=pad(road_left, nconn),
        right_neighbor=pad(road_right, nconn),
        lane_ends=np.zeros(L, bool),
        opposing=opp_full,
        features=features,
        feature_type=feature_type,
        bike_lanes=bike,
        walkways=walk,
        signals=signals,
        focus_m=focus,
    )


# --------------------------------------------------------------------------------------------
# Highway
# --------------------------------------------------------------------------------------------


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
    step = np.diff(s)[:, None] * _unit(0.5 * (heading[1:] + heading[:-1]))
    pts = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    pts -= pts[n // 2]  # the ego focus (the middle of the road) sits at the origin
    return pts, length


def build_highway(params: HighwayParams, rng: np.random.Generator) -> RoadNetwork:
    """A divided, gently curving multi-lane road with ramps (see the module docstring)."""
    p = params
    ref_pts, length = _highway_reference(p, rng)
    npts = ref_pts.shape[0]
    n = int(rng.integers(p.lanes_per_direction[0], p.lanes_per_direction[1] + 1))
    w = float(rng.uniform(*p.lane_width_m))
    median = float(rng.uniform(*p.median_width_m))
    # Carriageway c = 0 runs along the reference, c = 1 against it; both use their own copy.
    ref = PolylineSet.from_points(np.concatenate([ref_pts, ref_pts[::-1]]), np.array([npts, npts]))

    lane_pts: List[np.ndarray] = []
    lane_counts: List[np.ndarray] = []
    lane_turn: List[int] = []
    lane_ends: List[bool] = []
    left_nb: List[int] = []
    right_nb: List[int] = []
    succ: List[Tuple[int, int]] = []
    feat_parts: List[Tuple[np.ndarray, np.ndarray]] = []
    feat_types: List[int] = []
    # (kind, lane row it meets, carriageway, reference index, lateral offset, length, angle):
    # "on" meets an aux lane's start, "off" leaves a kerb lane's end.
    ramp_info: List[Tuple[str, int, int, int, float, float, float]] = []
    row = 0

    def idx_at(s_m: float) -> int:
        return int(np.clip(round(s_m / length * (npts - 1)), 1, npts - 2))

    for c in range(2):
        has_on = rng.random() < p.on_ramp_probability
        has_off = rng.random() < p.off_ramp_probability
        ramp_len = rng.uniform(*p.ramp_length_m, 2)  # on, off
        ramp_ang = rng.uniform(*p.ramp_angle_rad, 2)
        s_on = rng.uniform(0.30, 0.50) * length
        s_aux_end = s_on + rng.uniform(*p.aux_lane_length_m)
        # The off-ramp diverges before the on-ramp starts or after the aux lane ends, so the
        # two never cross.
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
        breaks = sorted({0, npts - 1, idx_at(s_on), idx_at(s_aux_end), idx_at(s_off)})
        i_on, i_off = idx_at(s_on), idx_at(s_off)
        prev_rows: Optional[np.ndarray] = None  # kerb-first lane rows of the previous section
        for a, b in zip(breaks[:-1], breaks[1:]):
            aux = has_on and a == i_on
            ks = np.arange(-1 if aux else 0, n)
            offs = median / 2 + (n - 1 - ks + 0.5) * w
            pts, cnt = offset_polylines(ref, np.full(len(ks), c), offs,
                                        start=np.full(len(ks), a), stop=np.full(len(ks), b))
            rows = row + np.arange(len(ks))
            lane_pts.append(pts), lane_counts.append(cnt)
            lane_turn.extend([TurnKind.ROAD] * len(ks))
            lane_ends.extend([bool(aux and k == -1) for k in ks])
            left_nb.extend([int(r + 1) if r + 1 <= rows[-1] else -1 for r in rows])
            right_nb.extend([int(r - 1) if r - 1 >= rows[0] else -1 for r in rows])
            main = rows[1:] if aux else rows  # lanes k = 0..n-1
            if prev_rows is not None:
                succ += list(zip(prev_rows.tolist(), main.tolist()))
            if aux:
                ramp_info.append(("on", int(rows[0]), c, a, float(offs[0]),
                                  float(ramp_len[0]), float(ramp_ang[0])))
            if has_off and b == i_off:
                ramp_info.append(("off", int(main[0]), c, b, float(offs[1 if aux else 0]),
                                  float(ramp_len[1]), float(ramp_ang[1])))
            prev_rows = main
            row += len(ks)
            # Lines of this section.
            line_offs = [median / 2 - min(1.0, median / 2), median / 2]
            line_types = [MapFeatureType.ROAD_EDGE_MEDIAN, MapFeatureType.ROAD_LINE_SOLID_SINGLE_YELLOW]
            line_offs += [median / 2 + k * w for k in range(1, n)]
            line_types += [MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE] * (n - 1)
            outer = median / 2 + n * w
            if aux:
                line_offs += [outer, outer + w + p.shoulder_m]
                line_types += [MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE,
                               MapFeatureType.ROAD_EDGE_BOUNDARY]
            else:
                line_offs += [outer, outer + p.shoulder_m]
                line_types += [MapFeatureType.ROAD_LINE_SOLID_SINGLE_WHITE, MapFeatureType.ROAD_EDGE_BOUNDARY]
            m = len(line_offs)
            feat_parts.append(offset_polylines(ref, np.full(m, c), np.asarray(line_offs),
                                               start=np.full(m, a), stop=np.full(m, b)))
            feat_types.extend(line_types)

    main_pts, main_counts = np.concatenate(lane_pts), np.concatenate(lane_counts)
    n_main = main_counts.shape[0]
    # Ramps follow the road's curve at a growing lateral distance: the offset from the
    # reference is the lane's plus D (1 - u)^2 before an aux lane (u from 0 to 1 along the
    # ramp), plus D u^2 after a diverge, so they meet the lane tangentially and leave the road
    # at about ``ramp_angle_rad``.
    ramp_rows = []
    r_parts = []
    cos_h, sin_h = ref.cos_h, ref.sin_h
    for kind, r, c, i_ref, off, ramp_m, ang in ramp_info:
        m = int(ramp_m / p.spacing_m)
        if kind == "on":
            idx = np.arange(max(i_ref - m, 0), i_ref + 1)
            u = (idx - idx[0]) / max(idx[-1] - idx[0], 1)
            bump = (1.0 - u) ** 2
        else:
            idx = np.arange(i_ref, min(i_ref + m, npts - 1) + 1)
            u = (idx - idx[0]) / max(idx[-1] - idx[0], 1)
            bump = u**2
        if idx.size < 10:
            continue
        lateral = off + 0.5 * np.tan(ang) * (idx.size - 1) * p.spacing_m * bump
        g = ref.offsets[c] + idx
        r_parts.append(np.stack([ref.points_m[g, 0] + lateral * sin_h[g],
                                 ref.points_m[g, 1] - lateral * cos_h[g]], axis=1))
        ramp_rows.append((kind, r))
    r_pts = np.concatenate(r_parts) if r_parts else np.zeros((0, 2))
    r_cnt = np.array([len(x) for x in r_parts], np.int64)
    lanes = PolylineSet.from_points(np.concatenate([main_pts, r_pts]),
                                    np.concatenate([main_counts, r_cnt]))
    L = lanes.num_polylines
    turn = np.asarray(lane_turn + [0] * len(ramp_rows), np.int64)
    for j, (kind, r) in enumerate(ramp_rows):
        rr = n_main + j
        if kind == "on":
            turn[rr] = TurnKind.RAMP_ON
            succ.append((rr, r))
        else:
            turn[rr] = TurnKind.RAMP_OFF
            succ.append((r, rr))
    # Ramp edges on both sides.
    if len(r_cnt):
        ramps = PolylineSet.from_points(r_pts, r_cnt)
        k = ramps.num_polylines
        half = w / 2 + 1.0
        edge = offset_polylines(ramps, np.repeat(np.arange(k), 2), np.tile([half, -half], k))
        feat_parts.append(edge)
        feat_types.extend([MapFeatureType.ROAD_EDGE_BOUNDARY] * (2 * k))
    every = max(int(round(p.feature_spacing_m / p.spacing_m)), 1)
    features = _concat_sets([decimate(pts, cnt, every) for pts, cnt in feat_parts])
    pad = np.full(len(ramp_rows), -1, np.int64)
    return RoadNetwork(
        kind="highway",
        lanes=lanes,
        lane_type=np.full(L, MapFeatureType.LANE_FREEWAY, np.int64),
        lane_width_m=np.full(L, w),
        turn=turn,
        is_junction=np.zeros(L, bool),
        successors=_successor_table(succ, L),
        left_neighbor=np.concatenate([np.asarray(left_nb, np.int64), pad]),
        right_neighbor=np.concatenate([np.asarray(right_nb, np.int64), pad]),
        lane_ends=np.concatenate([np.asarray(lane_ends, bool), np.zeros(len(ramp_rows), bool)]),
        opposing=np.full((L, 2), -1, np.int64),
        features=features,
        feature_type=np.asarray(feat_types, np.int64),
        bike_lanes=_empty_set(),
        walkways=_empty_set(),
        signals=None,
        focus_m=np.zeros(2),
    )


def build_network(params, rng: np.random.Generator) -> RoadNetwork:
    """Dispatch on the parameter class: :class:`UrbanGridParams` or :class:`HighwayParams`."""
    if isinstance(params, UrbanGridParams):
        return build_urban_grid(params, rng)
    if isinstance(params, HighwayParams):
        return build_highway(params, rng)
    raise TypeError(f"no road network generator for {type(params).__name__}")
