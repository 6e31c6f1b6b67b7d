"""Unpickled ScenarioNet scenario dict → validated :class:`~apekit.data.schema.Scenario`.

``tracks``, ``map_features``, ``dynamic_map_states`` and ``metadata`` are converted one by one
(the keys each needs, and what is required or defaulted: ``docs/data.md``, ScenarioNet). Values
at invalid track steps are zeroed; map features without a point are left out; signal state
names map to Waymo's ``TrafficSignalLaneState`` codes (:data:`SIGNAL_STATE_CODES`); nothing is
invented (an absent ``tracks_to_predict`` gives no targets).

:func:`scenario_from_dict` is the reader's one error-mapping boundary: anything untyped numpy
or Python raises on a malformed value (:data:`~apekit.data.bounds.UNTYPED_DATA_ERRORS`) becomes
an :class:`~apekit.errors.InvalidValueError` naming the file, the scenario and the last field
entered; physical ranges are checked by :meth:`~apekit.data.schema.Scenario.validate`
(:mod:`apekit.data.bounds`).
"""

from __future__ import annotations

from pathlib import Path
from collections.abc import Mapping
from typing import Any, Dict, List, Optional

import numpy as np

from apekit.data.bounds import MAX_DURATION_S, MIN_STEP_S, UNTYPED_DATA_ERRORS, ValueBudget, untyped_to_data_error
from apekit.data.readers.scenarionet.fields import (
    Loc,
    as_array,
    as_float,
    as_int,
    as_name,
    as_scalar,
    checked_steps,
    describe,
    entries,
    per_step,
    per_step_vec,
    point3,
    require,
    require_dict,
    required_dict,
    zeros,
)
from apekit.data.schema import (
    DynamicMapStates,
    MapFeatures,
    Scenario,
    Tracks,
    map_type_from_name,
    object_type_from_name,
)
from apekit.errors import DataError, InvalidValueError, MissingFieldError
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt

#: Signal state names → Waymo ``TrafficSignalLaneState`` codes. MetaDrive's simplified
#: ``TRAFFIC_LIGHT_*`` names map to the plain (non-arrow) stop / caution / go codes.
SIGNAL_STATE_CODES: Dict[str, int] = {
    "LANE_STATE_UNKNOWN": 0,
    "LANE_STATE_ARROW_STOP": 1,
    "LANE_STATE_ARROW_CAUTION": 2,
    "LANE_STATE_ARROW_GO": 3,
    "LANE_STATE_STOP": 4,
    "LANE_STATE_CAUTION": 5,
    "LANE_STATE_GO": 6,
    "LANE_STATE_FLASHING_STOP": 7,
    "LANE_STATE_FLASHING_CAUTION": 8,
    "TRAFFIC_LIGHT_UNKNOWN": 0,
    "TRAFFIC_LIGHT_RED": 4,
    "TRAFFIC_LIGHT_YELLOW": 5,
    "TRAFFIC_LIGHT_GREEN": 6,
}
_NUM_SIGNAL_CODES = 9
#: Track state keys that must be present (ScenarioNet's own check requires heading too).
_REQUIRED_STATE = ("position", "velocity", "heading", "valid")


# ----------------------------------------------------------------------------- tracks


def _track_series(state: Mapping, sp: str, num_steps: int, loc: Loc) -> Dict[str, NDArrayFloat]:
    """One track's series ``pos [T, 3]``, ``vel [T, 2]``, ``head``, ``valid``, ``l``, ``w``, ``h [T]``."""
    req = {name: require(state, name, f"{sp}.{name}", loc) for name in _REQUIRED_STATE}
    out = {
        "pos": per_step_vec(req["position"], num_steps, 3, f"{sp}.position", loc),
        "vel": per_step_vec(req["velocity"], num_steps, 2, f"{sp}.velocity", loc),
        "head": per_step(req["heading"], num_steps, f"{sp}.heading", loc),
        "valid": per_step(req["valid"], num_steps, f"{sp}.valid", loc),
    }
    if not np.isfinite(out["valid"]).all():
        raise InvalidValueError("non-finite valid flag", field=f"{sp}.valid", **loc)
    for short, name in (("l", "length"), ("w", "width"), ("h", "height")):
        value = state.get(name)
        path = f"{sp}.{name}"
        out[short] = zeros((num_steps,), path, loc) if value is None else per_step(value, num_steps, path, loc)
    return out


def _no_tracks(num_steps: int) -> Tracks:
    t = num_steps
    return Tracks(
        track_id=(),
        object_type=np.zeros(0, np.int8),
        position_m=np.zeros((0, t, 3)),
        heading_rad=np.zeros((0, t)),
        velocity_mps=np.zeros((0, t, 2)),
        size_m=np.zeros((0, t, 3)),
        valid=np.zeros((0, t), bool),
        category=np.zeros(0, np.int8),
    )


def _read_tracks(raw_tracks: Mapping, num_steps: int, loc: Loc) -> Tracks:
    """``tracks`` dict → :class:`Tracks` (one ``np.stack`` per field)."""
    ids: List[str] = []
    types: List[int] = []
    series: List[Dict[str, NDArrayFloat]] = []
    for key, base, track in entries(raw_tracks, "tracks", loc):
        state = required_dict(track, "state", f"{base}.state", loc)
        ids.append(key)
        kind = as_name(require(track, "type", f"{base}.type", loc), f"{base}.type", loc)
        types.append(int(object_type_from_name(kind)))
        series.append(_track_series(state, f"{base}.state", num_steps, loc))
    if len(set(ids)) != len(ids):
        raise InvalidValueError("two tracks have the same id once read as strings", field="tracks", **loc)
    if not ids:
        return _no_tracks(num_steps)
    stacked = {k: np.stack([s[k] for s in series]) for k in series[0]}
    valid: NDArrayBool = stacked["valid"] != 0  # [A, T]
    size = np.stack([stacked[k] for k in ("l", "w", "h")], axis=-1)  # [A, T, 3]
    return Tracks(
        track_id=tuple(ids),
        object_type=np.asarray(types, dtype=np.int8),
        position_m=np.where(valid[..., None], stacked["pos"], 0.0),
        heading_rad=np.where(valid, stacked["head"], 0.0),
        velocity_mps=np.where(valid[..., None], stacked["vel"], 0.0),
        size_m=np.where(valid[..., None], size, 0.0),
        valid=valid,
        category=np.full(len(ids), -1, dtype=np.int8),
    )


# ----------------------------------------------------------------------------- map


def _feature_geometry(feature: Mapping, base: str, loc: Loc) -> NDArrayFloat:
    """``[P, 2 or 3]`` points of one map feature: ``polyline``, else ``polygon`` (closed), else
    ``position`` (a single point)."""
    if feature.get("polyline") is not None:
        path, closed = f"{base}.polyline", False
        arr = as_float(feature["polyline"], path, loc)
    elif feature.get("polygon") is not None:
        path, closed = f"{base}.polygon", True
        arr = as_float(feature["polygon"], path, loc)
    elif feature.get("position") is not None:
        return point3(feature["position"], f"{base}.position", loc)[None, :]
    else:
        raise MissingFieldError(
            "map feature has no polyline, polygon or position", field=f"{base}.polyline", **loc
        )
    if arr.size == 0:
        return np.zeros((0, 3))
    if arr.ndim == 1 and arr.size in (2, 3):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise InvalidValueError(f"shape {list(arr.shape)}, expected [P, 2 or 3]", field=path, **loc)
    if closed and len(arr) > 1 and not np.array_equal(arr[0], arr[-1]):
        arr = np.concatenate([arr, arr[:1]], axis=0)
    return arr


def _read_map(raw_features: Mapping, loc: Loc) -> MapFeatures:
    """``map_features`` dict → :class:`MapFeatures`; point-less features are left out."""
    ids: List[str] = []
    codes: List[int] = []
    polylines: List[NDArrayFloat] = []
    for key, base, feature in entries(raw_features, "map_features", loc):
        name = as_name(require(feature, "type", f"{base}.type", loc), f"{base}.type", loc)
        code = map_type_from_name(name, field=f"{base}.type", **loc)
        points = _feature_geometry(feature, base, loc)
        if len(points) == 0:
            continue
        ids.append(key)
        codes.append(int(code))
        polylines.append(points)
    if not ids:
        return MapFeatures.empty()
    return MapFeatures.from_polylines(ids, codes, polylines)


# ----------------------------------------------------------------------------- signals


def _signal_codes(value: Any, num_steps: int, path: str, loc: Loc) -> NDArrayInt:
    """``[T]`` signal states (names, ``None`` or integer codes) → ``[T]`` int8 codes."""
    arr = as_array(value, path, loc, object if isinstance(value, (list, tuple)) else None)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.shape != (num_steps,):
        raise InvalidValueError(f"shape {list(arr.shape)}, expected [{num_steps}]", field=path, **loc)
    if arr.dtype.kind in "iub":
        codes = arr.astype(np.int64)
    elif arr.dtype.kind == "f":
        if not (np.isfinite(arr).all() and (arr == np.round(arr)).all()):
            raise InvalidValueError("signal state codes are not integers", field=path, **loc)
        codes = arr.clip(-1, _NUM_SIGNAL_CODES).astype(np.int64)
    else:
        if arr.dtype.kind == "O":
            kinds = set(map(type, arr.tolist()))
            if not kinds <= {str, type(None), np.str_}:
                odd = next(k for k in kinds if k not in (str, type(None), np.str_))
                raise InvalidValueError(f"signal state is a {odd.__name__}, not a name", field=path, **loc)
        elif arr.dtype.kind not in "US":
            raise InvalidValueError(f"signal states of dtype {arr.dtype}", field=path, **loc)
        arr = arr.astype(object)
        arr[np.equal(arr, None)] = "LANE_STATE_UNKNOWN"
        names, inverse = np.unique(np.char.upper(arr.astype(str)), return_inverse=True)
        unknown = [n for n in names if n not in SIGNAL_STATE_CODES]
        if unknown:
            raise InvalidValueError(f"unknown traffic signal state {describe(str(unknown[0]))}", field=path, **loc)
        codes = np.asarray([SIGNAL_STATE_CODES[n] for n in names], dtype=np.int64)[inverse.reshape(-1)]
    if codes.size and (codes.min() < 0 or codes.max() >= _NUM_SIGNAL_CODES):
        raise InvalidValueError(f"signal state code outside [0, {_NUM_SIGNAL_CODES})", field=path, **loc)
    return codes.astype(np.int8)


def _read_signals(raw_states: Mapping, num_steps: int, loc: Loc) -> DynamicMapStates:
    """``dynamic_map_states`` dict → :class:`DynamicMapStates`."""
    lanes: List[str] = []
    states: List[NDArrayInt] = []
    stops: List[NDArrayFloat] = []
    for key, base, entry in entries(raw_states, "dynamic_map_states", loc):
        state = required_dict(entry, "state", f"{base}.state", loc)
        lane = entry.get("lane", key)
        if isinstance(lane, (list, tuple)) and len(lane) == 1:
            lane = lane[0]
        lanes.append(as_name(lane, f"{base}.lane", loc))
        path = f"{base}.state.object_state"
        states.append(_signal_codes(require(state, "object_state", path, loc), num_steps, path, loc))
        stop = require(entry, "stop_point", f"{base}.stop_point", loc)
        stops.append(point3(stop, f"{base}.stop_point", loc))
    if not lanes:
        return DynamicMapStates.empty(num_steps)
    return DynamicMapStates(lane_id=tuple(lanes), state=np.stack(states), stop_point_m=np.stack(stops))


# ----------------------------------------------------------------------------- metadata


def _targets(raw: Any, row_of: Mapping[str, int], loc: Loc) -> NDArrayInt:
    """``tracks_to_predict`` (dict id → info, or a list of ids) → ``[n]`` int64 track rows."""
    if raw is None:
        return np.zeros(0, np.int64)
    path = "metadata.tracks_to_predict"
    if isinstance(raw, Mapping):
        ids = [
            as_name(info.get("track_id", key) if isinstance(info, Mapping) else key, f"{path}.<id>", loc)
            for key, info in raw.items()
        ]
    elif isinstance(raw, (list, tuple, np.ndarray)):
        ids = [as_name(x, f"{path}.<id>", loc) for x in as_array(raw, path, loc, object).reshape(-1)]
    else:
        raise InvalidValueError(f"expected a dict or list, found {describe(raw)}", field=path, **loc)
    for tid in ids:
        if tid not in row_of:
            raise InvalidValueError(
                f"track {tid!r} is not in tracks", field=f"metadata.tracks_to_predict.{tid}", **loc
            )
    return np.asarray([row_of[t] for t in ids], dtype=np.int64)


def _timestamps(metadata: Mapping, num_steps: int, loc: Loc) -> NDArrayFloat:
    """``[T]`` seconds since the first step."""
    if metadata.get("ts") is None:
        rate = metadata.get("sample_rate")
        rate = 0.1 if rate is None else as_scalar(rate, "metadata.sample_rate", loc)
        if not MIN_STEP_S <= rate <= MAX_DURATION_S:  # NaN fails too
            raise InvalidValueError(
                f"sample_rate {describe(rate)} s outside [{MIN_STEP_S:g}, {MAX_DURATION_S:g}] "
                "(apekit.data.bounds)", field="metadata.sample_rate", **loc,
            )
        zeros((num_steps,), "metadata.ts", loc)  # charge the time axis to the budget
        return np.arange(num_steps, dtype=np.float64) * rate
    ts = per_step(metadata["ts"], num_steps, "metadata.ts", loc)
    if not np.isfinite(ts).all():
        raise InvalidValueError("non-finite timestamp", field="metadata.ts", **loc)
    return ts - ts[0] if num_steps else ts


def _num_steps(raw: Mapping, metadata: Mapping, raw_tracks: Mapping, loc: Loc) -> int:
    """``T``: the top-level ``length``, else the length of ``ts`` or of the first track."""
    length, path = raw.get("length"), "length"
    if length is None:
        series = None
        if metadata.get("ts") is not None:
            series, path = metadata["ts"], "metadata.ts"
        elif raw_tracks:
            first = next(iter(raw_tracks.values()))
            state = first.get("state") if isinstance(first, Mapping) else None
            series, path = (state.get("position") if isinstance(state, Mapping) else None), "tracks"
        if series is None:
            return 0
        if not isinstance(series, (list, tuple, np.ndarray)) or np.ndim(series) == 0:
            raise InvalidValueError(f"expected a series, found {describe(series)}", field=path, **loc)
        length = len(series)
    return checked_steps(as_int(length, path, loc), path, loc)


def _sdc_index(metadata: Mapping, row_of: Mapping[str, int], loc: Loc) -> int:
    """Row of ``metadata.sdc_id``, ``-1`` when absent."""
    if metadata.get("sdc_id") is None:
        return -1
    sdc_id = as_name(metadata["sdc_id"], "metadata.sdc_id", loc)
    if sdc_id not in row_of:
        raise InvalidValueError(f"sdc_id {sdc_id!r} is not in tracks", field="metadata.sdc_id", **loc)
    return row_of[sdc_id]


def _current_index(metadata: Mapping, loc: Loc) -> int:
    value = metadata.get("current_time_index")
    return 0 if value is None else as_int(value, "metadata.current_time_index", loc)


# ----------------------------------------------------------------------------- scenario


def scenario_from_dict(raw: Any, *, source: str = "", budget: Optional[ValueBudget] = None) -> Scenario:
    """Convert an unpickled ScenarioNet scenario dict to a validated :class:`Scenario`.

    Args:
        raw: the unpickled object.
        source: the file it came from (named in errors and stored as ``Scenario.source``).
        budget: values the conversion may materialise (:meth:`ValueBudget.for_file` of the
            file's size; default :data:`~apekit.data.bounds.DEFAULT_VALUE_BUDGET`).

    Raises:
        MissingFieldError, InvalidValueError, EmptyTrackError, UnknownMapFeatureError,
        LimitExceededError: naming ``source``, the scenario id and the field path
        (``tracks.<id>.state.position``, ...). Nothing else escapes.
    """
    loc = Loc(source, budget=budget)
    try:
        with np.errstate(all="ignore"):  # non-finite values are refused explicitly
            return _scenario(raw, source, loc)
    except DataError:
        raise
    except UNTYPED_DATA_ERRORS as err:
        raise untyped_to_data_error(err, "malformed scenario value", field=loc.field, **loc) from err


def _scenario(raw: Any, source: str, loc: Loc) -> Scenario:
    if not isinstance(raw, Mapping):
        raise InvalidValueError(f"not a ScenarioNet scenario: the pickle holds {describe(raw)}", **loc)
    raw_id = raw.get("id")
    loc["record"] = as_name(raw_id, "id", loc) if raw_id is not None else (Path(source).stem or None)
    metadata = required_dict(raw, "metadata", "metadata", loc)
    scenario_id = next(
        (as_name(v, path, loc) for v, path in (
            (metadata.get("scenario_id"), "metadata.scenario_id"), (metadata.get("id"), "metadata.id"),
            (raw_id, "id")) if v is not None),
        Path(source).stem,
    )
    loc["record"] = scenario_id
    raw_tracks = required_dict(raw, "tracks", "tracks", loc)
    raw_map = required_dict(raw, "map_features", "map_features", loc)
    raw_signals = raw.get("dynamic_map_states")
    raw_signals = {} if raw_signals is None else require_dict(raw_signals, "dynamic_map_states", loc)

    num_steps = _num_steps(raw, metadata, raw_tracks, loc)
    tracks = _read_tracks(raw_tracks, num_steps, loc)
    row_of = {tid: i for i, tid in enumerate(tracks.track_id)}
    sdc_index = _sdc_index(metadata, row_of, loc)
    current_index = _current_index(metadata, loc)
    center = metadata.get("map_center")
    map_center = np.zeros(3) if center is None else point3(center, "metadata.map_center", loc)
    dataset = metadata.get("dataset")
    dataset = as_name(dataset, "metadata.dataset", loc) if dataset is not None else ""
    timestamps = _timestamps(metadata, num_steps, loc)
    map_features = _read_map(raw_map, loc)
    signals = _read_signals(raw_signals, num_steps, loc)
    targets = _targets(metadata.get("tracks_to_predict"), row_of, loc)
    loc.field = None
    return Scenario(
        scenario_id=scenario_id,
        dataset_name=(dataset or "scenarionet").lower(),
        timestamps_s=timestamps,
        current_index=current_index,
        tracks=tracks,
        map_features=map_features,
        dynamic_map_states=signals,
        tracks_to_predict=targets,
        sdc_index=sdc_index,
        map_center_m=map_center,
        source=source,
    ).validate()
