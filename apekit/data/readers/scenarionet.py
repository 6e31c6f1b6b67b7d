"""Reader for ScenarioNet scenario pickles (UniTraj's input format).

A ScenarioNet dataset is a directory of ``sd_*.pkl`` scenario files, either flat or one
sub-directory deep, usually with a ``dataset_summary.pkl`` (scenario file name → summary) and a
``dataset_mapping.pkl`` (scenario file name → sub-directory relative to the summary). Every
pickle, the two index files included, is read with :func:`apekit.data.safe_pickle.safe_load`.

Conversion to :class:`~apekit.data.schema.Scenario`:

* ``tracks``: id → ``type`` and ``state`` with ``position`` ``[T, 3]`` (``[T, 2]`` gets z = 0),
  ``heading`` ``[T]``, ``velocity`` ``[T, 2]``, ``valid`` ``[T]`` (bool or 0/1 floats) and
  ``length`` / ``width`` / ``height`` ``[T]`` or ``[T, 1]``. ``position``, ``valid``, ``heading``
  and ``velocity`` are required (ScenarioNet's own sanity check requires heading too, and a
  missing velocity would otherwise become a silent zero); a missing size is zero. Values at
  invalid steps are zeroed.
* ``map_features``: id → ``type`` and the geometry, taken from the first of ``polyline`` (numpy
  array or Python list, ``[P, 2 or 3]``), ``polygon`` (closed by repeating its first point) or
  ``position`` (a single point, as Waymo stop signs have). Features whose geometry has no point
  are left out: they carry nothing a model could encode.
* ``dynamic_map_states``: id → ``lane``, ``stop_point`` and ``state.object_state`` (``[T]``
  state names such as ``LANE_STATE_STOP``, ``None`` meaning unknown, or integer codes), mapped
  to Waymo's ``TrafficSignalLaneState`` codes (:data:`SIGNAL_STATE_CODES`).
* ``metadata``: ``scenario_id`` (else ``id``), ``dataset`` (lower-cased), ``ts`` (else
  ``arange(T) * sample_rate``; made relative to the first step), ``sdc_id``,
  ``tracks_to_predict`` (absent or empty → no targets; nothing is invented here),
  ``current_time_index`` (else 0) and ``map_center`` (else zeros).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional

import numpy as np

from apekit.data.safe_pickle import safe_load
from apekit.data.schema import (
    DynamicMapStates,
    MapFeatures,
    Scenario,
    Tracks,
    map_type_from_name,
    object_type_from_name,
)
from apekit.data.sources import ScenarioSource, register_source
from apekit.errors import InvalidValueError, MissingFieldError
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt, PathLike

SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"
_INDEX_FILES = (SUMMARY_FILE, MAPPING_FILE)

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

_Loc = Dict[str, Optional[str]]


# ----------------------------------------------------------------------------- small helpers


def _require(mapping: Mapping, key: str, path: str, loc: _Loc) -> Any:
    """``mapping[key]``; a missing key (or a ``None`` value) raises :class:`MissingFieldError`."""
    value = mapping.get(key)
    if value is None:
        raise MissingFieldError(f"required field {key!r} is missing", field=path, **loc)
    return value


def _require_dict(value: Any, path: str, loc: _Loc) -> Mapping:
    if not isinstance(value, Mapping):
        raise InvalidValueError(f"expected a dict, found {type(value).__name__}", field=path, **loc)
    return value


def _as_float(value: Any, path: str, loc: _Loc) -> NDArrayFloat:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InvalidValueError(f"cannot read as numbers ({err})", field=path, **loc) from None


def _per_step(value: Any, num_steps: int, path: str, loc: _Loc) -> NDArrayFloat:
    """A ``[T]`` or ``[T, 1]`` series as a ``[T]`` float64 array."""
    arr = _as_float(value, path, loc)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.shape != (num_steps,):
        raise InvalidValueError(f"shape {list(arr.shape)}, expected [{num_steps}]", field=path, **loc)
    return arr


def _per_step_vec(value: Any, num_steps: int, width: int, path: str, loc: _Loc) -> NDArrayFloat:
    """A ``[T, 2]`` or ``[T, 3]`` series as ``[T, width]`` (zero-padded or truncated)."""
    arr = _as_float(value, path, loc)
    if arr.ndim != 2 or arr.shape[0] != num_steps or arr.shape[1] not in (2, 3):
        raise InvalidValueError(
            f"shape {list(arr.shape)}, expected [{num_steps}, 2 or 3]", field=path, **loc
        )
    if arr.shape[1] < width:
        arr = np.concatenate([arr, np.zeros((num_steps, width - arr.shape[1]))], axis=1)
    return arr[:, :width]


def _point3(value: Any, path: str, loc: _Loc) -> NDArrayFloat:
    """A single ``[2]`` or ``[3]`` point (any leading singleton dims) as ``[3]``."""
    arr = _as_float(value, path, loc).reshape(-1)
    if arr.size not in (2, 3):
        raise InvalidValueError(f"expected a 2-D or 3-D point, found {arr.size} values", field=path, **loc)
    return np.concatenate([arr, np.zeros(3 - arr.size)])


# ----------------------------------------------------------------------------- tracks


def _read_tracks(raw_tracks: Mapping, num_steps: int, loc: _Loc) -> Tracks:
    """``tracks`` dict → :class:`Tracks` (one ``np.stack`` per field)."""
    ids: List[str] = []
    types: List[int] = []
    fields: Dict[str, List[NDArrayFloat]] = {
        k: [] for k in ("pos", "head", "vel", "valid", "l", "w", "h")
    }
    zeros = np.zeros(num_steps)
    for key, track in raw_tracks.items():
        tid = str(key)
        base = f"tracks.{tid}"
        track = _require_dict(track, base, loc)
        state = _require_dict(_require(track, "state", f"{base}.state", loc), f"{base}.state", loc)
        ids.append(tid)
        types.append(int(object_type_from_name(_require(track, "type", f"{base}.type", loc))))
        sp = f"{base}.state"
        req = {name: _require(state, name, f"{sp}.{name}", loc) for name in _REQUIRED_STATE}
        fields["pos"].append(_per_step_vec(req["position"], num_steps, 3, f"{sp}.position", loc))
        fields["vel"].append(_per_step_vec(req["velocity"], num_steps, 2, f"{sp}.velocity", loc))
        fields["head"].append(_per_step(req["heading"], num_steps, f"{sp}.heading", loc))
        valid = _per_step(req["valid"], num_steps, f"{sp}.valid", loc)
        if not np.isfinite(valid).all():
            raise InvalidValueError("non-finite valid flag", field=f"{sp}.valid", **loc)
        fields["valid"].append(valid)
        for short, name in (("l", "length"), ("w", "width"), ("h", "height")):
            value = state.get(name)
            fields[short].append(zeros if value is None else _per_step(value, num_steps, f"{sp}.{name}", loc))
    if len(set(ids)) != len(ids):
        raise InvalidValueError("two tracks have the same id once read as strings", field="tracks", **loc)

    n = len(ids)
    if n == 0:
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
    valid: NDArrayBool = np.stack(fields["valid"]) != 0  # [A, T]
    position = np.where(valid[..., None], np.stack(fields["pos"]), 0.0)  # [A, T, 3]
    velocity = np.where(valid[..., None], np.stack(fields["vel"]), 0.0)  # [A, T, 2]
    heading = np.where(valid, np.stack(fields["head"]), 0.0)  # [A, T]
    size = np.stack([np.stack(fields[k]) for k in ("l", "w", "h")], axis=-1)  # [A, T, 3]
    size = np.where(valid[..., None], size, 0.0)
    return Tracks(
        track_id=tuple(ids),
        object_type=np.asarray(types, dtype=np.int8),
        position_m=position,
        heading_rad=heading,
        velocity_mps=velocity,
        size_m=size,
        valid=valid,
        category=np.full(n, -1, dtype=np.int8),
    )


# ----------------------------------------------------------------------------- map


def _feature_geometry(feature: Mapping, base: str, loc: _Loc) -> NDArrayFloat:
    """``[P, 2 or 3]`` points of one map feature (see the module docstring for the key order)."""
    if feature.get("polyline") is not None:
        path, closed = f"{base}.polyline", False
        arr = _as_float(feature["polyline"], path, loc)
    elif feature.get("polygon") is not None:
        path, closed = f"{base}.polygon", True
        arr = _as_float(feature["polygon"], path, loc)
    elif feature.get("position") is not None:
        return _point3(feature["position"], f"{base}.position", loc)[None, :]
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


def _read_map(raw_features: Mapping, loc: _Loc) -> MapFeatures:
    """``map_features`` dict → :class:`MapFeatures`; point-less features are left out."""
    ids: List[str] = []
    codes: List[int] = []
    polylines: List[NDArrayFloat] = []
    for key, feature in raw_features.items():
        base = f"map_features.{key}"
        feature = _require_dict(feature, base, loc)
        name = _require(feature, "type", f"{base}.type", loc)
        code = map_type_from_name(name, field=f"{base}.type", **loc)
        points = _feature_geometry(feature, base, loc)
        if len(points) == 0:
            continue
        ids.append(str(key))
        codes.append(int(code))
        polylines.append(points)
    if not ids:
        return MapFeatures.empty()
    return MapFeatures.from_polylines(ids, codes, polylines)


# ----------------------------------------------------------------------------- signals


def _signal_codes(value: Any, num_steps: int, path: str, loc: _Loc) -> NDArrayInt:
    """``[T]`` signal states (names, ``None`` or integer codes) → ``[T]`` int8 codes."""
    arr = np.asarray(value, dtype=object) if isinstance(value, (list, tuple)) else np.asarray(value)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.shape != (num_steps,):
        raise InvalidValueError(f"shape {list(arr.shape)}, expected [{num_steps}]", field=path, **loc)
    if arr.dtype.kind in "iub":
        codes = arr.astype(np.int64)
    else:
        arr = arr.astype(object)
        arr[np.equal(arr, None)] = "LANE_STATE_UNKNOWN"
        names, inverse = np.unique(np.char.upper(arr.astype(str)), return_inverse=True)
        unknown = [n for n in names if n not in SIGNAL_STATE_CODES]
        if unknown:
            raise InvalidValueError(f"unknown traffic signal state {unknown[0]!r}", field=path, **loc)
        codes = np.asarray([SIGNAL_STATE_CODES[n] for n in names], dtype=np.int64)[inverse.reshape(-1)]
    if codes.size and (codes.min() < 0 or codes.max() >= _NUM_SIGNAL_CODES):
        raise InvalidValueError(f"signal state code outside [0, {_NUM_SIGNAL_CODES})", field=path, **loc)
    return codes.astype(np.int8)


def _read_signals(raw_states: Mapping, num_steps: int, loc: _Loc) -> DynamicMapStates:
    """``dynamic_map_states`` dict → :class:`DynamicMapStates`."""
    lanes: List[str] = []
    states: List[NDArrayInt] = []
    stops: List[NDArrayFloat] = []
    for key, entry in raw_states.items():
        base = f"dynamic_map_states.{key}"
        entry = _require_dict(entry, base, loc)
        state = _require_dict(_require(entry, "state", f"{base}.state", loc), f"{base}.state", loc)
        lane = entry.get("lane", key)
        if isinstance(lane, (list, tuple, np.ndarray)) and np.size(lane) == 1:
            lane = np.asarray(lane).reshape(-1)[0]
        lanes.append(str(lane))
        path = f"{base}.state.object_state"
        states.append(_signal_codes(_require(state, "object_state", path, loc), num_steps, path, loc))
        stop = _require(entry, "stop_point", f"{base}.stop_point", loc)
        stops.append(_point3(stop, f"{base}.stop_point", loc))
    if not lanes:
        return DynamicMapStates.empty(num_steps)
    return DynamicMapStates(lane_id=tuple(lanes), state=np.stack(states), stop_point_m=np.stack(stops))


# ----------------------------------------------------------------------------- metadata


def _targets(raw: Any, row_of: Mapping[str, int], loc: _Loc) -> NDArrayInt:
    """``tracks_to_predict`` (dict id → info, or a list of ids) → ``[n]`` int64 track rows."""
    if raw is None:
        return np.zeros(0, np.int64)
    if isinstance(raw, Mapping):
        ids = [
            str(info.get("track_id", key)) if isinstance(info, Mapping) else str(key)
            for key, info in raw.items()
        ]
    elif isinstance(raw, (list, tuple, np.ndarray)):
        ids = [str(x) for x in np.asarray(raw, dtype=object).reshape(-1)]
    else:
        raise InvalidValueError(
            f"expected a dict or list, found {type(raw).__name__}", field="metadata.tracks_to_predict", **loc
        )
    for tid in ids:
        if tid not in row_of:
            raise InvalidValueError(
                f"track {tid!r} is not in tracks", field=f"metadata.tracks_to_predict.{tid}", **loc
            )
    return np.asarray([row_of[t] for t in ids], dtype=np.int64)


def _timestamps(metadata: Mapping, num_steps: int, loc: _Loc) -> NDArrayFloat:
    """``[T]`` seconds since the first step."""
    if metadata.get("ts") is None:
        rate = float(_as_float(metadata.get("sample_rate", 0.1), "metadata.sample_rate", loc))
        return np.arange(num_steps, dtype=np.float64) * rate
    ts = _per_step(metadata["ts"], num_steps, "metadata.ts", loc)
    if not np.isfinite(ts).all():
        raise InvalidValueError("non-finite timestamp", field="metadata.ts", **loc)
    return ts - ts[0] if num_steps else ts


def _num_steps(raw: Mapping, metadata: Mapping, raw_tracks: Mapping, loc: _Loc) -> int:
    """``T``: the top-level ``length``, else the length of ``ts`` or of the first track."""
    length = raw.get("length")
    if length is None:
        if metadata.get("ts") is not None:
            length = len(metadata["ts"])
        elif raw_tracks:
            first = next(iter(raw_tracks.values()))
            length = len(first.get("state", {}).get("position", ())) if isinstance(first, Mapping) else 0
        else:
            length = 0
    try:
        length = int(length)
    except (TypeError, ValueError):
        raise InvalidValueError(f"length {length!r} is not an integer", field="length", **loc) from None
    if length < 0:
        raise InvalidValueError(f"negative length {length}", field="length", **loc)
    return length


# ----------------------------------------------------------------------------- entry points


def scenario_from_dict(raw: Any, *, source: str = "") -> Scenario:
    """Convert an unpickled ScenarioNet scenario dict to a validated :class:`Scenario`.

    Args:
        raw: the unpickled object.
        source: the file it came from (named in errors and stored as ``Scenario.source``).

    Raises:
        MissingFieldError, InvalidValueError, EmptyTrackError, UnknownMapFeatureError: naming
        ``source``, the scenario id and the field path (``tracks.<id>.state.position``, ...).
    """
    loc: _Loc = {"file": source, "record": None}
    if not isinstance(raw, Mapping):
        raise InvalidValueError(
            f"not a ScenarioNet scenario: the pickle holds a {type(raw).__name__}", **loc
        )
    loc["record"] = str(raw["id"]) if raw.get("id") is not None else (Path(source).stem or None)
    metadata = _require_dict(_require(raw, "metadata", "metadata", loc), "metadata", loc)
    scenario_id = next(
        (str(v) for v in (metadata.get("scenario_id"), metadata.get("id"), raw.get("id")) if v is not None),
        Path(source).stem,
    )
    loc["record"] = scenario_id
    raw_tracks = _require_dict(_require(raw, "tracks", "tracks", loc), "tracks", loc)
    raw_map = _require_dict(_require(raw, "map_features", "map_features", loc), "map_features", loc)
    raw_signals = _require_dict(raw.get("dynamic_map_states") or {}, "dynamic_map_states", loc)

    num_steps = _num_steps(raw, metadata, raw_tracks, loc)
    tracks = _read_tracks(raw_tracks, num_steps, loc)
    row_of = {tid: i for i, tid in enumerate(tracks.track_id)}

    sdc_index = -1
    if metadata.get("sdc_id") is not None:
        sdc_id = str(metadata["sdc_id"])
        if sdc_id not in row_of:
            raise InvalidValueError(f"sdc_id {sdc_id!r} is not in tracks", field="metadata.sdc_id", **loc)
        sdc_index = row_of[sdc_id]
    try:
        current_index = int(metadata.get("current_time_index") or 0)
    except (TypeError, ValueError):
        raise InvalidValueError(
            "current_time_index is not an integer", field="metadata.current_time_index", **loc
        ) from None
    center = metadata.get("map_center")
    map_center = np.zeros(3) if center is None else _point3(center, "metadata.map_center", loc)

    return Scenario(
        scenario_id=scenario_id,
        dataset_name=str(metadata.get("dataset") or "scenarionet").lower(),
        timestamps_s=_timestamps(metadata, num_steps, loc),
        current_index=current_index,
        tracks=tracks,
        map_features=_read_map(raw_map, loc),
        dynamic_map_states=_read_signals(raw_signals, num_steps, loc),
        tracks_to_predict=_targets(metadata.get("tracks_to_predict"), row_of, loc),
        sdc_index=sdc_index,
        map_center_m=map_center,
        source=source,
    ).validate()


def load_scenarionet_scenario(path: PathLike) -> Scenario:
    """Read one ScenarioNet scenario pickle (safely) into a validated :class:`Scenario`."""
    return scenario_from_dict(safe_load(path), source=str(path))


def _scenario_files(directory: Path) -> List[Path]:
    """``*.pkl`` files in ``directory`` and its direct sub-directories, index files excluded, sorted."""
    found = [*directory.glob("*.pkl"), *directory.glob("*/*.pkl")]
    return sorted(p for p in found if p.is_file() and p.name not in _INDEX_FILES)


def _summary_items(directory: Path) -> List[str]:
    """Scenario files named by ``dataset_summary.pkl``, placed by ``dataset_mapping.pkl``."""
    summary_path = directory / SUMMARY_FILE
    summary = safe_load(summary_path)
    if not isinstance(summary, Mapping):
        raise InvalidValueError(
            f"expected a dict, found {type(summary).__name__}", file=str(summary_path)
        )
    mapping: Mapping = {}
    mapping_path = directory / MAPPING_FILE
    if mapping_path.is_file():
        mapping = safe_load(mapping_path)
        if not isinstance(mapping, Mapping):
            raise InvalidValueError(
                f"expected a dict, found {type(mapping).__name__}", file=str(mapping_path)
            )
    return [str(directory / str(mapping.get(name) or "") / str(name)) for name in summary]


@register_source
class ScenarioNetSource(ScenarioSource):
    """ScenarioNet pickles: one ``.pkl`` file or a ScenarioNet dataset directory.

    Work items are scenario files: those ``dataset_summary.pkl`` lists (in its order) when the
    directory has one, else every ``*.pkl`` in the directory and its direct sub-directories,
    sorted by path.
    """

    name = "scenarionet"

    @classmethod
    def can_read(cls, path: str) -> bool:
        p = Path(path)
        if p.is_file():
            return p.suffix == ".pkl"
        if p.is_dir():
            return any((p / f).is_file() for f in _INDEX_FILES) or bool(_scenario_files(p))
        return False

    @classmethod
    def list_items(cls, path: str) -> List[str]:
        p = Path(path)
        if p.is_file() and p.name in _INDEX_FILES:
            p = p.parent
        if p.is_file():
            return [str(p)]
        if (p / SUMMARY_FILE).is_file():
            return _summary_items(p)
        return [str(f) for f in _scenario_files(p)]

    @classmethod
    def read_item(cls, item: str) -> Iterator[Scenario]:
        yield load_scenarionet_scenario(item)
