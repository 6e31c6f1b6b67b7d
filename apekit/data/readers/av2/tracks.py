"""AV2 ``scenario_<id>.parquet`` → dense :class:`~apekit.data.schema.Tracks` and scenario metadata.

* Every valid step gets the nominal box of its AV2 ``object_type`` (:data:`NOMINAL_SIZE_M`);
  ``z`` is 0 (AV2 tracks are 2-D).
* ``timestamps_s`` spans ``start_timestamp`` .. ``end_timestamp`` in ``num_timestamps`` equal
  steps from 0; ``current_index`` is the largest observed ``timestep``.
* Tracks to predict: the focal track, then the other scored tracks (``object_category`` 2 or
  3) in track order; rows follow each ``track_id``'s first appearance in the file.
* A NaN or null state, a duplicate ``(track_id, timestep)`` row or a timestep outside
  ``[0, num_timestamps)`` raises :class:`~apekit.errors.InvalidValueError`; so do sizes past
  the documented bounds (:data:`MAX_NUM_TIMESTAMPS`, :data:`MAX_TRACK_STEPS`,
  :data:`apekit.data.bounds.MAX_DURATION_S`), checked before anything is allocated from them.

Details: ``docs/data.md`` (Argoverse 2).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Final, Mapping, Optional, Tuple

import numpy as np

from apekit.data.schema import ObjectType, Tracks
from apekit.data.bounds import MAX_DURATION_S
from apekit.errors import CorruptFileError, DataError, InvalidValueError, LimitExceededError, MissingFieldError

AV_TRACK_ID: Final = "AV"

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

#: Bounds on the sizes a parquet file declares, checked before the dense ``[A, T]`` arrays are
#: allocated (:class:`~apekit.errors.LimitExceededError`). AV2 motion-forecasting scenarios are
#: 11 s at 10 Hz (110 timestamps) with tens to a few hundred tracks: 10x margin on the length.
#: The time span is held to :data:`apekit.data.bounds.MAX_DURATION_S`.
MAX_NUM_TIMESTAMPS: Final = 1_100
#: At most this many track-steps (tracks x timestamps) in one scenario (~150 MB of dense arrays).
MAX_TRACK_STEPS: Final = 2_000_000

_STRING_COLUMNS: Final = ("track_id", "object_type", "scenario_id", "focal_track_id")
_INT_COLUMNS: Final = ("object_category", "timestep", "num_timestamps")
_FLOAT_COLUMNS: Final = (
    "position_x", "position_y", "heading", "velocity_x", "velocity_y",
    "start_timestamp", "end_timestamp",
)
#: Columns the reader reads (``city``, ``map_id`` and ``slice_id`` are not needed).
REQUIRED_COLUMNS: Final = ("observed",) + _STRING_COLUMNS + _INT_COLUMNS + _FLOAT_COLUMNS
_STATE_COLUMNS: Final = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")

_Loc = Mapping[str, Optional[str]]


def read_table(parquet: Path, scenario_id: str):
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
        raise CorruptFileError(f"cannot read parquet ({type(err).__name__}: {_one_line(err)})", **loc) from err
    # Decoding does not check that string columns are UTF-8; a bad byte would surface later as
    # an ArrowException from ``to_numpy``. Check every column fully while the field is known.
    for name in table.column_names:
        try:
            table.column(name).validate(full=True)
        except (pa.ArrowException, ValueError) as err:
            raise CorruptFileError(f"cannot read parquet ({type(err).__name__}: {_one_line(err)})", field=name,
                                   **loc) from err
    return table


def _one_line(err: BaseException) -> str:
    """pyarrow's messages span lines; DataError messages are one line."""
    return " ".join(str(err).split())


def _is_text(t) -> bool:
    import pyarrow as pa

    return pa.types.is_string(t) or pa.types.is_large_string(t)


def _column(table, name: str, kind: str, loc: _Loc) -> np.ndarray:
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


def _scalar(table, name: str, kind: str, loc: _Loc):
    """The one value a per-scenario column repeats on every row."""
    uniq = np.unique(_column(table, name, kind, loc))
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


@dataclass(frozen=True)
class _Rows:
    """The parquet rows (one entry per row) and the per-scenario values."""

    track_id: np.ndarray
    timestep: np.ndarray
    observed: np.ndarray
    object_type: np.ndarray
    category: np.ndarray
    state: Dict[str, np.ndarray]
    num_steps: int
    start_ns: float
    end_ns: float
    focal_id: str


def _read_rows(table, loc: _Loc) -> _Rows:
    """The columns the reader uses, type-checked, in the order their errors are reported."""
    track_id = _column(table, "track_id", "str", loc)
    timestep = _column(table, "timestep", "int", loc)
    observed = _column(table, "observed", "bool", loc)
    object_type = _column(table, "object_type", "str", loc)
    category = _column(table, "object_category", "int", loc)
    return _Rows(
        track_id=track_id, timestep=timestep, observed=observed, object_type=object_type,
        category=category,
        num_steps=int(_scalar(table, "num_timestamps", "int", loc)),
        start_ns=float(_scalar(table, "start_timestamp", "float", loc)),
        end_ns=float(_scalar(table, "end_timestamp", "float", loc)),
        focal_id=str(_scalar(table, "focal_track_id", "str", loc)),
        state={c: _column(table, c, "float", loc) for c in _STATE_COLUMNS},
    )


def _check_rows(rows: _Rows, loc: _Loc) -> None:
    """Finite states, timesteps inside the scenario, a time span, an observed row."""
    # NaN checks come before the scatter so the message can name track and step.
    for c in _STATE_COLUMNS:
        bad = ~np.isfinite(rows.state[c])
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            when = "observed" if rows.observed[row] else "unobserved"
            raise InvalidValueError(
                f"non-finite {c} for track {rows.track_id[row]!r} at timestep {int(rows.timestep[row])} ({when})",
                field=c, **loc,
            )
    num_steps = rows.num_steps
    if not 1 <= num_steps <= MAX_NUM_TIMESTAMPS:
        error = InvalidValueError if num_steps < 1 else LimitExceededError
        raise error(
            f"num_timestamps is {num_steps}, expected 1 to {MAX_NUM_TIMESTAMPS} (AV2 scenarios have 110)",
            field="num_timestamps", **loc,
        )
    out = (rows.timestep < 0) | (rows.timestep >= num_steps)
    if out.any():
        row = int(np.flatnonzero(out)[0])
        raise InvalidValueError(
            f"timestep {int(rows.timestep[row])} of track {rows.track_id[row]!r} outside [0, {num_steps})",
            field="timestep", **loc,
        )
    if num_steps > 1 and not rows.end_ns > rows.start_ns:
        raise InvalidValueError("end_timestamp is not after start_timestamp", field="end_timestamp", **loc)
    span_s = (rows.end_ns - rows.start_ns) * 1e-9
    if num_steps > 1 and not span_s <= MAX_DURATION_S:
        raise LimitExceededError(
            f"end_timestamp - start_timestamp is {span_s:.6g} s, more than {MAX_DURATION_S:g} s "
            "(AV2 scenarios last 11 s)",
            field="end_timestamp", **loc,
        )
    if not rows.observed.any():
        raise InvalidValueError("no row is observed", field="observed", **loc)


def _track_order(rows: _Rows, loc: _Loc) -> Tuple[Tuple[str, ...], np.ndarray, np.ndarray]:
    """``(track ids in order of first appearance, [rows] track row of each row, [A] first row)``."""
    uniq, first, inverse = np.unique(rows.track_id, return_index=True, return_inverse=True)
    if uniq.size * rows.num_steps > MAX_TRACK_STEPS:
        raise LimitExceededError(
            f"{uniq.size} tracks x {rows.num_steps} timestamps exceed {MAX_TRACK_STEPS} track-steps",
            field="track_id", **loc,
        )
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    row_of = rank[inverse.reshape(-1)]
    ids = tuple(uniq[order].tolist())
    num_steps = rows.num_steps
    counts = np.bincount(row_of * num_steps + rows.timestep, minlength=len(ids) * num_steps)
    if (counts > 1).any():
        cell = int(np.flatnonzero(counts > 1)[0])
        raise InvalidValueError(
            f"track {ids[cell // num_steps]!r} has two rows at timestep {cell % num_steps}",
            field="timestep", **loc,
        )
    return ids, row_of, first[order]


def _dense_tracks(rows: _Rows, ids: Tuple[str, ...], row_of: np.ndarray, first: np.ndarray, loc: _Loc):
    """``(tracks, [A] object_category)``: the rows scattered into ``[A, T]`` arrays, sizes the
    nominal box of each type."""
    type_names = _per_track(rows.object_type, row_of, first, "object_type", loc)
    unknown = ~np.isin(type_names, list(OBJECT_TYPE_MAP))
    if unknown.any():
        a = int(np.flatnonzero(unknown)[0])
        raise InvalidValueError(
            f"unknown AV2 object_type {type_names[a]!r} of track {ids[a]!r}", field="object_type", **loc
        )
    track_category = _per_track(rows.category, row_of, first, "object_category", loc)
    n_tracks, num_steps, step, st = len(ids), rows.num_steps, rows.timestep, rows.state
    valid = np.zeros((n_tracks, num_steps), dtype=bool)
    valid[row_of, step] = True
    position = np.zeros((n_tracks, num_steps, 3))
    position[row_of, step, 0] = st["position_x"]
    position[row_of, step, 1] = st["position_y"]
    heading = np.zeros((n_tracks, num_steps))
    heading[row_of, step] = st["heading"]
    velocity = np.zeros((n_tracks, num_steps, 2))
    velocity[row_of, step, 0] = st["velocity_x"]
    velocity[row_of, step, 1] = st["velocity_y"]
    kinds, kind_of = np.unique(type_names, return_inverse=True)  # a handful of type names
    box = np.array([NOMINAL_SIZE_M.get(str(k), DEFAULT_SIZE_M) for k in kinds]).reshape(-1, 3)[kind_of]
    type_code = np.array([int(OBJECT_TYPE_MAP[str(k)]) for k in kinds], dtype=np.int8)[kind_of]
    tracks = Tracks(
        track_id=ids,
        object_type=type_code.reshape(n_tracks),
        position_m=position,
        heading_rad=heading,
        velocity_mps=velocity,
        size_m=np.where(valid[..., None], box[:, None, :], 0.0),
        valid=valid,
        category=track_category.astype(np.int8),
    )
    return tracks, track_category


def build_tracks(table, parquet: Path, scenario_id: str):
    """Dense tracks and per-scenario metadata from the parquet table.

    Returns:
        ``(tracks, timestamps_s [T], current_index, tracks_to_predict [n], sdc_index, scenario_id)``.
    """
    loc: Dict[str, Optional[str]] = dict(file=str(parquet), record=scenario_id)
    if table.num_rows == 0:
        raise InvalidValueError("parquet has no rows", field="track_id", **loc)
    sid = str(_scalar(table, "scenario_id", "str", loc))
    loc["record"] = sid
    rows = _read_rows(table, loc)
    _check_rows(rows, loc)
    ids, row_of, first = _track_order(rows, loc)
    tracks, track_category = _dense_tracks(rows, ids, row_of, first, loc)
    if rows.focal_id not in ids:
        raise InvalidValueError(f"focal track {rows.focal_id!r} has no rows", field="focal_track_id", **loc)
    focal_row = ids.index(rows.focal_id)
    scored = np.flatnonzero(track_category >= 2)
    to_predict = np.concatenate([[focal_row], scored[scored != focal_row]]).astype(np.int64)
    num_steps = rows.num_steps
    duration_s = (rows.end_ns - rows.start_ns) * 1e-9 if num_steps > 1 else 0.0
    timestamps_s = np.linspace(0.0, duration_s, num_steps)
    current_index = int(rows.timestep[rows.observed].max())
    sdc_index = ids.index(AV_TRACK_ID) if AV_TRACK_ID in ids else -1
    return tracks, timestamps_s, current_index, to_predict, sdc_index, sid
