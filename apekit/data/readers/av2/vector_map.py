"""AV2 ``log_map_archive_<id>.json`` → :class:`~apekit.data.schema.MapFeatures`.

* Each lane segment gives a centre line, the mean of its left and right boundaries after both
  are resampled by arc length to the same number of points (about one per metre,
  :func:`lane_centerlines`; a stored ``centerline`` is not used), plus the two boundaries typed
  by their paint (:data:`MARK_TYPE_TO_FEATURE`).
* Pedestrian crossings become closed ``CROSSWALK`` polygons, drivable areas closed
  ``ROAD_EDGE_BOUNDARY`` polygons. Feature ids: ``lane:<id>``, ``lane:<id>:left``,
  ``lane:<id>:right``, ``crosswalk:<id>``, ``drivable:<id>``.
* Map ``z`` is set to 0, like the 2-D tracks.

Details: ``docs/data.md`` (Argoverse 2).
"""

from __future__ import annotations

import json
from itertools import chain
from operator import itemgetter
from pathlib import Path
from typing import Dict, Final, List, Mapping, Sequence, Tuple

import numpy as np

from apekit.data.preprocess import arclength, resample_polylines
from apekit.data.schema import MapFeatures, MapFeatureType
from apekit.errors import (
    CorruptFileError,
    InvalidValueError,
    LimitExceededError,
    MissingFieldError,
    UnknownMapFeatureError,
)
from apekit.typing import NDArrayFloat, NDArrayInt

#: Spacing (metres) aimed at when resampling lane boundaries to compute centre lines.
CENTERLINE_SPACING_M: Final = 1.0
#: Longest lane boundary accepted (metres). AV2 lane segments end at every intersection and
#: lane change (the longest in the test scenario is 63 m); the bound caps the centre-line
#: points a file can ask for (about one per metre) before they are allocated.
MAX_LANE_LENGTH_M: Final = 2_000.0

#: AV2 ``lane_type`` → centre-line feature type.
LANE_TYPE_MAP: Final[Dict[str, MapFeatureType]] = {
    "VEHICLE": MapFeatureType.LANE_SURFACE_STREET,
    "BUS": MapFeatureType.LANE_SURFACE_STREET,
    "BIKE": MapFeatureType.LANE_BIKE_LANE,
}

#: AV2 ``LaneMarkType`` → boundary feature type. apekit has no broken-double-white or
#: dash-solid-white code: DOUBLE_DASH_WHITE maps to broken single white (crossable) and the
#: mixed white lines to solid double white (not crossable from one side). Blue paint (parking)
#: and unpainted boundaries are ROAD_LINE_UNKNOWN.
MARK_TYPE_TO_FEATURE: Final[Dict[str, MapFeatureType]] = {
    "DASHED_WHITE": MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE,
    "SOLID_WHITE": MapFeatureType.ROAD_LINE_SOLID_SINGLE_WHITE,
    "DOUBLE_SOLID_WHITE": MapFeatureType.ROAD_LINE_SOLID_DOUBLE_WHITE,
    "DOUBLE_DASH_WHITE": MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE,
    "DASH_SOLID_WHITE": MapFeatureType.ROAD_LINE_SOLID_DOUBLE_WHITE,
    "SOLID_DASH_WHITE": MapFeatureType.ROAD_LINE_SOLID_DOUBLE_WHITE,
    "DASHED_YELLOW": MapFeatureType.ROAD_LINE_BROKEN_SINGLE_YELLOW,
    "DOUBLE_DASH_YELLOW": MapFeatureType.ROAD_LINE_BROKEN_DOUBLE_YELLOW,
    "SOLID_YELLOW": MapFeatureType.ROAD_LINE_SOLID_SINGLE_YELLOW,
    "DOUBLE_SOLID_YELLOW": MapFeatureType.ROAD_LINE_SOLID_DOUBLE_YELLOW,
    "DASH_SOLID_YELLOW": MapFeatureType.ROAD_LINE_PASSING_DOUBLE_YELLOW,
    "SOLID_DASH_YELLOW": MapFeatureType.ROAD_LINE_PASSING_DOUBLE_YELLOW,
    "SOLID_BLUE": MapFeatureType.ROAD_LINE_UNKNOWN,
    "NONE": MapFeatureType.ROAD_LINE_UNKNOWN,
    "UNKNOWN": MapFeatureType.ROAD_LINE_UNKNOWN,
}

_XYZ = itemgetter("x", "y", "z")

#: A run of map features: ``(ids, [M] types, [P, 3] points, [M + 1] offsets)``.
_Block = Tuple[Tuple[str, ...], NDArrayInt, NDArrayFloat, NDArrayInt]


# --------------------------------------------------------------------------- geometry


def lane_centerlines(
    left: NDArrayFloat, left_offsets: NDArrayInt, right: NDArrayFloat, right_offsets: NDArrayInt,
    spacing_m: float = CENTERLINE_SPACING_M,
) -> Tuple[NDArrayFloat, NDArrayInt]:
    """Centre lines of lanes as the mean of their resampled left and right boundaries.

    Both boundaries of lane ``i`` are resampled by arc length (measured in 3-D) to ``n_i``
    points, where ``n_i`` is the largest of the two point counts and
    ``ceil(mean length / spacing_m) + 1``.

    Args:
        left, right: ``[P_l, 3]``, ``[P_r, 3]`` concatenated boundaries (metres), both running
            in the lane's direction of travel, each with at least 2 points.
        left_offsets, right_offsets: ``[N + 1]`` boundary starts.
        spacing_m: target spacing of the centre-line points (metres).

    Returns:
        ``([sum n_i, 3] centre-line points, [N + 1] offsets)``.
    """
    s_l, _ = arclength(left, left_offsets, dims=3)
    s_r, _ = arclength(right, right_offsets, dims=3)
    mean_len = 0.5 * (s_l[left_offsets[1:] - 1] + s_r[right_offsets[1:] - 1])
    counts = np.maximum.reduce([
        np.diff(left_offsets), np.diff(right_offsets),
        np.ceil(mean_len / spacing_m).astype(np.int64) + 1,
    ])
    centre = 0.5 * (
        resample_polylines(left, left_offsets, counts, dims=3)
        + resample_polylines(right, right_offsets, counts, dims=3)
    )
    return centre, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def _polyline_lengths(points: NDArrayFloat, offsets: NDArrayInt) -> NDArrayFloat:
    """``[N]`` 3-D length of each polyline (each with at least 2 points); ``inf`` where the
    coordinates are too large to measure, so one huge polyline does not spill into the next."""
    if len(offsets) < 2:
        return np.zeros(0)
    with np.errstate(over="ignore", invalid="ignore"):
        d = np.linalg.norm(np.diff(points, axis=0), axis=1)
        d[offsets[1:-1] - 1] = 0.0  # the step from one polyline's end to the next one's start
        out = np.add.reduceat(d, offsets[:-1])
    return np.where(np.isnan(out), np.inf, out)


def _closed(points: NDArrayFloat) -> NDArrayFloat:
    """``points`` with the first point appended unless the ring is already closed."""
    if len(points) and not np.array_equal(points[0], points[-1]):
        return np.concatenate([points, points[:1]], axis=0)
    return points


# --------------------------------------------------------------------------- json


def _load_json(path: Path, scenario_id: str) -> dict:
    loc = dict(file=str(path), record=scenario_id)
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as err:
        raise CorruptFileError(f"cannot read map json ({err})", **loc) from err
    try:
        data = json.loads(raw)
    except RecursionError:
        raise CorruptFileError("cannot decode map json (nested too deeply)", field="json", **loc) from None
    except ValueError as err:  # JSONDecodeError, UnicodeDecodeError, an integer of > 4300 digits
        raise CorruptFileError(f"cannot decode map json ({err})", field="json", **loc) from None
    if not isinstance(data, dict):
        raise InvalidValueError("map json is not an object", field="json", **loc)
    for key in ("lane_segments", "pedestrian_crossings", "drivable_areas"):
        if key not in data:
            raise MissingFieldError(f"map json lacks {key!r}", field=key, **loc)
        if not isinstance(data[key], dict):
            raise InvalidValueError(f"map json {key!r} is not an object", field=key, **loc)
    return data


def _get(record: Mapping, key: str, field: str, loc) -> object:
    if not isinstance(record, Mapping):
        raise InvalidValueError("map element is not an object", field=field.rsplit(".", 1)[0], **loc)
    if key not in record:
        raise MissingFieldError(f"map element lacks {key!r}", field=field, **loc)
    return record[key]


def _polyline_points(
    lists: Sequence[object], fields: Sequence[str], min_points: int, loc
) -> Tuple[NDArrayFloat, NDArrayInt]:
    """Concatenate JSON point lists (``[{x, y, z}, ...]``) into ``([P, 3], [N + 1] offsets)``.

    The points of all lists are converted in one pass; only when that fails are the lists
    checked one by one to name the bad one in the error.
    """
    try:
        lengths = np.fromiter((len(p) for p in lists), dtype=np.int64, count=len(lists))
        flat = np.array(list(map(_XYZ, chain.from_iterable(lists))), dtype=np.float64).reshape(-1, 3)
    except (KeyError, TypeError, ValueError, OverflowError):
        # OverflowError: a JSON integer past float64's range (json reads 1e400 written as
        # digits as an int).
        for pts, field in zip(lists, fields):
            try:
                np.array([_XYZ(p) for p in pts], dtype=np.float64).reshape(-1, 3)
            except KeyError as err:
                raise MissingFieldError(f"map point lacks {err}", field=field, **loc) from None
            except (TypeError, ValueError, OverflowError) as err:
                raise InvalidValueError(f"bad map point ({err})", field=field, **loc) from None
        raise
    short = lengths < min_points
    if short.any():
        i = int(np.flatnonzero(short)[0])
        raise InvalidValueError(
            f"polyline has {int(lengths[i])} point(s), needs at least {min_points}", field=fields[i], **loc
        )
    bad = ~np.isfinite(flat).all(axis=1)
    if bad.any():
        i = int(np.searchsorted(np.cumsum(lengths), np.flatnonzero(bad)[0], side="right"))
        raise InvalidValueError("non-finite map point", field=fields[i], **loc)
    return flat, np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


# --------------------------------------------------------------------------- features


def _lane_features(lanes: Mapping[str, object], loc) -> List[_Block]:
    """Blocks ``(ids, types, points, offsets)`` for lane centre lines, left and right boundaries."""
    keys = list(lanes)
    f = [f"lane_segments.{k}" for k in keys]
    recs = [lanes[k] for k in keys]
    lane_types = [_get(r, "lane_type", f"{p}.lane_type", loc) for r, p in zip(recs, f)]
    centre_types = []
    for lt, p in zip(lane_types, f):
        if not isinstance(lt, str) or lt not in LANE_TYPE_MAP:
            raise UnknownMapFeatureError(f"unknown AV2 lane_type {lt!r}", field=f"{p}.lane_type", **loc)
        centre_types.append(int(LANE_TYPE_MAP[lt]))
    side_types = {}
    for side in ("left", "right"):
        codes = []
        for r, p in zip(recs, f):
            mark = _get(r, f"{side}_lane_mark_type", f"{p}.{side}_lane_mark_type", loc)
            if not isinstance(mark, str) or mark not in MARK_TYPE_TO_FEATURE:
                raise UnknownMapFeatureError(
                    f"unknown AV2 lane mark type {mark!r}", field=f"{p}.{side}_lane_mark_type", **loc
                )
            codes.append(int(MARK_TYPE_TO_FEATURE[mark]))
        side_types[side] = np.array(codes, dtype=np.int8)
    bounds = {}
    for side in ("left", "right"):
        fields = [f"{p}.{side}_lane_boundary" for p in f]
        lists = [_get(r, f"{side}_lane_boundary", fld, loc) for r, fld in zip(recs, fields)]
        bounds[side] = _polyline_points(lists, fields, 2, loc)
    (lp, lo), (rp, ro) = bounds["left"], bounds["right"]
    for side, (pts, off) in bounds.items():
        length = _polyline_lengths(pts, off)
        long = ~(length <= MAX_LANE_LENGTH_M)
        if long.any():
            i = int(np.flatnonzero(long)[0])
            raise LimitExceededError(
                f"lane boundary is {float(length[i]):.6g} m long, more than {MAX_LANE_LENGTH_M:g} m",
                field=f"{f[i]}.{side}_lane_boundary", **loc,
            )
    centre, co = lane_centerlines(lp, lo, rp, ro) if keys else (np.zeros((0, 3)), np.zeros(1, np.int64))
    return [
        (tuple(f"lane:{k}" for k in keys), np.array(centre_types, np.int8), centre, co),
        (tuple(f"lane:{k}:left" for k in keys), side_types["left"], lp, lo),
        (tuple(f"lane:{k}:right" for k in keys), side_types["right"], rp, ro),
    ]


def _polygon_block(ids: Sequence[str], rings: Sequence[NDArrayFloat], ftype: MapFeatureType) -> _Block:
    lengths = np.array([len(r) for r in rings], dtype=np.int64)
    points = np.concatenate(rings, axis=0) if rings else np.zeros((0, 3))
    return (
        tuple(ids), np.full(len(ids), int(ftype), np.int8), points,
        np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
    )


def _crosswalk_features(crossings: Mapping[str, object], loc) -> _Block:
    """Closed polygons: ``edge1`` then ``edge2`` reversed."""
    keys = list(crossings)
    e = {}
    for edge in ("edge1", "edge2"):
        fields = [f"pedestrian_crossings.{k}.{edge}" for k in keys]
        lists = [_get(crossings[k], edge, fld, loc) for k, fld in zip(keys, fields)]
        e[edge] = _polyline_points(lists, fields, 1, loc)
    (p1, o1), (p2, o2) = e["edge1"], e["edge2"]
    rings = [
        _closed(np.concatenate([p1[o1[i] : o1[i + 1]], p2[o2[i] : o2[i + 1]][::-1]], axis=0))
        for i in range(len(keys))
    ]
    return _polygon_block([f"crosswalk:{k}" for k in keys], rings, MapFeatureType.CROSSWALK)


def _drivable_features(areas: Mapping[str, object], loc) -> _Block:
    keys = list(areas)
    fields = [f"drivable_areas.{k}.area_boundary" for k in keys]
    lists = [_get(areas[k], "area_boundary", fld, loc) for k, fld in zip(keys, fields)]
    pts, off = _polyline_points(lists, fields, 2, loc)
    rings = [_closed(pts[off[i] : off[i + 1]]) for i in range(len(keys))]
    return _polygon_block([f"drivable:{k}" for k in keys], rings, MapFeatureType.ROAD_EDGE_BOUNDARY)


def load_av2_map(map_json: Path, scenario_id: str = "") -> MapFeatures:
    """Map features of one ``log_map_archive_<id>.json`` (see the module docstring)."""
    loc = dict(file=str(map_json), record=scenario_id or None)
    data = _load_json(Path(map_json), scenario_id or None)
    blocks = _lane_features(data["lane_segments"], loc)
    blocks.append(_crosswalk_features(data["pedestrian_crossings"], loc))
    blocks.append(_drivable_features(data["drivable_areas"], loc))
    ids = tuple(chain.from_iterable(b[0] for b in blocks))
    types = np.concatenate([b[1] for b in blocks]).astype(np.int8)
    points = np.concatenate([b[2] for b in blocks], axis=0).reshape(-1, 3)
    shifts = np.cumsum([0] + [b[3][-1] for b in blocks[:-1]])
    offsets = np.concatenate([[0]] + [b[3][1:] + s for b, s in zip(blocks, shifts)]).astype(np.int64)
    points = points.copy()
    points[:, 2] = 0.0  # tracks are 2-D: keep map and tracks in one plane
    return MapFeatures(feature_id=ids, feature_type=types, points_m=points, offsets=offsets)
