"""Flattened polyline sets with arc length and tangent headings, and small helpers on them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np

from apekit.typing import NDArrayFloat, NDArrayInt

#: Gap in metres between consecutive polylines on the global arc-length axis of a
#: :class:`PolylineSet` (keeps that axis strictly increasing across polylines).
_GLOBAL_GAP_M = 1.0


def wrap_angle(a: NDArrayFloat) -> NDArrayFloat:
    """Angles wrapped to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def unit(h: NDArrayFloat) -> NDArrayFloat:
    """``[..., 2]`` unit vectors of headings ``h``."""
    return np.stack([np.cos(h), np.sin(h)], axis=-1)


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
        dh = np.abs(wrap_angle(np.diff(self.heading_rad)))
        ds = np.maximum(np.diff(self.arc_m), 1e-3)
        kappa = np.zeros(self.points_m.shape[0])
        kappa[:-1] = dh / ds
        kappa[self.offsets[1:] - 1] = 0.0  # the step from one polyline to the next
        return np.maximum.reduceat(kappa, self.offsets[:-1])

    def mirrored(self) -> "PolylineSet":
        """The mirror image across the x axis."""
        return PolylineSet(self.points_m * np.array([1.0, -1.0]), self.offsets, self.arc_m,
                           -self.heading_rad, self.length_m, self.base_m, self.global_arc_m,
                           self.cos_h, -self.sin_h)


def empty_set() -> PolylineSet:
    """A set of no polylines."""
    return PolylineSet.from_points(np.zeros((0, 2)), np.zeros(0, np.int64))


def concat_sets(parts: Sequence[Tuple[NDArrayFloat, NDArrayInt]]) -> PolylineSet:
    """One set from ``(points, counts)`` parts (empty parts skipped)."""
    parts = [p for p in parts if len(p[1])]
    if not parts:
        return empty_set()
    return PolylineSet.from_points(np.concatenate([p[0] for p in parts]),
                                   np.concatenate([p[1] for p in parts]))


def decimate(points_m: NDArrayFloat, counts: NDArrayInt, every: int) -> Tuple[NDArrayFloat, NDArrayInt]:
    """Keep every ``every``-th point of each flattened polyline, and always its last one."""
    counts = np.asarray(counts, np.int64)
    if every <= 1 or counts.size == 0:
        return points_m, counts
    owner = np.repeat(np.arange(counts.size), counts)
    local = np.arange(owner.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    keep = (local % every == 0) | (local == counts[owner] - 1)
    return points_m[keep], np.bincount(owner[keep], minlength=counts.size).astype(np.int64)
