"""Argoverse 2 motion-forecasting reader (pyarrow + json; the ``av2`` package is not needed).

An AV2 scenario is a directory holding ``scenario_<id>.parquet`` (one row per track and time
step) and ``log_map_archive_<id>.json`` (the local vector map). :func:`load_av2_scenario` turns
one such directory into a :class:`~apekit.data.schema.Scenario`; :class:`AV2Source` registers
the reader as ``"av2"``.

Conventions (AV2 leaves these open, so apekit fixes them here):

* **Object sizes.** AV2 records no boxes. Every valid step gets the nominal size of its AV2
  object type, :data:`NOMINAL_SIZE_M` (length x width x height, metres): vehicle 4.5 x 2.0 x 1.6,
  bus 12 x 2.5 x 3.2, pedestrian 0.5 x 0.5 x 1.7, cyclist / motorcyclist 2.0 x 0.7 x 1.7, every
  other type 1 x 1 x 1.
* **Height.** AV2 tracks are 2-D, so track ``z`` is 0 and map ``z`` is set to 0 too (the
  map's city elevation, tens of metres, would otherwise float the map above the agents in the
  agent-centric frame).
* **Time.** ``timestamps_s`` spans ``start_timestamp`` .. ``end_timestamp`` (nanoseconds) in
  ``num_timestamps`` equal steps (10 Hz), starting at 0. ``current_index`` is the largest
  ``timestep`` with ``observed`` true (49 in the released data).
* **Tracks to predict.** The focal track first, then the other scored tracks
  (``object_category`` 2 or 3) in track order. ``Tracks.category`` keeps ``object_category``
  (0 fragment, 1 unscored, 2 scored, 3 focal). ``sdc_index`` is the row of track ``"AV"``.
* **Track order.** Rows follow the first appearance of each ``track_id`` in the parquet file.
* **Bad values.** A NaN or null position, heading or velocity on any row, a duplicate
  ``(track_id, timestep)`` row, or a timestep outside ``[0, num_timestamps)`` raises
  :class:`~apekit.errors.InvalidValueError`; nothing is dropped silently.
* **Map.** Each lane segment gives a centre line, always computed as the mean of its left and
  right boundaries after resampling both by arc length to the same number of points (about one
  per metre; the stored ``centerline``, when present, is not used, so every lane is treated
  alike and keeps the boundaries' ``z``), plus its two boundaries typed by their paint
  (:data:`MARK_TYPE_TO_FEATURE`). Adjacent lanes share a boundary, so a shared boundary appears
  once per lane. Pedestrian crossings become closed ``CROSSWALK`` polygons (``edge1`` then
  ``edge2`` reversed), drivable areas closed ``ROAD_EDGE_BOUNDARY`` polygons. Feature ids are
  ``lane:<id>``, ``lane:<id>:left``, ``lane:<id>:right``, ``crosswalk:<id>`` and
  ``drivable:<id>``.
"""

from __future__ import annotations

import json
import os
from itertools import chain
from operator import itemgetter
from pathlib import Path
from typing import Dict, Final, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from apekit.data.schema import (
    DynamicMapStates,
    MapFeatures,
    MapFeatureType,
    ObjectType,
    Scenario,
    Tracks,
)
from apekit.data.sources import ScenarioSource, register_source
from apekit.errors import (
    CorruptFileError,
    DataError,
    InvalidValueError,
    MissingFieldError,
    UnknownMapFeatureError,
)
from apekit.typing import NDArrayFloat, NDArrayInt

SCENARIO_PREFIX: Final = "scenario_"
MAP_PREFIX: Final = "log_map_archive_"
AV_TRACK_ID: Final = "AV"
#: Spacing (metres) aimed at when resampling lane boundaries to compute centre lines.
CENTERLINE_SPACING_M: Final = 1.0

#: AV2 ``object_type`` → apekit :class:`ObjectType`.
OBJECT_TYPE_MAP: Final[Dict[str, ObjectType]] = {
    "vehicle": ObjectType.VEHICLE,
    "bus": ObjectType.VEHICLE,
    "pedestrian": ObjectType.PEDESTRIAN,
    "cyclist": ObjectType.CYCLIST,
    "motorcyclist": ObjectType.CYCLIST,
    "static": ObjectType.OTHER,
    "background": ObjectType.OTHER,
    "construction": ObjectType.OTHER,
    "riderless_bicycle": ObjectType.OTHER,
    "unknown": ObjectType.OTHER,
}

#: Nominal box per AV2 ``object_type``: ``[3]`` length, width, height in metres.
NOMINAL_SIZE_M: Final[Dict[str, Tuple[float, float, float]]] = {
    "vehicle": (4.5, 2.0, 1.6),
    "bus": (12.0, 2.5, 3.2),
    "pedestrian": (0.5, 0.5, 1.7),
    "cyclist": (2.0, 0.7, 1.7),
    "motorcyclist": (2.0, 0.7, 1.7),
}
DEFAULT_SIZE_M: Final = (1.0, 1.0, 1.0)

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

_STRING_COLUMNS: Final = ("track_id", "object_type", "scenario_id", "focal_track_id")
_INT_COLUMNS: Final = ("object_category", "timestep", "num_timestamps")
_FLOAT_COLUMNS: Final = (
    "position_x", "position_y", "heading", "velocity_x", "velocity_y",
    "start_timestamp", "end_timestamp",
)
#: Columns the reader reads (``city``, ``map_id`` and ``slice_id`` are not needed).
REQUIRED_COLUMNS: Final = ("observed",) + _STRING_COLUMNS + _INT_COLUMNS + _FLOAT_COLUMNS
_STATE_COLUMNS: Final = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")


# --------------------------------------------------------------------------- files


def _is_scenario_file(name: str) -> bool:
    return name.startswith(SCENARIO_PREFIX) and name.endswith(".parquet")


def _is_map_file(name: str) -> bool:
    return name.startswith(MAP_PREFIX) and name.endswith(".json")


def _dir_has(path: str, predicate) -> bool:
    try:
        with os.scandir(path) as it:
            return any(e.is_file() and predicate(e.name) for e in it)
    except OSError:
        return False


def _is_scenario_dir(path: str) -> bool:
    return _dir_has(path, _is_scenario_file)


def _scenario_files(item: str) -> Tuple[Path, Path, str]:
    """``(parquet, map json, scenario id from the file name)`` of one scenario dir or file."""
    p = Path(item)
    if p.is_file():
        parquet, folder = p, p.parent
    else:
        folder = p
        if not folder.is_dir():
            raise MissingFieldError("AV2 scenario directory does not exist", file=item, field="scenario")
        found = sorted(q for q in folder.iterdir() if _is_scenario_file(q.name))
        if not found:
            raise MissingFieldError(
                "no scenario_<id>.parquet in this AV2 scenario directory",
                file=item, field="scenario_parquet",
            )
        if len(found) > 1:
            raise InvalidValueError(
                f"{len(found)} scenario parquet files in one AV2 scenario directory",
                file=item, field="scenario_parquet",
            )
        parquet = found[0]
    scenario_id = parquet.name[len(SCENARIO_PREFIX) : -len(".parquet")]
    map_json = folder / f"{MAP_PREFIX}{scenario_id}.json"
    if not map_json.is_file():
        others = sorted(q for q in folder.iterdir() if _is_map_file(q.name))
        if len(others) != 1:
            raise MissingFieldError(
                f"map archive {map_json.name} not found next to {parquet.name}",
                file=str(folder), record=scenario_id, field="log_map_archive",
            )
        map_json = others[0]
    return parquet, map_json, scenario_id


# --------------------------------------------------------------------------- tracks


def _read_table(parquet: Path, scenario_id: str):
    """The parquet table with the required columns; errors name the file and column."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    loc = dict(file=str(parquet), record=scenario_id)
    try:
        pf = pq.ParquetFile(str(parquet))
        names = set(pf.schema_arrow.names)
        missing = [c for c in REQUIRED_COLUMNS if c not in names]
        if missing:
            raise MissingFieldError(f"parquet lacks column {missing[0]!r}", field=missing[0], **loc)
        table = pf.read(columns=list(REQUIRED_COLUMNS))
    except DataError:
        raise
    except (pa.ArrowException, OSError, ValueError) as err:
        raise CorruptFileError(f"cannot read parquet ({type(err).__name__}: {err})", **loc) from err
    return table


def _is_text(t) -> bool:
    import pyarrow as pa

    return pa.types.is_string(t) or pa.types.is_large_string(t)


def _column(table, name: str, kind: str, loc: Mapping[str, Optional[str]]) -> np.ndarray:
    """One column as a numpy array of ``kind`` (``str``, ``int``, ``float``, ``bool``)."""
    import pyarrow as pa

    col = table.column(name)
    t = col.type
    ok = {
        "str": _is_text(t) or (pa.types.is_dictionary(t) and _is_text(t.value_type)),
        "int": pa.types.is_integer(t),
        "float": pa.types.is_floating(t) or pa.types.is_integer(t),
        "bool": pa.types.is_boolean(t),
    }[kind]
    if not ok:
        raise InvalidValueError(f"column {name!r} has type {t}, expected {kind}", field=name, **loc)
    if col.null_count:
        raise InvalidValueError(f"column {name!r} has {col.null_count} null value(s)", field=name, **loc)
    if kind == "str":
        return col.to_numpy(zero_copy_only=False).astype(str)
    arr = col.to_numpy()
    return arr.astype({"int": np.int64, "float": np.float64, "bool": bool}[kind])


def _single(values: np.ndarray, name: str, loc: Mapping[str, Optional[str]]):
    """The one value a per-scenario column repeats on every row."""
    uniq = np.unique(values)
    if uniq.size != 1:
        raise InvalidValueError(
            f"column {name!r} should hold one value per scenario, found {uniq.size}", field=name, **loc
        )
    return uniq[0]


def _per_track(values: np.ndarray, inverse: np.ndarray, first: np.ndarray, name: str, loc) -> np.ndarray:
    """``[A]`` per-track value of a column, checked to be constant along each track."""
    per = values[first]
    bad = per[inverse] != values
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InvalidValueError(
            f"column {name!r} changes along a track (row {row})", field=name, **loc
        )
    return per


def _build_tracks(table, parquet: Path, scenario_id: str):
    """Dense tracks and per-scenario metadata from the parquet table.

    Returns:
        ``(tracks, timestamps_s [T], current_index, tracks_to_predict [n], sdc_index, scenario_id)``.
    """
    loc: Dict[str, Optional[str]] = dict(file=str(parquet), record=scenario_id)
    if table.num_rows == 0:
        raise InvalidValueError("parquet has no rows", field="track_id", **loc)
    sid = str(_single(_column(table, "scenario_id", "str", loc), "scenario_id", loc))
    loc["record"] = sid
    track_ids = _column(table, "track_id", "str", loc)
    timestep = _column(table, "timestep", "int", loc)
    observed = _column(table, "observed", "bool", loc)
    obj_type = _column(table, "object_type", "str", loc)
    category = _column(table, "object_category", "int", loc)
    num_steps = int(_single(_column(table, "num_timestamps", "int", loc), "num_timestamps", loc))
    start_ns = float(_single(_column(table, "start_timestamp", "float", loc), "start_timestamp", loc))
    end_ns = float(_single(_column(table, "end_timestamp", "float", loc), "end_timestamp", loc))
    focal_id = str(_single(_column(table, "focal_track_id", "str", loc), "focal_track_id", loc))
    state = {c: _column(table, c, "float", loc) for c in _STATE_COLUMNS}

    # NaN checks come before the scatter so the message can name track and step.
    for c in _STATE_COLUMNS:
        bad = ~np.isfinite(state[c])
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            when = "observed" if observed[row] else "unobserved"
            raise InvalidValueError(
                f"non-finite {c} for track {track_ids[row]!r} at timestep {int(timestep[row])} ({when})",
                field=c, **loc,
            )
    if num_steps < 1:
        raise InvalidValueError(f"num_timestamps is {num_steps}", field="num_timestamps", **loc)
    out = (timestep < 0) | (timestep >= num_steps)
    if out.any():
        row = int(np.flatnonzero(out)[0])
        raise InvalidValueError(
            f"timestep {int(timestep[row])} of track {track_ids[row]!r} outside [0, {num_steps})",
            field="timestep", **loc,
        )
    if num_steps > 1 and not end_ns > start_ns:
        raise InvalidValueError("end_timestamp is not after start_timestamp", field="end_timestamp", **loc)
    if not observed.any():
        raise InvalidValueError("no row is observed", field="observed", **loc)

    # Track rows in order of first appearance.
    uniq, first, inverse = np.unique(track_ids, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    row_of = rank[inverse.reshape(-1)]
    first = first[order]
    ids = tuple(uniq[order].tolist())
    n_tracks = len(ids)

    flat = row_of * num_steps + timestep
    counts = np.bincount(flat, minlength=n_tracks * num_steps)
    if (counts > 1).any():
        cell = int(np.flatnonzero(counts > 1)[0])
        raise InvalidValueError(
            f"track {ids[cell // num_steps]!r} has two rows at timestep {cell % num_steps}",
            field="timestep", **loc,
        )

    type_names = _per_track(obj_type, row_of, first, "object_type", loc)
    unknown = ~np.isin(type_names, list(OBJECT_TYPE_MAP))
    if unknown.any():
        a = int(np.flatnonzero(unknown)[0])
        raise InvalidValueError(
            f"unknown AV2 object_type {type_names[a]!r} of track {ids[a]!r}", field="object_type", **loc
        )
    track_category = _per_track(category, row_of, first, "object_category", loc)

    valid = np.zeros((n_tracks, num_steps), dtype=bool)
    valid[row_of, timestep] = True
    position = np.zeros((n_tracks, num_steps, 3))
    position[row_of, timestep, 0] = state["position_x"]
    position[row_of, timestep, 1] = state["position_y"]
    heading = np.zeros((n_tracks, num_steps))
    heading[row_of, timestep] = state["heading"]
    velocity = np.zeros((n_tracks, num_steps, 2))
    velocity[row_of, timestep, 0] = state["velocity_x"]
    velocity[row_of, timestep, 1] = state["velocity_y"]
    kinds, kind_of = np.unique(type_names, return_inverse=True)  # a handful of type names
    box = np.array([NOMINAL_SIZE_M.get(str(k), DEFAULT_SIZE_M) for k in kinds]).reshape(-1, 3)[kind_of]
    type_code = np.array([int(OBJECT_TYPE_MAP[str(k)]) for k in kinds], dtype=np.int8)[kind_of]
    size = np.where(valid[..., None], box[:, None, :], 0.0)

    tracks = Tracks(
        track_id=ids,
        object_type=type_code.reshape(n_tracks),
        position_m=position,
        heading_rad=heading,
        velocity_mps=velocity,
        size_m=size,
        valid=valid,
        category=track_category.astype(np.int8),
    )

    if focal_id not in ids:
        raise InvalidValueError(f"focal track {focal_id!r} has no rows", field="focal_track_id", **loc)
    focal_row = ids.index(focal_id)
    scored = np.flatnonzero(track_category >= 2)
    to_predict = np.concatenate([[focal_row], scored[scored != focal_row]]).astype(np.int64)

    duration_s = (end_ns - start_ns) * 1e-9 if num_steps > 1 else 0.0
    timestamps_s = np.linspace(0.0, duration_s, num_steps)
    current_index = int(timestep[observed].max())
    sdc_index = ids.index(AV_TRACK_ID) if AV_TRACK_ID in ids else -1
    return tracks, timestamps_s, current_index, to_predict, sdc_index, sid


# --------------------------------------------------------------------------- map geometry


def _cumulative_arclength(points: NDArrayFloat, offsets: NDArrayInt) -> Tuple[NDArrayFloat, NDArrayInt]:
    """Arc length from each polyline's start.

    Args:
        points: ``[P, 3]`` concatenated polylines (metres).
        offsets: ``[N + 1]`` polyline starts; every polyline has at least 2 points.

    Returns:
        ``s [P]`` metres from the start of the point's own polyline, and ``seg [P]`` its polyline.
    """
    lengths = np.diff(offsets)
    seg = np.repeat(np.arange(lengths.size), lengths)
    step = np.linalg.norm(np.diff(points, axis=0), axis=1)
    step[seg[1:] != seg[:-1]] = 0.0  # no length across polyline joins
    cum = np.concatenate([[0.0], np.cumsum(step)])
    return cum - cum[offsets[:-1]][seg], seg


def resample_polylines(points: NDArrayFloat, offsets: NDArrayInt, counts: NDArrayInt) -> NDArrayFloat:
    """Resample each polyline to ``counts[i]`` points evenly spaced in arc length.

    All polylines are interpolated in one ``np.interp`` call per coordinate: polyline ``i`` is
    parametrised by ``2 i + s / length_i`` so the parameters of different polylines never meet.

    Args:
        points: ``[P, D]`` concatenated polylines, each with at least 2 points.
        offsets: ``[N + 1]`` polyline starts in ``points``.
        counts: ``[N]`` points wanted per polyline, each at least 2.

    Returns:
        ``[sum(counts), D]`` resampled points, polyline after polyline; the first and last
        points of every polyline are kept.
    """
    s, seg = _cumulative_arclength(points, offsets)
    total = s[offsets[1:] - 1]
    index_in = np.arange(points.shape[0]) - offsets[:-1][seg]
    n_in = np.diff(offsets)
    # Degenerate (zero-length) polylines fall back to a uniform parameter over their points.
    u = np.where(total[seg] > 0, s / np.where(total > 0, total, 1.0)[seg], index_in / (n_in[seg] - 1))
    param = 2.0 * seg + u
    counts = np.asarray(counts, dtype=np.int64)
    q_seg = np.repeat(np.arange(counts.size), counts)
    q_off = np.concatenate([[0], np.cumsum(counts)[:-1]])
    q = 2.0 * q_seg + (np.arange(q_seg.size) - q_off[q_seg]) / (counts[q_seg] - 1)
    return np.stack([np.interp(q, param, points[:, d]) for d in range(points.shape[1])], axis=1)


def lane_centerlines(
    left: NDArrayFloat, left_offsets: NDArrayInt, right: NDArrayFloat, right_offsets: NDArrayInt,
    spacing_m: float = CENTERLINE_SPACING_M,
) -> Tuple[NDArrayFloat, NDArrayInt]:
    """Centre lines of lanes as the mean of their resampled left and right boundaries.

    Both boundaries of lane ``i`` are resampled by arc length to ``n_i`` points, where ``n_i``
    is the largest of the two point counts and ``ceil(mean length / spacing_m) + 1``.

    Args:
        left, right: ``[P_l, 3]``, ``[P_r, 3]`` concatenated boundaries (metres), both running
            in the lane's direction of travel, each with at least 2 points.
        left_offsets, right_offsets: ``[N + 1]`` boundary starts.
        spacing_m: target spacing of the centre-line points (metres).

    Returns:
        ``([sum n_i, 3] centre-line points, [N + 1] offsets)``.
    """
    s_l, _ = _cumulative_arclength(left, left_offsets)
    s_r, _ = _cumulative_arclength(right, right_offsets)
    mean_len = 0.5 * (s_l[left_offsets[1:] - 1] + s_r[right_offsets[1:] - 1])
    counts = np.maximum.reduce([
        np.diff(left_offsets), np.diff(right_offsets),
        np.ceil(mean_len / spacing_m).astype(np.int64) + 1,
    ])
    centre = 0.5 * (
        resample_polylines(left, left_offsets, counts) + resample_polylines(right, right_offsets, counts)
    )
    return centre, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


# --------------------------------------------------------------------------- map json


def _load_json(path: Path, scenario_id: str) -> dict:
    loc = dict(file=str(path), record=scenario_id)
    try:
        with open(path, "rb") as fh:
            data = json.loads(fh.read())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CorruptFileError(f"cannot decode map json ({err})", field="json", **loc) from err
    except OSError as err:
        raise CorruptFileError(f"cannot read map json ({err})", **loc) from err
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


_XYZ = itemgetter("x", "y", "z")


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
    except (KeyError, TypeError, ValueError):
        for pts, field in zip(lists, fields):
            try:
                np.array([_XYZ(p) for p in pts], dtype=np.float64).reshape(-1, 3)
            except KeyError as err:
                raise MissingFieldError(f"map point lacks {err}", field=field, **loc) from None
            except (TypeError, ValueError) as err:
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


#: A run of map features: ``(ids, [M] types, [P, 3] points, [M + 1] offsets)``.
_Block = Tuple[Tuple[str, ...], NDArrayInt, NDArrayFloat, NDArrayInt]


def _closed(points: NDArrayFloat) -> NDArrayFloat:
    """``points`` with the first point appended unless the ring is already closed."""
    if len(points) and not np.array_equal(points[0], points[-1]):
        return np.concatenate([points, points[:1]], axis=0)
    return points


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


# --------------------------------------------------------------------------- scenario


def load_av2_scenario(scenario_dir) -> Scenario:
    """Read one AV2 motion-forecasting scenario.

    Args:
        scenario_dir: the directory holding ``scenario_<id>.parquet`` and
            ``log_map_archive_<id>.json``, or the parquet file itself.

    Returns:
        A validated :class:`Scenario` (``dataset_name="av2"``, ``source`` = ``scenario_dir``).

    Raises:
        MissingFieldError: a file, column or map key is missing.
        CorruptFileError: the parquet or json cannot be decoded.
        InvalidValueError: NaN states, duplicate rows, inconsistent per-scenario columns, ...
        UnknownMapFeatureError: an unknown lane type or lane mark type.
    """
    source = str(scenario_dir)
    parquet, map_json, file_id = _scenario_files(source)
    table = _read_table(parquet, file_id)
    tracks, timestamps_s, current, to_predict, sdc, sid = _build_tracks(table, parquet, file_id)
    map_features = load_av2_map(map_json, sid)
    return Scenario(
        scenario_id=sid,
        dataset_name="av2",
        timestamps_s=timestamps_s,
        current_index=current,
        tracks=tracks,
        map_features=map_features,
        dynamic_map_states=DynamicMapStates.empty(len(timestamps_s)),
        tracks_to_predict=to_predict,
        sdc_index=sdc,
        map_center_m=np.zeros(3),
        source=source,
    ).validate()


#: How many sub-directories ``can_read`` inspects before deciding a directory is not AV2.
_PROBE_SUBDIRS: Final = 32


@register_source
class AV2Source(ScenarioSource):
    """Argoverse 2 motion forecasting: a scenario directory, a directory of them, or a
    ``scenario_<id>.parquet`` file. One work item per scenario directory."""

    name = "av2"

    @classmethod
    def can_read(cls, path: str) -> bool:
        p = Path(path)
        if p.is_file():
            return _is_scenario_file(p.name)
        if not p.is_dir():
            return False
        if _is_scenario_dir(str(p)):
            return True
        try:
            with os.scandir(p) as it:
                probed = 0
                for e in it:
                    if e.is_dir():
                        if _is_scenario_dir(e.path):
                            return True
                        probed += 1
                        if probed >= _PROBE_SUBDIRS:
                            break
        except OSError:
            return False
        return False

    @classmethod
    def list_items(cls, path: str) -> List[str]:
        """The scenario directories under ``path`` (sorted), or ``[path]`` for a single one.

        A sub-directory holding only one of the two AV2 files is listed too, so that reading it
        reports the missing file instead of skipping it silently.
        """
        p = Path(path)
        if p.is_file() or _is_scenario_dir(str(p)):
            return [str(p)]
        both = lambda n: _is_scenario_file(n) or _is_map_file(n)  # noqa: E731
        return sorted(str(d) for d in p.iterdir() if d.is_dir() and _dir_has(str(d), both))

    @classmethod
    def read_item(cls, item: str) -> Iterator[Scenario]:
        yield load_av2_scenario(item)
