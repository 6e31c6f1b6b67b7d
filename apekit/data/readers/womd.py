"""Reader for raw Waymo Open Motion Dataset files (TFRecords of ``Scenario`` protos), no TensorFlow.

Framing comes from :mod:`apekit.data.tfrecord`, decoding from :mod:`apekit.data.protowire`
and the field numbers below, taken from WOMD's public ``scenario.proto`` and ``map.proto``
(proto2: repeated scalars may arrive packed or not; both are accepted).

Conversion to :class:`~apekit.data.schema.Scenario`:

* ``timestamps_seconds`` → ``timestamps_s``, made relative to the first step.
* ``tracks``: ``id`` (int) → string track id, ``object_type`` → :class:`ObjectType` (same codes;
  an enum value outside 0-4 reads as ``UNSET``, as a protobuf parser would). Each track must
  have one ``ObjectState`` per timestamp. States are decoded together: the common 59-byte
  encoding (every field present) through one numpy structured view, the rest field by field.
  Values at invalid steps are zeroed.
* ``map_features``: the ``feature_data`` oneof picks the kind; lane / road line / road edge
  ``type`` enums map onto :class:`MapFeatureType`; a stop sign is its single ``position``;
  crosswalk, speed bump and driveway polygons are closed by repeating their first point. A
  feature with no known kind raises :class:`UnknownMapFeatureError`.
* ``dynamic_map_states`` (one per step) → :class:`DynamicMapStates`: lanes in order of first
  appearance, ``[L, T]`` signal codes (0 where a lane is not reported), the lane's first stop
  point.
* ``tracks_to_predict[].track_index``, ``sdc_track_index`` (``-1`` if absent) and
  ``current_time_index`` (0 if absent) are copied. ``objects_of_interest`` and
  ``difficulty`` have no place in the schema and are not read.

Errors name the file and the record as ``#<index>`` (plus ``/<scenario id>`` once known);
malformed protobuf bytes raise :class:`CorruptFileError` with the message path as field.
"""

from __future__ import annotations

import re
from contextlib import contextmanager
from enum import IntEnum
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from apekit.data import protowire as pw
from apekit.data.schema import (
    DynamicMapStates,
    MapFeatures,
    MapFeatureType,
    ObjectType,
    Scenario,
    Tracks,
)
from apekit.data.sources import ScenarioSource, register_source
from apekit.data.tfrecord import iter_records
from apekit.errors import (
    CorruptFileError,
    DataError,
    InvalidValueError,
    MissingFieldError,
    UnknownMapFeatureError,
)
from apekit.typing import NDArrayFloat, PathLike

DATASET_NAME = "waymo"

# ------------------------------------------------------------------ schema: field numbers


class ScenarioField(IntEnum):
    TIMESTAMPS_SECONDS = 1  # repeated double
    TRACKS = 2  # repeated Track
    OBJECTS_OF_INTEREST = 4  # repeated int32
    SCENARIO_ID = 5  # string
    SDC_TRACK_INDEX = 6  # int32
    DYNAMIC_MAP_STATES = 7  # repeated DynamicMapState
    MAP_FEATURES = 8  # repeated MapFeature
    CURRENT_TIME_INDEX = 10  # int32
    TRACKS_TO_PREDICT = 11  # repeated RequiredPrediction


class TrackField(IntEnum):
    ID = 1  # int32
    OBJECT_TYPE = 2  # enum Track.ObjectType
    STATES = 3  # repeated ObjectState


class ObjectStateField(IntEnum):
    CENTER_X = 2  # double
    CENTER_Y = 3  # double
    CENTER_Z = 4  # double
    LENGTH = 5  # float
    WIDTH = 6  # float
    HEIGHT = 7  # float
    HEADING = 8  # float
    VELOCITY_X = 9  # float
    VELOCITY_Y = 10  # float
    VALID = 11  # bool


class RequiredPredictionField(IntEnum):
    TRACK_INDEX = 1  # int32
    DIFFICULTY = 2  # enum


class DynamicMapStateField(IntEnum):
    LANE_STATES = 1  # repeated TrafficSignalLaneState


class LaneStateField(IntEnum):
    LANE = 1  # int64
    STATE = 2  # enum TrafficSignalLaneState.State (0-8)
    STOP_POINT = 3  # MapPoint


class MapFeatureField(IntEnum):
    ID = 1  # int64
    LANE = 3  # LaneCenter
    ROAD_LINE = 4  # RoadLine
    ROAD_EDGE = 5  # RoadEdge
    STOP_SIGN = 7  # StopSign
    CROSSWALK = 8  # Crosswalk
    SPEED_BUMP = 9  # SpeedBump
    DRIVEWAY = 10  # Driveway


class MapPointField(IntEnum):
    X = 1
    Y = 2
    Z = 3  # doubles, metres


#: Signal state codes 0 (unknown) .. 8 (flashing caution).
NUM_SIGNAL_STATES = 9

_LANE_TYPES = {
    0: MapFeatureType.LANE_UNDEFINED,
    1: MapFeatureType.LANE_FREEWAY,
    2: MapFeatureType.LANE_SURFACE_STREET,
    3: MapFeatureType.LANE_BIKE_LANE,
}
_ROAD_LINE_TYPES = {0: MapFeatureType.ROAD_LINE_UNKNOWN} | {
    k: MapFeatureType(MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE + k - 1) for k in range(1, 9)
}
_ROAD_EDGE_TYPES = {
    0: MapFeatureType.ROAD_EDGE_UNKNOWN,
    1: MapFeatureType.ROAD_EDGE_BOUNDARY,
    2: MapFeatureType.ROAD_EDGE_MEDIAN,
}


class _Kind:
    """How one ``feature_data`` alternative is read."""

    def __init__(self, name, type_field, types, points_field, fixed_type=None, closed=False):
        self.name = name
        self.type_field = type_field  # enum field number in the sub-message, or None
        self.types = types  # enum value → MapFeatureType
        self.points_field = points_field  # repeated MapPoint field number
        self.fixed_type = fixed_type
        self.closed = closed


_KINDS: Dict[int, _Kind] = {
    MapFeatureField.LANE: _Kind("lane", 2, _LANE_TYPES, 8),
    MapFeatureField.ROAD_LINE: _Kind("road_line", 1, _ROAD_LINE_TYPES, 2),
    MapFeatureField.ROAD_EDGE: _Kind("road_edge", 1, _ROAD_EDGE_TYPES, 2),
    MapFeatureField.STOP_SIGN: _Kind("stop_sign", None, None, 2, MapFeatureType.STOP_SIGN),
    MapFeatureField.CROSSWALK: _Kind("crosswalk", None, None, 1, MapFeatureType.CROSSWALK, True),
    MapFeatureField.SPEED_BUMP: _Kind("speed_bump", None, None, 1, MapFeatureType.SPEED_BUMP, True),
    MapFeatureField.DRIVEWAY: _Kind("driveway", None, None, 1, MapFeatureType.DRIVEWAY, True),
}

#: The usual ObjectState encoding: every field present, in field order (59 bytes).
_STATE_LAYOUT = pw.FixedLayout(
    [
        ("x", ObjectStateField.CENTER_X, "double"),
        ("y", ObjectStateField.CENTER_Y, "double"),
        ("z", ObjectStateField.CENTER_Z, "double"),
        ("length", ObjectStateField.LENGTH, "float"),
        ("width", ObjectStateField.WIDTH, "float"),
        ("height", ObjectStateField.HEIGHT, "float"),
        ("heading", ObjectStateField.HEADING, "float"),
        ("vx", ObjectStateField.VELOCITY_X, "float"),
        ("vy", ObjectStateField.VELOCITY_Y, "float"),
        ("valid", ObjectStateField.VALID, "bool"),
    ]
)
#: Column of each ObjectState field in the ``[N, 10]`` float64 state table.
_STATE_COLUMNS = ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy", "valid")
_STATE_FIELD_COLUMN = {
    int(f): i for i, f in enumerate(ObjectStateField)
}

#: The usual MapPoint encoding: x, y, z all present (27 bytes).
_POINT_LAYOUT = pw.FixedLayout(
    [("x", MapPointField.X, "double"), ("y", MapPointField.Y, "double"), ("z", MapPointField.Z, "double")]
)

_NAME_RE = re.compile(r"\.tfrecords?(-[^/\\]*)?$")

_Loc = Dict[str, Optional[str]]


# ------------------------------------------------------------------ small helpers


@contextmanager
def _wire(loc: _Loc, field: str):
    """Turn a :class:`~apekit.data.protowire.WireError` into a located CorruptFileError."""
    try:
        yield
    except pw.WireError as err:
        raise CorruptFileError(f"malformed protobuf: {err}", field=field, **loc) from None


def _last(msg: pw.Message, number: int):
    """Last value of a singular field (protobuf semantics), or ``None``."""
    values = msg.get(number)
    return values[-1] if values else None


def _submessages(msg: pw.Message, number: int) -> List[memoryview]:
    values = msg.get(number, [])
    for v in values:
        if not isinstance(v, memoryview):
            raise pw.WireError(f"field {number} should be a message, got a varint")
    return values


def _int(msg: pw.Message, number: int, default: int) -> int:
    value = _last(msg, number)
    return default if value is None else pw.to_int64(value)


# ------------------------------------------------------------------ points


def _decode_points(points: Sequence[memoryview]) -> NDArrayFloat:
    """``[N, 3]`` float64 x, y, z of MapPoint messages (missing coordinates are 0)."""
    out = np.zeros((len(points), 3))
    if not points:
        return out
    records, matched, others = _POINT_LAYOUT.decode(points)
    if matched.size:
        out[matched, 0] = records["x"]
        out[matched, 1] = records["y"]
        out[matched, 2] = records["z"]
    for i in others:
        for number, _, value in pw.iter_fields(points[i]):
            if 1 <= number <= 3:
                out[i, number - 1] = pw.to_double(value)
    return out


# ------------------------------------------------------------------ tracks


def _decode_states(states: Sequence[memoryview]) -> np.ndarray:
    """``[N, 10]`` float64 table of ObjectState messages (columns :data:`_STATE_COLUMNS`)."""
    table = np.zeros((len(states), len(_STATE_COLUMNS)))
    records, matched, others = _STATE_LAYOUT.decode(states)
    if matched.size:
        for c, name in enumerate(_STATE_COLUMNS):
            table[matched, c] = records[name]
    for i in others:
        row = table[i]
        for number, wire, value in pw.iter_fields(states[i]):
            col = _STATE_FIELD_COLUMN.get(number)
            if col is None:
                continue
            if number <= ObjectStateField.CENTER_Z:
                row[col] = pw.to_double(value)
            elif number == ObjectStateField.VALID:
                row[col] = float(pw.to_bool(value))
            else:
                row[col] = pw.to_float(value)
    return table


def _decode_tracks(scenario: pw.Message, num_steps: int, loc: _Loc) -> Tracks:
    raw_tracks = _submessages(scenario, ScenarioField.TRACKS)
    ids: List[str] = []
    types = np.zeros(len(raw_tracks), np.int8)
    all_states: List[memoryview] = []
    for a, raw in enumerate(raw_tracks):
        with _wire(loc, f"tracks[{a}]"):
            track = pw.parse_message(raw)
            track_id = str(pw.to_int32(_last(track, TrackField.ID) or 0))
            otype = _int(track, TrackField.OBJECT_TYPE, 0)
            states = _submessages(track, TrackField.STATES)
        ids.append(track_id)
        types[a] = otype if 0 <= otype <= int(ObjectType.OTHER) else int(ObjectType.UNSET)
        if len(states) != num_steps:
            raise InvalidValueError(
                f"track {track_id} has {len(states)} states but the scenario has {num_steps} "
                "timestamps",
                field=f"tracks.{track_id}.states", **loc,
            )
        all_states.extend(states)
    with _wire(loc, "tracks.states"):
        table = _decode_states(all_states)
    table = table.reshape(len(raw_tracks), num_steps, len(_STATE_COLUMNS))
    valid = table[..., 9] > 0.5
    table[~valid] = 0.0
    return Tracks(
        track_id=tuple(ids),
        object_type=types,
        position_m=table[..., 0:3].copy(),
        heading_rad=table[..., 6].copy(),
        velocity_mps=table[..., 7:9].copy(),
        size_m=table[..., 3:6].copy(),
        valid=valid,
        category=np.full(len(raw_tracks), -1, np.int8),
    )


# ------------------------------------------------------------------ map features


def _feature_data(raw: memoryview) -> Tuple[int, Optional[int], Optional[memoryview], List[int]]:
    """``(feature id, oneof field number, payload, other field numbers)`` of a MapFeature."""
    feature_id = 0
    kind: Optional[int] = None
    payload: Optional[memoryview] = None
    unknown: List[int] = []
    for number, wire, value in pw.iter_fields(raw):
        if number == MapFeatureField.ID:
            feature_id = pw.to_int64(value)
        elif number in _KINDS:
            if not isinstance(value, memoryview) or wire != pw.LEN:
                raise pw.WireError(f"map feature field {number} should be a message")
            kind, payload = number, value  # oneof: the last one on the wire wins
        else:
            unknown.append(number)
    return feature_id, kind, payload, unknown


def _decode_map(scenario: pw.Message, loc: _Loc) -> MapFeatures:
    raw_features = _submessages(scenario, ScenarioField.MAP_FEATURES)
    ids: List[str] = []
    types = np.zeros(len(raw_features), np.int8)
    counts = np.zeros(len(raw_features), np.int64)
    all_points: List[memoryview] = []
    for m, raw in enumerate(raw_features):
        with _wire(loc, f"map_features[{m}]"):
            feature_id, number, payload, unknown = _feature_data(raw)
        fid = str(feature_id)
        ids.append(fid)
        if number is None:
            what = f"fields {unknown}" if unknown else "no feature data"
            raise UnknownMapFeatureError(
                f"map feature {fid} has no known kind ({what}; known: "
                f"{', '.join(k.name for k in _KINDS.values())})",
                field=f"map_features.{fid}", **loc,
            )
        kind = _KINDS[number]
        with _wire(loc, f"map_features.{fid}.{kind.name}"):
            sub = pw.parse_message(payload)
            points = _submessages(sub, kind.points_field)
            code = _int(sub, kind.type_field, 0) if kind.type_field is not None else None
        if kind.fixed_type is not None:
            types[m] = kind.fixed_type
        elif code in kind.types:
            types[m] = kind.types[code]
        else:
            raise UnknownMapFeatureError(
                f"map feature {fid}: unknown {kind.name} type {code}",
                field=f"map_features.{fid}.{kind.name}.type", **loc,
            )
        if number == MapFeatureField.STOP_SIGN:
            if not points:
                raise MissingFieldError(
                    f"stop sign {fid} has no position", field=f"map_features.{fid}.stop_sign.position",
                    **loc,
                )
            points = points[-1:]
        elif kind.closed and len(points) >= 3 and bytes(points[0]) != bytes(points[-1]):
            points = points + [points[0]]
        counts[m] = len(points)
        all_points.extend(points)
    with _wire(loc, "map_features.polyline"):
        pts = _decode_points(all_points)
    return MapFeatures(
        feature_id=tuple(ids),
        feature_type=types,
        points_m=pts,
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
    )


# ------------------------------------------------------------------ traffic signals


def _decode_signals(scenario: pw.Message, num_steps: int, loc: _Loc) -> DynamicMapStates:
    steps = _submessages(scenario, ScenarioField.DYNAMIC_MAP_STATES)
    if not steps:
        return DynamicMapStates.empty(num_steps)
    if len(steps) != num_steps:
        raise InvalidValueError(
            f"{len(steps)} dynamic map states for {num_steps} timestamps",
            field="dynamic_map_states", **loc,
        )
    step_idx: List[int] = []
    lanes: List[int] = []
    codes: List[int] = []
    stops: List[Optional[memoryview]] = []
    for t, raw in enumerate(steps):
        with _wire(loc, f"dynamic_map_states[{t}]"):
            for lane_state in _submessages(pw.parse_message(raw), DynamicMapStateField.LANE_STATES):
                msg = pw.parse_message(lane_state)
                step_idx.append(t)
                lanes.append(_int(msg, LaneStateField.LANE, 0))
                codes.append(_int(msg, LaneStateField.STATE, 0))
                stop = _last(msg, LaneStateField.STOP_POINT)
                if stop is not None and not isinstance(stop, memoryview):
                    raise pw.WireError("stop_point should be a message")
                stops.append(stop)
    if not lanes:
        return DynamicMapStates.empty(num_steps)
    code_arr = np.asarray(codes, np.int64)
    bad = (code_arr < 0) | (code_arr >= NUM_SIGNAL_STATES)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InvalidValueError(
            f"unknown traffic signal state {codes[i]} for lane {lanes[i]} at step {step_idx[i]}",
            field=f"dynamic_map_states[{step_idx[i]}].lane_states.state", **loc,
        )
    lane_arr = np.asarray(lanes, np.int64)
    uniq, first, inverse = np.unique(lane_arr, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # lanes in order of first appearance
    row_of = np.empty_like(order)
    row_of[order] = np.arange(order.size)
    rows = row_of[inverse]
    state = np.zeros((uniq.size, num_steps), np.int8)
    state[rows, np.asarray(step_idx)] = code_arr
    stop_m = np.zeros((uniq.size, 3))
    firsts = first[order]
    has_stop = [i for i in firsts if stops[i] is not None]
    if has_stop:
        with _wire(loc, "dynamic_map_states.lane_states.stop_point"):
            stop_m[[row_of[inverse[i]] for i in has_stop]] = _decode_points([stops[i] for i in has_stop])
    return DynamicMapStates(
        lane_id=tuple(str(int(v)) for v in uniq[order]), state=state, stop_point_m=stop_m
    )


# ------------------------------------------------------------------ scenario


def decode_scenario(data: bytes, *, file: str = "", index: int = 0) -> Scenario:
    """Decode one serialized ``waymo.open_dataset.Scenario`` into a validated :class:`Scenario`.

    Args:
        data: the record bytes.
        file: the file it came from (for error messages and ``Scenario.source``).
        index: the record's index in the file (errors name it ``#<index>``).
    """
    loc: _Loc = dict(file=file, record=f"#{index}")
    with _wire(loc, "scenario"):
        msg = pw.parse_message(data)
        sid_raw = _last(msg, ScenarioField.SCENARIO_ID)
        scenario_id = pw.to_string(sid_raw) if sid_raw is not None else ""
    if not scenario_id:
        raise MissingFieldError("scenario has no scenario_id", field="scenario_id", **loc)
    loc["record"] = f"#{index}/{scenario_id}"
    with _wire(loc, "scenario"):
        timestamps = pw.repeated_doubles(msg.get(ScenarioField.TIMESTAMPS_SECONDS, []))
        current = _int(msg, ScenarioField.CURRENT_TIME_INDEX, 0)
        sdc = _int(msg, ScenarioField.SDC_TRACK_INDEX, -1)
        to_predict = np.array(
            [
                _int(pw.parse_message(rp), RequiredPredictionField.TRACK_INDEX, 0)
                for rp in _submessages(msg, ScenarioField.TRACKS_TO_PREDICT)
            ],
            dtype=np.int64,
        )
    if timestamps.size == 0:
        raise MissingFieldError("scenario has no timestamps", field="timestamps_seconds", **loc)
    num_steps = int(timestamps.size)
    tracks = _decode_tracks(msg, num_steps, loc)
    if not -1 <= sdc < tracks.num_tracks:
        raise InvalidValueError(
            f"sdc_track_index {sdc} outside [0, {tracks.num_tracks})", field="sdc_track_index", **loc
        )
    scenario = Scenario(
        scenario_id=scenario_id,
        dataset_name=DATASET_NAME,
        timestamps_s=timestamps - timestamps[0],
        current_index=int(current),
        tracks=tracks,
        map_features=_decode_map(msg, loc),
        dynamic_map_states=_decode_signals(msg, num_steps, loc),
        tracks_to_predict=to_predict,
        sdc_index=int(sdc),
        source=file,
    )
    try:
        return scenario.validate()
    except DataError as err:
        raise type(err)(err.message, file=file, record=loc["record"], field=err.field) from None


def read_womd_file(path: PathLike, verify: bool = True) -> Iterator[Scenario]:
    """Yield one :class:`Scenario` per record of a WOMD TFRecord file."""
    name = str(path)
    for index, data in enumerate(iter_records(name, verify=verify)):
        yield decode_scenario(data, file=name, index=index)


def is_tfrecord_name(name: str) -> bool:
    """``x.tfrecord``, ``x.tfrecords`` or sharded ``x.tfrecord-00000-of-01000``."""
    return _NAME_RE.search(name) is not None


@register_source
class WOMDSource(ScenarioSource):
    """Raw Waymo Open Motion Dataset TFRecords: one file, or a directory of them (not
    recursive). Each file is one work item."""

    name = "womd"

    @classmethod
    def can_read(cls, path: str) -> bool:
        if str(path).startswith("synthetic:"):
            return False
        p = Path(path)
        if p.is_file():
            return is_tfrecord_name(p.name)
        if p.is_dir():
            return any(c.is_file() and is_tfrecord_name(c.name) for c in p.iterdir())
        return False

    @classmethod
    def list_items(cls, path: str) -> List[str]:
        p = Path(path)
        if p.is_dir():
            return sorted(str(c) for c in p.iterdir() if c.is_file() and is_tfrecord_name(c.name))
        return [str(p)]

    @classmethod
    def read_item(cls, item: str) -> Iterator[Scenario]:
        yield from read_womd_file(item)
