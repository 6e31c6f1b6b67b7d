"""Curve construction: cubic Béziers (sampled, or fitted to end tangents) and sideways offsets
of reference polylines."""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from apekit.data.synthetic.roads.polylines import PolylineSet, unit, wrap_angle
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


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
    t0 = unit(np.asarray(h0, float).reshape(-1))
    t3 = unit(np.asarray(h3, float).reshape(-1))
    d = p3 - p0
    chord = np.linalg.norm(d, axis=-1)
    det = t0[:, 0] * t3[:, 1] - t0[:, 1] * t3[:, 0]
    safe = np.where(np.abs(det) > 1e-6, det, 1.0)
    a = (d[:, 0] * t3[:, 1] - d[:, 1] * t3[:, 0]) / safe
    b = (t0[:, 0] * d[:, 1] - t0[:, 1] * d[:, 0]) / safe
    theta = np.abs(wrap_angle(np.asarray(h3, float).reshape(-1) - np.asarray(h0, float).reshape(-1)))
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
            one scalar per output (no per-point offsets).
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
