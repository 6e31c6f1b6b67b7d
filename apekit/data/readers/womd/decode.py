"""Parsed WOMD ``Scenario`` message → the schema's tracks, map features and signal states.

Tracks: ``id`` → string track id, ``object_type`` → :class:`~apekit.data.schema.ObjectType`
(a value outside 0-4 reads as ``UNSET``); one ``ObjectState`` per timestamp, decoded together
(the common 59-byte encoding through one numpy structured view, the rest field by field);
values at invalid steps are zeroed. Map: the ``feature_data`` oneof picks the kind
(:data:`~apekit.data.readers.womd.fields.KINDS`); a stop sign is its single ``position``;
crosswalk, speed bump and driveway polygons are closed. Signals: lanes in order of first
appearance, ``[L, T]`` codes (0 where a lane is not reported), each lane's first stop point.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from apekit.data.readers.womd import protowire as pw
from apekit.data.readers.womd.fields import (
    KINDS,
    NUM_SIGNAL_STATES,
    POINT_LAYOUT,
    STATE_COLUMNS,
    STATE_FIELD_COLUMN,
    STATE_LAYOUT,
    DynamicMapStateField,
    FeatureKind,
    LaneStateField,
    MapFeatureField,
    ObjectStateField,
    ScenarioField,
    TrackField,
)
from apekit.data.schema import DynamicMapStates, MapFeatures, ObjectType, Tracks
from apekit.errors import CorruptFileError, InvalidValueError, MissingFieldError, UnknownMapFeatureError
from apekit.typing import NDArrayFloat

Loc = Dict[str, Optional[str]]


# ------------------------------------------------------------------ small helpers


@contextmanager
def wire_errors(loc: Loc, field: str):
    """Turn a :class:`~.protowire.WireError` into a located CorruptFileError."""
    try:
        yield
    except pw.WireError as err:
        raise CorruptFileError(f"malformed protobuf: {err}", field=field, **loc) from None


def last(msg: pw.Message, number: int):
    """Last value of a singular field (protobuf semantics), or ``None``."""
    values = msg.get(number)
    return values[-1] if values else None


def submessages(msg: pw.Message, number: int) -> List[memoryview]:
    values = msg.get(number, [])
    for v in values:
        if not isinstance(v, memoryview):
            raise pw.WireError(f"field {number} should be a message, got a varint")
    return values


def int_field(msg: pw.Message, number: int, default: int) -> int:
    value = last(msg, number)
    return default if value is None else pw.to_int64(value)


# ------------------------------------------------------------------ points


def _decode_points(points: Sequence[memoryview]) -> NDArrayFloat:
    """``[N, 3]`` float64 x, y, z of MapPoint messages (missing coordinates are 0)."""
    out = np.zeros((len(points), 3))
    if not points:
        return out
    records, matched, others = POINT_LAYOUT.decode(points)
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
    """``[N, 10]`` float64 table of ObjectState messages (columns :data:`STATE_COLUMNS`)."""
    table = np.zeros((len(states), len(STATE_COLUMNS)))
    records, matched, others = STATE_LAYOUT.decode(states)
    if matched.size:
        for c, name in enumerate(STATE_COLUMNS):
            table[matched, c] = records[name]
    for i in others:
        row = table[i]
        for number, wire, value in pw.iter_fields(states[i]):
            col = STATE_FIELD_COLUMN.get(number)
            if col is None:
                continue
            if number <= ObjectStateField.CENTER_Z:
                row[col] = pw.to_double(value)
            elif number == ObjectStateField.VALID:
                row[col] = float(pw.to_bool(value))
            else:
                row[col] = pw.to_float(value)
    return table


def decode_tracks(scenario: pw.Message, num_steps: int, loc: Loc) -> Tracks:
    raw_tracks = submessages(scenario, ScenarioField.TRACKS)
    ids: List[str] = []
    types = np.zeros(len(raw_tracks), np.int8)
    all_states: List[memoryview] = []
    for a, raw in enumerate(raw_tracks):
        with wire_errors(loc, f"tracks[{a}]"):
            track = pw.parse_message(raw)
            track_id = str(pw.to_int32(last(track, TrackField.ID) or 0))
            otype = int_field(track, TrackField.OBJECT_TYPE, 0)
            states = submessages(track, TrackField.STATES)
        ids.append(track_id)
        types[a] = otype if 0 <= otype <= int(ObjectType.OTHER) else int(ObjectType.UNSET)
        if len(states) != num_steps:
            raise InvalidValueError(
                f"track {track_id} has {len(states)} states but the scenario has {num_steps} "
                "timestamps",
                field=f"tracks.{track_id}.states", **loc,
            )
        all_states.extend(states)
    with wire_errors(loc, "tracks.states"):
        table = _decode_states(all_states)
    table = table.reshape(len(raw_tracks), num_steps, len(STATE_COLUMNS))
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
        elif number in KINDS:
            if not isinstance(value, memoryview) or wire != pw.LEN:
                raise pw.WireError(f"map feature field {number} should be a message")
            kind, payload = number, value  # oneof: the last one on the wire wins
        else:
            unknown.append(number)
    return feature_id, kind, payload, unknown


def _feature_type(kind: FeatureKind, code: Optional[int], fid: str, loc: Loc) -> int:
    """The :class:`MapFeatureType` code of one feature of ``kind`` with type enum ``code``."""
    if kind.fixed_type is not None:
        return kind.fixed_type
    if code in kind.types:
        return kind.types[code]
    raise UnknownMapFeatureError(
        f"map feature {fid}: unknown {kind.name} type {code}",
        field=f"map_features.{fid}.{kind.name}.type", **loc,
    )


def decode_map(scenario: pw.Message, loc: Loc) -> MapFeatures:
    raw_features = submessages(scenario, ScenarioField.MAP_FEATURES)
    ids: List[str] = []
    types = np.zeros(len(raw_features), np.int8)
    counts = np.zeros(len(raw_features), np.int64)
    all_points: List[memoryview] = []
    for m, raw in enumerate(raw_features):
        with wire_errors(loc, f"map_features[{m}]"):
            feature_id, number, payload, unknown = _feature_data(raw)
        fid = str(feature_id)
        ids.append(fid)
        if number is None:
            what = f"fields {unknown}" if unknown else "no feature data"
            raise UnknownMapFeatureError(
                f"map feature {fid} has no known kind ({what}; known: "
                f"{', '.join(k.name for k in KINDS.values())})",
                field=f"map_features.{fid}", **loc,
            )
        kind = KINDS[number]
        with wire_errors(loc, f"map_features.{fid}.{kind.name}"):
            sub = pw.parse_message(payload)
            points = submessages(sub, kind.points_field)
            code = int_field(sub, kind.type_field, 0) if kind.type_field is not None else None
        types[m] = _feature_type(kind, code, fid, loc)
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
    with wire_errors(loc, "map_features.polyline"):
        pts = _decode_points(all_points)
    return MapFeatures(
        feature_id=tuple(ids),
        feature_type=types,
        points_m=pts,
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
    )


# ------------------------------------------------------------------ traffic signals


def _lane_states(steps: Sequence[memoryview], loc: Loc):
    """Every reported lane state: ``(step, lane id, state code, stop point message or None)`` lists."""
    step_idx: List[int] = []
    lanes: List[int] = []
    codes: List[int] = []
    stops: List[Optional[memoryview]] = []
    for t, raw in enumerate(steps):
        with wire_errors(loc, f"dynamic_map_states[{t}]"):
            for lane_state in submessages(pw.parse_message(raw), DynamicMapStateField.LANE_STATES):
                msg = pw.parse_message(lane_state)
                step_idx.append(t)
                lanes.append(int_field(msg, LaneStateField.LANE, 0))
                codes.append(int_field(msg, LaneStateField.STATE, 0))
                stop = last(msg, LaneStateField.STOP_POINT)
                if stop is not None and not isinstance(stop, memoryview):
                    raise pw.WireError("stop_point should be a message")
                stops.append(stop)
    return step_idx, lanes, codes, stops


def decode_signals(scenario: pw.Message, num_steps: int, loc: Loc) -> DynamicMapStates:
    steps = submessages(scenario, ScenarioField.DYNAMIC_MAP_STATES)
    if not steps:
        return DynamicMapStates.empty(num_steps)
    if len(steps) != num_steps:
        raise InvalidValueError(
            f"{len(steps)} dynamic map states for {num_steps} timestamps",
            field="dynamic_map_states", **loc,
        )
    step_idx, lanes, codes, stops = _lane_states(steps, loc)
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
    has_stop = [i for i in first[order] if stops[i] is not None]
    if has_stop:
        with wire_errors(loc, "dynamic_map_states.lane_states.stop_point"):
            stop_m[[row_of[inverse[i]] for i in has_stop]] = _decode_points([stops[i] for i in has_stop])
    return DynamicMapStates(
        lane_id=tuple(str(int(v)) for v in uniq[order]), state=state, stop_point_m=stop_m
    )
