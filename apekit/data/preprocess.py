"""Scenario → compact per-scene arrays the sample builder and the cache share.

Two vectorised steps, both once per scenario:

- :func:`pack_tracks`: tracks resampled onto the builder's time grid (``dt_s``) and packed as
  ``[A, T, 10]`` float32 rows ``x, y, z, l, w, h, heading, vx, vy, valid`` (UniTraj's column
  order of ``center_objects_world``), world frame, metres / radians / m/s.
- :func:`split_polylines`: every map feature resampled at ``point_spacing_m`` by arc length and
  cut into fixed-size segments of P points: ``[S, P, 3]`` points, ``[S, P]`` validity, the
  point before each segment's first point (for UniTraj's "previous point" columns) and the
  segment type. Features stay separate (no joining across features), so no segment spans a gap
  between two features.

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

import numpy as np

from apekit.data.bounds import (
    MAX_DURATION_S,
    MAX_MAP_LENGTH_M,
    MAX_MAP_POINTS,
    check_nbytes,
    checked_count,
)
from apekit.data.schema import MapFeatures, Scenario
from apekit.errors import InvalidValueError, LimitExceededError
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayFloat32, NDArrayInt

@dataclass(frozen=True)
class MapSegments:
    """Fixed-size map segments of one scene (world frame).

    Attributes:
        points_m: ``[S, P, 3]`` float32 points (zeros where invalid).
        valid: ``[S, P]`` bool.
        prev_m: ``[S, 3]`` float32 the point before each segment's first point (the first
            point itself at a feature's start).
        feature_type: ``[S]`` int8 :class:`~apekit.data.schema.MapFeatureType` codes.
        center_m: ``[S, 3]`` float32 mean of the valid points.
    """

    points_m: NDArrayFloat32
    valid: NDArrayBool
    prev_m: NDArrayFloat32
    feature_type: NDArrayInt
    center_m: NDArrayFloat32

    @property
    def num_segments(self) -> int:
        return int(self.valid.shape[0])

    @staticmethod
    def empty(num_points: int) -> "MapSegments":
        return MapSegments(
            np.zeros((0, num_points, 3), np.float32), np.zeros((0, num_points), bool),
            np.zeros((0, 3), np.float32), np.zeros(0, np.int8), np.zeros((0, 3), np.float32),
        )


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


def resample_by_spacing(points: NDArrayFloat, offsets: NDArrayInt, spacing_m: float, dims: int = 2):
    """Resample every polyline at ``spacing_m`` by arc length, plus its exact end point.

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
    n_new = np.where(nonempty, np.floor(total / spacing_m).astype(np.int64) + 1, 0)
    # One extra point for the exact end when the last sample falls short of it.
    end_gap = total - (n_new - 1) * spacing_m
    n_new = n_new + ((end_gap > 1e-6 * spacing_m) & nonempty)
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


def split_polylines(mf: MapFeatures, num_points: int, spacing_m: float) -> MapSegments:
    """Resample features at ``spacing_m`` and cut them into segments of ``num_points`` points."""
    if mf.num_features == 0 or len(mf.points_m) == 0:
        return MapSegments.empty(num_points)
    pts, _, off = resample_by_spacing(mf.points_m, mf.offsets, spacing_m)
    n_per_feat = np.diff(off)
    # Previous point of every resampled point (itself at a feature's first point).
    prev = np.empty_like(pts)
    prev[1:] = pts[:-1]
    first = off[:-1][n_per_feat > 0]
    prev[first] = pts[first]
    segs_per_feat = -(-n_per_feat // num_points)  # ceil
    seg_off = np.concatenate([[0], np.cumsum(segs_per_feat)])
    s_count = int(seg_off[-1])
    check_nbytes((s_count, num_points, 3), np.float32, what="map segments", field="map_features")
    # Position of every point inside its feature → (segment, slot).
    k = np.arange(len(pts)) - np.repeat(off[:-1], n_per_feat)
    seg_idx = np.repeat(seg_off[:-1], n_per_feat) + k // num_points
    slot = k % num_points
    points = np.zeros((s_count, num_points, 3), np.float32)
    valid = np.zeros((s_count, num_points), bool)
    points[seg_idx, slot] = pts
    valid[seg_idx, slot] = True
    seg_prev = np.zeros((s_count, 3), np.float32)
    seg_prev[seg_idx[slot == 0]] = prev[slot == 0]
    seg_type = np.repeat(mf.feature_type, segs_per_feat).astype(np.int8)
    counts = valid.sum(axis=1, keepdims=True)
    center = (points.sum(axis=1) / np.maximum(counts, 1)).astype(np.float32)
    return MapSegments(points, valid, seg_prev, seg_type, center)
