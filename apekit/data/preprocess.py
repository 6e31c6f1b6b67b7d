"""Scenario → compact per-scene arrays the sample builder and the cache share.

Two vectorised steps, both once per scenario:

- :func:`pack_tracks`: tracks resampled onto the builder's time grid (``dt_s``) and packed as
  ``[A, T, 10]`` float32 rows ``x, y, z, l, w, h, heading, vx, vy, valid`` (UniTraj's column
  order of ``center_objects_world``), world frame, metres / radians / m/s.
- :func:`split_polylines`: the scene's map as a table of points (world frame, with each
  point's direction along its own polyline and its type) and segments as runs of that table
  (:class:`MapSegments`), by one of the builder's ``map_selection`` rules: apekit's
  ``"pieces"`` (every feature resampled at ``point_spacing_m`` with its end point and cut into
  P-point segments; features stay separate, so no segment spans a gap between two features),
  or UniTraj's two rules, the map read as UniTraj's ``preprocess`` does
  (:func:`unitraj_map_points`): ``"unitraj_split"`` (``manually_split_lane: True``) and
  ``"unitraj_box"`` (``manually_split_lane: False``, whole features here, the per-sample
  pieces cut by :func:`apekit.data.selection.select_box_pieces`).

Both build on apekit's one arc-length resampler (:func:`resample_by_spacing`,
:func:`resample_polylines`), which the AV2 reader also uses for its lane centre lines.

Every size here follows from the data (time span / ``dt_s``, arc length / spacing), so each is
checked against :mod:`apekit.data.bounds` *before* the arrays exist
(:func:`~apekit.data.bounds.checked_count`, :func:`~apekit.data.bounds.check_nbytes`): a time
grid longer than :data:`~apekit.data.bounds.MAX_DURATION_S` allows, a map longer than
:data:`~apekit.data.bounds.MAX_MAP_LENGTH_M` or more than
:data:`~apekit.data.bounds.MAX_MAP_POINTS` resampled points raise
:class:`~apekit.errors.LimitExceededError` (the builder adds file and scenario).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

from apekit.data.bounds import (
    MAX_DURATION_S,
    MAX_MAP_LENGTH_M,
    MAX_MAP_POINTS,
    check_nbytes,
    checked_count,
)
from apekit.data.point_runs import run_point_index
from apekit.data.schema import MapFeatures, Scenario
from apekit.errors import InvalidValueError, LimitExceededError
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayFloat32, NDArrayInt

#: Map feature codes the unitraj rules leave out: UniTraj's ``polyline_type`` has no code for
#: them (undefined lanes, driveways, unknown road lines and edges) and skips such features.
UNITRAJ_DROPPED_TYPES: Tuple[int, ...] = (0, 4, 5, 14)
#: Codes UniTraj resamples (``interpolate_polyline``): lanes, road lines, road edges. The others
#: (stop sign 17, crosswalk 18, speed bump 19) keep their points as they are.
UNITRAJ_RESAMPLED_TYPES: Tuple[int, ...] = (1, 2, 3, 6, 7, 8, 9, 10, 11, 12, 13, 15, 16)


def unitraj_group(codes: np.ndarray) -> np.ndarray:
    """UniTraj's ``map_infos`` list of each type code, in the order ``get_map_data`` concatenates
    them: 0 lanes (1–3), 1 road lines and road edges (6–16, one list), 2 stop signs (17),
    3 crosswalks and speed bumps (18, 19, one list)."""
    codes = np.asarray(codes)
    return np.select([codes <= 3, codes <= 16, codes == 17], [0, 1, 2], 3).astype(np.int8)


def segment_point_index(start: NDArrayInt, count: NDArrayInt, num_points: int,
                        index_dtype: type = np.int64) -> tuple[NDArrayInt, NDArrayBool]:
    """Point indices ``[..., P]`` and validity ``[..., P]`` of segments given as runs.

    A segment is the run ``start .. start + count - 1`` of a point table. A run of at most P
    points fills its first ``count`` slots; a longer one is thinned to P points exactly as
    UniTraj's ``segment[np.linspace(0, count - 1, P, dtype=int)]`` (float64 ``k * step``,
    the last one ``count - 1`` when P > 1, floored). Invalid slots index 0 (a caller's guard).
    ``index_dtype`` (int64; int32 for a table known to be smaller than 2³¹ points, half the
    bytes to write) is the dtype of the indices. One compiled pass
    (:func:`apekit.data.point_runs.run_point_index`).
    """
    return run_point_index(start, count, num_points, index_dtype)


@dataclass(frozen=True)
class MapSegments:
    """Map segments of one scene, as runs of one table of map points (world frame).

    Attributes:
        point_xyz: ``[Q, 3]`` float32 map points, feature after feature.
        point_dir: ``[Q, 3]`` float32 unit direction of each point along its own polyline
            (``point − previous point``, zero at a feature's first point: UniTraj's
            ``get_polyline_dir``).
        point_type: ``[Q]`` int8 :class:`~apekit.data.schema.MapFeatureType` code of each point.
        start: ``[S]`` int32 first point of each segment.
        count: ``[S]`` int32 points of the segment's run (more than P: thinned to P,
            :func:`segment_point_index`).
        prev: ``[S]`` int32 the point before the segment's first point (the first point
            itself at a feature's start); used by ``map_selection="pieces"``.
        center_m: ``[S, 3]`` float32 mean of the segment's (kept) points.
        num_points: P.
    """

    point_xyz: NDArrayFloat32
    point_dir: NDArrayFloat32
    point_type: NDArrayInt
    start: NDArrayInt
    count: NDArrayInt
    prev: NDArrayInt
    center_m: NDArrayFloat32
    num_points: int

    @property
    def num_segments(self) -> int:
        return int(self.start.shape[0])

    def index(self) -> tuple[NDArrayInt, NDArrayBool]:
        """``([S, P] point indices, [S, P] validity)``."""
        return segment_point_index(self.start, self.count, self.num_points)

    @property
    def valid(self) -> NDArrayBool:
        """``[S, P]`` bool."""
        return self.index()[1]

    @property
    def points_m(self) -> NDArrayFloat32:
        """``[S, P, 3]`` float32 points (zeros where invalid)."""
        idx, valid = self.index()
        if self.point_xyz.shape[0] == 0:
            return np.zeros(idx.shape + (3,), np.float32)
        return np.where(valid[..., None], self.point_xyz[idx], 0.0).astype(np.float32)

    @property
    def prev_m(self) -> NDArrayFloat32:
        """``[S, 3]`` float32 the point before each segment's first point."""
        if self.point_xyz.shape[0] == 0:
            return np.zeros((self.num_segments, 3), np.float32)
        return self.point_xyz[self.prev]

    @property
    def feature_type(self) -> NDArrayInt:
        """``[S]`` int8 type of each segment's first point."""
        if self.point_xyz.shape[0] == 0:
            return np.zeros(self.num_segments, np.int8)
        return self.point_type[self.start]

    def with_segments(self, start, count, prev, center_m) -> "MapSegments":
        """Other segments over the same point table."""
        return MapSegments(self.point_xyz, self.point_dir, self.point_type, np.asarray(start, np.int32),
                           np.asarray(count, np.int32), np.asarray(prev, np.int32),
                           np.asarray(center_m, np.float32).reshape(-1, 3), self.num_points)

    @staticmethod
    def empty(num_points: int) -> "MapSegments":
        z = np.zeros(0, np.int32)
        return MapSegments(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, np.int8),
                           z, z, z, np.zeros((0, 3), np.float32), int(num_points))


def time_grid(scenario: Scenario, dt_s: float) -> tuple[np.ndarray, int]:
    """New timestamps ``[T']`` at ``dt_s`` covering the scenario, and the current index on them."""
    ts = scenario.timestamps_s
    if scenario.num_steps < 2:
        return ts.astype(np.float64), scenario.current_index
    if not (np.isfinite(ts).all() and (np.diff(ts) > 0).all()):
        raise InvalidValueError("timestamps are not finite and strictly increasing", field="timestamps_s")
    if abs(scenario.dt_s - dt_s) < 1e-3 * dt_s:
        return ts.astype(np.float64), scenario.current_index
    with np.errstate(all="ignore"):
        steps = np.floor((ts[-1] - ts[0]) / dt_s + 1e-6) + 1
    n = checked_count(steps, limit=int(MAX_DURATION_S / dt_s) + 2, what="time steps after resampling",
                      field="timestamps_s")
    check_nbytes((scenario.tracks.num_tracks, n, 10), np.float64, what="resampled tracks", field="tracks")
    grid = ts[0] + np.arange(n) * dt_s
    current = int(np.argmin(np.abs(grid - ts[scenario.current_index])))
    return grid, current


def pack_tracks(scenario: Scenario, dt_s: float) -> tuple[NDArrayFloat32, int]:
    """``[A, T', 10]`` float32 packed tracks on a ``dt_s`` grid, and the current index on it.

    Resampling is linear between the two neighbouring source steps (headings unwrapped first);
    a resampled step is valid only when both neighbours are valid.
    """
    tr = scenario.tracks
    heading = tr.heading_rad
    cols = [tr.position_m, tr.size_m, heading[..., None], tr.velocity_mps]
    dense = np.concatenate(cols, axis=-1)  # [A, T, 9]
    valid = tr.valid
    grid, current = time_grid(scenario, dt_s)
    ts = scenario.timestamps_s
    if grid.shape[0] != ts.shape[0] or not np.allclose(grid, ts):
        hi = np.clip(np.searchsorted(ts, grid, side="left"), 1, len(ts) - 1)
        lo = hi - 1
        w = ((grid - ts[lo]) / np.maximum(ts[hi] - ts[lo], 1e-9)).clip(0.0, 1.0)
        exact = np.isclose(grid, ts[hi])
        lo = np.where(exact, hi, lo)
        unwrapped = dense.copy()
        unwrapped[..., 6] = np.unwrap(np.where(valid, heading, 0.0), axis=1)
        a, b = unwrapped[:, lo], unwrapped[:, hi]
        dense = a + (b - a) * w[None, :, None]
        dense[..., 6] = (dense[..., 6] + np.pi) % (2 * np.pi) - np.pi
        valid = valid[:, lo] & valid[:, hi]
    packed = np.zeros(dense.shape[:2] + (10,), np.float32)
    packed[..., :9] = np.where(valid[..., None], dense, 0.0)
    packed[..., 9] = valid
    return packed, current


def arclength(points: NDArrayFloat, offsets: NDArrayInt, dims: int = 2) -> tuple[NDArrayFloat, NDArrayInt]:
    """Arc length of every point from the start of its own polyline.

    Args:
        points: ``[P, D]`` concatenated polylines (metres).
        offsets: ``[N + 1]`` polyline starts (empty polylines allowed).
        dims: how many leading coordinates the length is measured in (2: ground plane).

    Returns:
        ``arc [P]`` metres and ``seg [P]`` the polyline each point belongs to.
    """
    lengths = np.diff(offsets)
    seg = np.repeat(np.arange(lengths.size), lengths)
    step = np.zeros(len(points))
    if len(points) > 1:
        d = np.linalg.norm(np.diff(points[:, :dims], axis=0), axis=1)
        step[1:] = np.where(seg[1:] == seg[:-1], d, 0.0)  # no length across polyline joins
    cum = np.cumsum(step)
    start = cum[offsets[:-1].clip(max=max(len(points) - 1, 0))] if len(points) else np.zeros(lengths.size)
    return cum - np.repeat(start, lengths), seg


def _interpolate_at(points, offsets, arc, seg, target_seg, target_s) -> NDArrayFloat:
    """``[Q, D]`` points at arc length ``target_s[q]`` along polyline ``target_seg[q]``.

    Vectorised over all polylines: polyline ``m`` is laid on ``[m * big, m * big + length_m]``
    of one monotone coordinate, so a single ``searchsorted`` finds every target's neighbours.
    """
    if len(target_s) == 0:
        return np.zeros((0, points.shape[1]))
    big = float(arc.max() + 1.0) if arc.size else 1.0
    g_src = arc + seg * big
    g_new = target_s + target_seg * big
    hi = np.clip(np.searchsorted(g_src, g_new, side="left"), 0, max(len(points) - 1, 0))
    hi = np.maximum(hi, offsets[target_seg])  # stay within the polyline
    lo = np.maximum(hi - 1, offsets[target_seg])
    span = g_src[hi] - g_src[lo]
    w = np.where(span > 1e-9, (g_new - g_src[lo]) / np.where(span > 1e-9, span, 1.0), 0.0)
    w = w.clip(0.0, 1.0)
    return points[lo] + (points[hi] - points[lo]) * w[:, None]


def _totals(arc: NDArrayFloat, offsets: NDArrayInt) -> NDArrayFloat:
    """``[N]`` length of every polyline (0 for an empty one)."""
    lengths = np.diff(offsets)
    total = np.zeros(lengths.size)
    nonempty = lengths > 0
    total[nonempty] = arc[offsets[1:][nonempty] - 1]
    return total


def resample_by_spacing(points: NDArrayFloat, offsets: NDArrayInt, spacing_m: float, dims: int = 2,
                        *, include_end: bool = True):
    """Resample every polyline at ``spacing_m`` by arc length, plus its exact end point.

    With ``include_end=False`` the targets are UniTraj's ``np.arange(0, length, spacing_m)``:
    no end point, and a polyline of zero length (or a single point) gets no point.

    Returns:
        ``([Q, D] points, [Q] polyline of each point, [N + 1] new offsets)``; an empty polyline
        stays empty.
    """
    arc, seg = arclength(points, offsets, dims)
    total = _totals(arc, offsets)
    nonempty = np.diff(offsets) > 0
    length = float(total.sum())
    if not length <= MAX_MAP_LENGTH_M:  # NaN fails too
        raise LimitExceededError(
            f"map polylines total {length:.6g} m, beyond the bound of {MAX_MAP_LENGTH_M:g} m",
            field="map_features",
        )
    with np.errstate(all="ignore"):
        per_feature = np.where(nonempty, np.floor(total / spacing_m) + 2, 0)
    checked_count(per_feature.sum(), limit=MAX_MAP_POINTS, what=f"map points at {spacing_m:g} m spacing",
                  field="map_features")
    if include_end:
        n_new = np.where(nonempty, np.floor(total / spacing_m).astype(np.int64) + 1, 0)
        # One extra point for the exact end when the last sample falls short of it.
        end_gap = total - (n_new - 1) * spacing_m
        n_new = n_new + ((end_gap > 1e-6 * spacing_m) & nonempty)
    else:
        n_new = np.where(nonempty, np.ceil(total / spacing_m), 0).astype(np.int64)
    new_off = np.concatenate([[0], np.cumsum(n_new)])
    seg_new = np.repeat(np.arange(n_new.size), n_new)
    k = np.arange(int(new_off[-1])) - np.repeat(new_off[:-1], n_new)
    target = np.minimum(k * spacing_m, total[seg_new])
    return _interpolate_at(points, offsets, arc, seg, seg_new, target), seg_new, new_off


def resample_polylines(
    points: NDArrayFloat, offsets: NDArrayInt, counts: NDArrayInt, dims: int = 2
) -> NDArrayFloat:
    """Resample polyline ``i`` to ``counts[i]`` points evenly spaced in arc length.

    Args:
        points: ``[P, D]`` concatenated polylines, each with at least 2 points.
        offsets: ``[N + 1]`` polyline starts in ``points``.
        counts: ``[N]`` points wanted per polyline, each at least 2.
        dims: how many leading coordinates the arc length is measured in.

    Returns:
        ``[sum(counts), D]`` resampled points, polyline after polyline, from the first point
        to the last; a zero-length polyline stays at its point (a count of 1 gives the first
        point). More than :data:`~apekit.data.bounds.MAX_MAP_POINTS` in all raise
        :class:`~apekit.errors.LimitExceededError` before anything is allocated.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if counts.size and counts.min() < 1:
        raise InvalidValueError("a polyline is to be resampled to no point", field="map_features")
    checked_count(counts.sum(dtype=np.float64), limit=MAX_MAP_POINTS, what="resampled polyline points",
                  field="map_features")
    arc, seg = arclength(points, offsets, dims)
    total = _totals(arc, offsets)
    seg_new = np.repeat(np.arange(counts.size), counts)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    frac = (np.arange(seg_new.size) - start[seg_new]) / np.maximum(counts[seg_new] - 1, 1)
    return _interpolate_at(points, offsets, arc, seg, seg_new, frac * total[seg_new])


def polyline_directions(points: NDArrayFloat, offsets: NDArrayInt) -> NDArrayFloat32:
    """``[Q, 3]`` unit direction of every point from the previous point of its own polyline, zero
    at each polyline's first point (UniTraj's ``get_polyline_dir``: ``diff / max(|diff|, 1e-6)``)."""
    d = np.zeros_like(points, dtype=np.float64)
    if len(points) > 1:
        d[1:] = np.diff(points, axis=0)
    lengths = np.diff(offsets)
    d[offsets[:-1][lengths > 0]] = 0.0
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return (d / np.maximum(norm, 1e-6)).astype(np.float32)


def unitraj_map_points(mf: MapFeatures, spacing_m: float = 0.5) -> tuple[NDArrayFloat, NDArrayInt, NDArrayInt]:
    """The map as UniTraj's ``preprocess`` reads it: ``(points [Q, 3], offsets [M' + 1], codes [M'])``.

    Features of :data:`UNITRAJ_DROPPED_TYPES` are left out. Lanes, road lines and road edges
    are resampled like UniTraj's ``interpolate_polyline``: in the ground plane at
    ``np.arange(0, length, spacing_m)`` (no end point), z set to 0; a single-point one keeps its
    point; one of zero length gets none (UniTraj then fails the whole scene, apekit drops the
    feature). Stop signs, crosswalks and speed bumps keep their points. Features stay in the
    map's order.
    """
    lengths = np.diff(mf.offsets)
    codes = mf.feature_type.astype(np.int64)
    keep = ~np.isin(codes, UNITRAJ_DROPPED_TYPES) & (lengths > 0)
    resampled = np.isin(codes, UNITRAJ_RESAMPLED_TYPES) & (lengths > 1)
    seg = np.repeat(np.arange(codes.size), lengths)
    # Resampled features: 2-D arc length, z = 0.
    sel = resampled[seg]
    sub_len = lengths[resampled]
    sub_off = np.concatenate([[0], np.cumsum(sub_len)]).astype(np.int64)
    xy, _, new_off = resample_by_spacing(mf.points_m[sel, :2], sub_off, spacing_m, include_end=False)
    n_out = np.where(keep, lengths, 0)
    n_out[resampled] = np.diff(new_off)
    out_off = np.concatenate([[0], np.cumsum(n_out)]).astype(np.int64)
    points = np.zeros((int(out_off[-1]), 3))
    # Raw features (kept as they are) and resampled ones, each written in one scatter.
    raw = keep & ~resampled
    raw_pts = raw[seg]
    dst = np.repeat(out_off[:-1][raw], lengths[raw]) + (np.arange(len(seg))[raw_pts] - np.repeat(mf.offsets[:-1][raw], lengths[raw]))
    points[dst] = mf.points_m[raw_pts]
    res_idx = np.flatnonzero(resampled)
    dst = np.repeat(out_off[:-1][res_idx], np.diff(new_off)) + (
        np.arange(int(new_off[-1])) - np.repeat(new_off[:-1], np.diff(new_off)))
    points[dst, :2] = xy
    nonempty = keep & (n_out > 0)
    kept_len = n_out[nonempty]
    return points, np.concatenate([[0], np.cumsum(kept_len)]).astype(np.int64), codes[nonempty]


def _table(points: NDArrayFloat, offsets: NDArrayInt, codes: NDArrayInt, num_points: int) -> MapSegments:
    """A :class:`MapSegments` point table (no segment yet)."""
    check_nbytes((len(points), 3), np.float32, what="map points", field="map_features")
    return MapSegments(
        points.astype(np.float32), polyline_directions(points, offsets),
        np.repeat(np.asarray(codes, np.int8), np.diff(offsets)),
        *(np.zeros(0, np.int32),) * 3, np.zeros((0, 3), np.float32), int(num_points),
    )


def _segment_centres(table: MapSegments, start: NDArrayInt, count: NDArrayInt) -> NDArrayFloat32:
    """``[S, 3]`` float32 mean of each segment's kept points (float32 sums)."""
    idx, valid = segment_point_index(start, count, table.num_points)
    if table.point_xyz.shape[0] == 0:
        return np.zeros((len(start), 3), np.float32)
    check_nbytes(idx.shape + (3,), np.float32, what="map segments", field="map_features")
    pts = np.where(valid[..., None], table.point_xyz[idx], np.float32(0.0))
    n = valid.sum(axis=1, keepdims=True)
    return (pts.sum(axis=1) / np.maximum(n, 1)).astype(np.float32)


def _chunks(run_start: NDArrayInt, run_len: NDArrayInt, num_points: int) -> tuple[NDArrayInt, NDArrayInt, NDArrayInt]:
    """Cut runs into pieces of at most P points: ``(start, count, piece index within its run)``."""
    per_run = -(-run_len // num_points)  # ceil
    total = int(per_run.sum())
    j = np.arange(total) - np.repeat(np.concatenate([[0], np.cumsum(per_run)[:-1]]), per_run)
    start = np.repeat(run_start, per_run) + j * num_points
    count = np.minimum(num_points, np.repeat(run_len, per_run) - j * num_points)
    return start, count, j


def split_polylines(mf: MapFeatures, num_points: int, spacing_m: float, *, mode: str = "pieces",
                    break_distance_m: float = 1.0) -> MapSegments:
    """The map segments of one scene.

    ``mode``:

    - ``"pieces"`` (apekit's): every feature resampled at ``spacing_m`` with its exact end
      point and cut into segments of ``num_points`` points; features stay separate.
    - ``"unitraj_split"`` (UniTraj's ``get_manually_split_map_data``): the map read as UniTraj
      does (:func:`unitraj_map_points`), all points in one sequence broken where two
      consecutive points are more than ``break_distance_m`` apart (consecutive features whose
      end and start are closer stay joined, as in UniTraj), each stretch cut into pieces of
      ``num_points`` points.
    - ``"unitraj_box"``: the map read as UniTraj does, one segment per whole feature, in the
      order of UniTraj's ``map_infos`` lists (:func:`unitraj_group`); the pieces of each sample
      are cut from them by :func:`apekit.data.selection.select_box_pieces`.
    """
    if mf.num_features == 0 or len(mf.points_m) == 0:
        return MapSegments.empty(num_points)
    if mode == "pieces":
        pts, _, off = resample_by_spacing(mf.points_m, mf.offsets, spacing_m)
        codes = mf.feature_type
    elif mode in ("unitraj_split", "unitraj_box"):
        pts, off, codes = unitraj_map_points(mf, spacing_m)
    else:
        raise ValueError(f"unknown map segmentation mode {mode!r}")
    if len(pts) == 0:  # every feature left out (types UniTraj skips, zero length)
        return MapSegments.empty(num_points)
    table = _table(pts, off, codes, num_points)
    n_per_feat = np.diff(off)
    if mode == "unitraj_box":
        order = np.argsort(unitraj_group(codes), kind="stable")
        start, count = off[:-1][order], n_per_feat[order]
        return table.with_segments(start, count, start, np.zeros((len(start), 3), np.float32))
    if mode == "pieces":
        start, count, j = _chunks(off[:-1], n_per_feat, num_points)
        prev = np.where(j > 0, start - 1, start)  # continuity across the pieces of a feature
    else:
        xy = table.point_xyz[:, :2].astype(np.float64)
        gap = np.zeros(len(xy), bool)
        if len(xy) > 1:
            gap[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1) > break_distance_m
        gap[0] = True
        run_start = np.flatnonzero(gap)
        run_len = np.diff(np.concatenate([run_start, [len(xy)]]))
        start, count, _ = _chunks(run_start, run_len, num_points)
        prev = start
    check_nbytes((len(start), num_points, 3), np.float32, what="map segments", field="map_features")
    return table.with_segments(start, count, prev, _segment_centres(table, start, count))
