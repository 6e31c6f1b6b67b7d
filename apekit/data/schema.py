"""The canonical scenario schema every reader produces and the sample builder consumes.

Small frozen dataclasses over columnar numpy arrays: no per-time-step or per-point objects.
Units are in the field names: metres (``_m``), seconds (``_s``), radians (``_rad``), metres per
second (``_mps``). Positions are in the dataset's world frame.

Shapes use ``A`` tracks, ``T`` time steps, ``M`` map features, ``P`` map points in all,
``L`` dynamic lanes (traffic-light controlled).

:meth:`Scenario.validate` is where every reader's output is checked at ingest: shapes, finite
values and the physical bounds of :mod:`apekit.data.bounds` (positions, speeds, sizes, headings
at valid steps, map points, map centre, strictly increasing timestamps within the longest
scenario duration), so nothing that passes becomes ``inf`` at the builder's float32 cast.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Dict, Optional, Tuple

import numpy as np

from apekit.data import bounds
from apekit.errors import EmptyTrackError, InvalidValueError, LimitExceededError, UnknownMapFeatureError
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


class ObjectType(IntEnum):
    """Object classes. Codes 1-3 are UniTraj's ``center_objects_type`` codes."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4  # static objects, traffic cones, animals, ...


class MapFeatureType(IntEnum):
    """Map polyline types, numbered as UniTraj's ``polyline_type`` (``datasets/types.py``).

    UniTraj leaves codes 4, 5 and 14 unused; apekit gives them to feature kinds real files
    carry but UniTraj has no code for (driveways, unknown road lines, unknown road edges), so
    that no feature is silently dropped. The one-hot in ``map_polylines`` has 20 columns.
    """

    LANE_UNDEFINED = 0
    LANE_FREEWAY = 1
    LANE_SURFACE_STREET = 2
    LANE_BIKE_LANE = 3
    DRIVEWAY = 4
    ROAD_LINE_UNKNOWN = 5
    ROAD_LINE_BROKEN_SINGLE_WHITE = 6
    ROAD_LINE_SOLID_SINGLE_WHITE = 7
    ROAD_LINE_SOLID_DOUBLE_WHITE = 8
    ROAD_LINE_BROKEN_SINGLE_YELLOW = 9
    ROAD_LINE_BROKEN_DOUBLE_YELLOW = 10
    ROAD_LINE_SOLID_SINGLE_YELLOW = 11
    ROAD_LINE_SOLID_DOUBLE_YELLOW = 12
    ROAD_LINE_PASSING_DOUBLE_YELLOW = 13
    ROAD_EDGE_UNKNOWN = 14
    ROAD_EDGE_BOUNDARY = 15
    ROAD_EDGE_MEDIAN = 16
    STOP_SIGN = 17
    CROSSWALK = 18
    SPEED_BUMP = 19

    @property
    def is_lane(self) -> bool:
        return self.value <= 3


NUM_MAP_FEATURE_TYPES = 20

#: ScenarioNet / MetaDrive type names (and a few aliases) → MapFeatureType.
MAP_TYPE_BY_NAME: Dict[str, MapFeatureType] = {
    "LANE_UNKNOWN": MapFeatureType.LANE_UNDEFINED,
    "LANE_UNDEFINED": MapFeatureType.LANE_UNDEFINED,
    "LANE_FREEWAY": MapFeatureType.LANE_FREEWAY,
    "LANE_SURFACE_STREET": MapFeatureType.LANE_SURFACE_STREET,
    "LANE_SURFACE_UNSTRUCTURE": MapFeatureType.LANE_SURFACE_STREET,
    "LANE_BIKE_LANE": MapFeatureType.LANE_BIKE_LANE,
    "DRIVEWAY": MapFeatureType.DRIVEWAY,
    "ROAD_LINE_UNKNOWN": MapFeatureType.ROAD_LINE_UNKNOWN,
    "UNKNOWN_LINE": MapFeatureType.ROAD_LINE_UNKNOWN,  # MetaDrive's name
    "ROAD_LINE_BROKEN_SINGLE_WHITE": MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE,
    "ROAD_LINE_SOLID_SINGLE_WHITE": MapFeatureType.ROAD_LINE_SOLID_SINGLE_WHITE,
    "ROAD_LINE_SOLID_DOUBLE_WHITE": MapFeatureType.ROAD_LINE_SOLID_DOUBLE_WHITE,
    "ROAD_LINE_BROKEN_SINGLE_YELLOW": MapFeatureType.ROAD_LINE_BROKEN_SINGLE_YELLOW,
    "ROAD_LINE_BROKEN_DOUBLE_YELLOW": MapFeatureType.ROAD_LINE_BROKEN_DOUBLE_YELLOW,
    "ROAD_LINE_SOLID_SINGLE_YELLOW": MapFeatureType.ROAD_LINE_SOLID_SINGLE_YELLOW,
    "ROAD_LINE_SOLID_DOUBLE_YELLOW": MapFeatureType.ROAD_LINE_SOLID_DOUBLE_YELLOW,
    "ROAD_LINE_PASSING_DOUBLE_YELLOW": MapFeatureType.ROAD_LINE_PASSING_DOUBLE_YELLOW,
    "ROAD_EDGE_UNKNOWN": MapFeatureType.ROAD_EDGE_UNKNOWN,
    "UNKNOWN": MapFeatureType.ROAD_EDGE_UNKNOWN,  # MetaDrive's unknown boundary
    "ROAD_EDGE_BOUNDARY": MapFeatureType.ROAD_EDGE_BOUNDARY,
    "ROAD_EDGE_MEDIAN": MapFeatureType.ROAD_EDGE_MEDIAN,
    "ROAD_EDGE_SIDEWALK": MapFeatureType.ROAD_EDGE_BOUNDARY,
    "STOP_SIGN": MapFeatureType.STOP_SIGN,
    "CROSSWALK": MapFeatureType.CROSSWALK,
    "SPEED_BUMP": MapFeatureType.SPEED_BUMP,
}

OBJECT_TYPE_BY_NAME: Dict[str, ObjectType] = {
    "VEHICLE": ObjectType.VEHICLE,
    "PEDESTRIAN": ObjectType.PEDESTRIAN,
    "CYCLIST": ObjectType.CYCLIST,
    "UNSET": ObjectType.UNSET,
    "UNKNOWN": ObjectType.UNSET,
}


def map_type_from_name(name: str, *, file=None, record=None, field=None) -> MapFeatureType:
    """Look up a map feature type by its ScenarioNet name; unknown names raise."""
    try:
        return MAP_TYPE_BY_NAME[str(name).upper()]
    except KeyError:
        raise UnknownMapFeatureError(
            f"unknown map feature type {name!r}", file=file, record=record, field=field
        ) from None


def object_type_from_name(name: str) -> ObjectType:
    """Object type by ScenarioNet name; anything not a road user is ``OTHER``."""
    return OBJECT_TYPE_BY_NAME.get(str(name).upper(), ObjectType.OTHER)


@dataclass(frozen=True)
class Tracks:
    """Object tracks, columnar.

    Attributes:
        track_id: ``A`` track ids (strings).
        object_type: ``[A]`` int8, :class:`ObjectType` codes.
        position_m: ``[A, T, 3]`` float64 x, y, z in metres (world frame).
        heading_rad: ``[A, T]`` float64 yaw in radians, counter-clockwise from +x.
        velocity_mps: ``[A, T, 2]`` float64 vx, vy in m/s (world frame).
        size_m: ``[A, T, 3]`` float64 length, width, height in metres.
        valid: ``[A, T]`` bool; values at invalid steps are meaningless (readers zero them).
        category: ``[A]`` int8 dataset-specific track category (AV2: 0 track fragment,
            1 unscored, 2 scored, 3 focal), ``-1`` where the source has none.
    """

    track_id: Tuple[str, ...]
    object_type: NDArrayInt
    position_m: NDArrayFloat
    heading_rad: NDArrayFloat
    velocity_mps: NDArrayFloat
    size_m: NDArrayFloat
    valid: NDArrayBool
    category: Optional[NDArrayInt] = None

    @property
    def num_tracks(self) -> int:
        return int(self.valid.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.valid.shape[1])

    def index_of(self, track_id: str) -> int:
        """Row of a track id; raises ``KeyError`` if absent."""
        return self.track_id.index(str(track_id))


@dataclass(frozen=True)
class MapFeatures:
    """Map polylines, flattened: feature ``m`` owns ``points_m[offsets[m]:offsets[m+1]]``.

    Attributes:
        feature_id: ``M`` feature ids (strings).
        feature_type: ``[M]`` int8, :class:`MapFeatureType` codes.
        points_m: ``[P, 3]`` float64 polyline points in metres (a stop sign or speed bump
            may be a single point or a polygon).
        offsets: ``[M + 1]`` int64 start of each feature in ``points_m``.
    """

    feature_id: Tuple[str, ...]
    feature_type: NDArrayInt
    points_m: NDArrayFloat
    offsets: NDArrayInt

    @property
    def num_features(self) -> int:
        return int(self.feature_type.shape[0])

    def polyline(self, m: int) -> NDArrayFloat:
        """``[P_m, 3]`` points of feature ``m``."""
        return self.points_m[self.offsets[m] : self.offsets[m + 1]]

    def counts_by_type(self) -> Dict[str, int]:
        """Number of features of each type present, by type name."""
        codes, counts = np.unique(self.feature_type, return_counts=True)
        return {MapFeatureType(int(c)).name: int(n) for c, n in zip(codes, counts)}

    @staticmethod
    def from_polylines(ids, types, polylines) -> "MapFeatures":
        """Build from per-feature ``[P_m, 2 or 3]`` arrays (z filled with 0 when absent)."""
        pts = []
        for p in polylines:
            p = np.asarray(p, dtype=np.float64).reshape(len(p), -1) if len(p) else np.zeros((0, 3))
            if p.shape[1] == 2:
                p = np.concatenate([p, np.zeros((p.shape[0], 1))], axis=1)
            pts.append(p[:, :3])
        lengths = np.array([len(p) for p in pts], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        points = np.concatenate(pts, axis=0) if pts else np.zeros((0, 3))
        return MapFeatures(
            feature_id=tuple(str(i) for i in ids),
            feature_type=np.asarray(types, dtype=np.int8).reshape(-1),
            points_m=points,
            offsets=offsets,
        )

    @staticmethod
    def empty() -> "MapFeatures":
        return MapFeatures((), np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros(1, np.int64))


@dataclass(frozen=True)
class DynamicMapStates:
    """Traffic-signal states per controlled lane.

    Attributes:
        lane_id: ``L`` ids of the controlled lanes (map feature ids).
        state: ``[L, T]`` int8 signal state codes (Waymo's ``TrafficSignalLaneState`` codes;
            0 unknown).
        stop_point_m: ``[L, 3]`` float64 stop point in metres.
    """

    lane_id: Tuple[str, ...]
    state: NDArrayInt
    stop_point_m: NDArrayFloat

    @staticmethod
    def empty(num_steps: int) -> "DynamicMapStates":
        return DynamicMapStates((), np.zeros((0, num_steps), np.int8), np.zeros((0, 3)))


@dataclass(frozen=True)
class Scenario:
    """One driving scenario in apekit's canonical form.

    Attributes:
        scenario_id: the dataset's scenario id.
        dataset_name: ``waymo``, ``nuscenes``, ``av2``, ``synthetic-urban``, ...
        timestamps_s: ``[T]`` float64 seconds since the first step.
        current_index: index of the "current" step the source designates (the last observed
            step for WOMD and AV2; 0 for sources that have none, such as nuScenes logs).
        tracks: the object tracks.
        map_features: the map polylines.
        dynamic_map_states: traffic-signal states.
        tracks_to_predict: ``[n]`` int64 track rows the source asks to predict (may be empty).
        sdc_index: row of the self-driving car's track, ``-1`` if unknown.
        map_center_m: ``[3]`` float64 map centre the source records (zeros if none).
        source: the file or directory the scenario was read from.
    """

    scenario_id: str
    dataset_name: str
    timestamps_s: NDArrayFloat
    current_index: int
    tracks: Tracks
    map_features: MapFeatures
    dynamic_map_states: DynamicMapStates
    tracks_to_predict: NDArrayInt = field(default_factory=lambda: np.zeros(0, np.int64))
    sdc_index: int = -1
    map_center_m: NDArrayFloat = field(default_factory=lambda: np.zeros(3))
    source: str = ""

    @property
    def num_steps(self) -> int:
        return int(self.timestamps_s.shape[0])

    @property
    def dt_s(self) -> float:
        """Median step length in seconds."""
        if self.num_steps < 2:
            return 0.1
        return float(np.median(np.diff(self.timestamps_s)))

    def validate(self) -> "Scenario":
        """Check shapes, dtypes, finiteness and the physical bounds of :mod:`apekit.data.bounds`;
        raise a located :class:`DataError` if wrong.

        Returns ``self`` so readers can end with ``return Scenario(...).validate()``.
        """
        loc = dict(file=self.source, record=self.scenario_id)
        _check_time(self.timestamps_s, loc)
        _check_tracks(self.tracks, self.num_steps, loc)
        _check_map(self.map_features, loc)
        center = np.asarray(self.map_center_m)
        limit = bounds.MAX_ABS_MAP_CENTER_M
        if center.shape != (3,) or bounds.first_outside(center, -limit, limit) is not None:
            raise InvalidValueError(
                f"map_center must be 3 finite values within ±{bounds.MAX_ABS_MAP_CENTER_M:g} m",
                field="map_center_m", **loc,
            )
        a = self.tracks.num_tracks
        if not -1 <= self.sdc_index < a:
            raise InvalidValueError(f"sdc_index {self.sdc_index} outside [-1, {a})", field="sdc_index", **loc)
        if self.tracks_to_predict.size and (
            self.tracks_to_predict.min() < 0 or self.tracks_to_predict.max() >= a
        ):
            raise InvalidValueError("tracks_to_predict index out of range", field="tracks_to_predict", **loc)
        if not 0 <= self.current_index < max(self.num_steps, 1):
            raise InvalidValueError(
                f"current_index {self.current_index} outside [0, {self.num_steps})",
                field="current_index", **loc,
            )
        return self


def _check_time(ts: NDArrayFloat, loc: Dict[str, str]) -> None:
    """``[T]`` finite, strictly increasing, from 0 (or any start) over at most
    :data:`~apekit.data.bounds.MAX_DURATION_S`."""
    if ts.ndim != 1:
        raise InvalidValueError(f"timestamps_s has shape {list(ts.shape)}, expected [T]", field="timestamps_s", **loc)
    if ts.size == 0:
        return
    if not np.isfinite(ts).all():
        raise InvalidValueError("non-finite timestamp", field="timestamps_s", **loc)
    if ts.size > 1:
        steps = np.diff(ts)
        if not (steps > 0).all():
            k = int(np.flatnonzero(~(steps > 0))[0])
            raise InvalidValueError(
                f"timestamps are not strictly increasing (step {k + 1}: {ts[k + 1]:g} s after {ts[k]:g} s)",
                field="timestamps_s", **loc,
            )
    duration = float(ts[-1] - ts[0])
    if duration > bounds.MAX_DURATION_S:
        raise LimitExceededError(
            f"scenario lasts {duration:g} s, longer than the bound of {bounds.MAX_DURATION_S:g} s "
            "(timestamps in milliseconds?)", field="timestamps_s", **loc,
        )


#: Track field → (low, high) at valid steps (``None``: checked as a speed, the norm of vx, vy).
_TRACK_RANGES = {
    "position_m": (-bounds.MAX_ABS_POSITION_M, bounds.MAX_ABS_POSITION_M),
    "heading_rad": (-bounds.MAX_ABS_HEADING_RAD, bounds.MAX_ABS_HEADING_RAD),
    "velocity_mps": None,
    "size_m": (0.0, bounds.MAX_SIZE_M),
}


def _check_tracks(tr: Tracks, num_steps: int, loc: Dict[str, str]) -> None:
    """Track array shapes, finite values within the physical bounds at valid steps, no track
    without a valid step."""
    a, t = tr.valid.shape if tr.valid.ndim == 2 else (-1, -1)
    if tr.valid.ndim != 2 or t != num_steps:
        raise InvalidValueError(
            f"tracks.valid has shape {tr.valid.shape}, expected [A, {num_steps}]",
            field="tracks.valid", **loc,
        )
    expected = {
        "position_m": (a, t, 3),
        "heading_rad": (a, t),
        "velocity_mps": (a, t, 2),
        "size_m": (a, t, 3),
    }
    for name, shape in expected.items():
        arr = getattr(tr, name)
        if arr.shape != shape:
            raise InvalidValueError(
                f"tracks.{name} has shape {arr.shape}, expected {list(shape)}",
                field=f"tracks.{name}", **loc,
            )
    if len(tr.track_id) != a or tr.object_type.shape != (a,):
        raise InvalidValueError(
            "tracks.track_id / object_type length differs from the number of tracks",
            field="tracks.track_id", **loc,
        )
    for name, limits in _TRACK_RANGES.items():
        arr = getattr(tr, name)
        quantity = "speed" if limits is None else "value"
        if limits is None:
            with np.errstate(over="ignore", invalid="ignore"):
                arr = np.hypot(arr[..., 0], arr[..., 1])
            limits = (0.0, bounds.MAX_SPEED_MPS)
        first = bounds.first_outside(arr, *limits, mask=tr.valid)
        if first is None:
            continue
        row, step = first[0], first[1]
        tid = tr.track_id[row]
        value = float(arr[first])
        what = "non-finite value" if not np.isfinite(value) else (
            f"{quantity} {value:g} outside [{limits[0]:g}, {limits[1]:g}] (apekit.data.bounds)")
        raise InvalidValueError(
            f"{what} at valid step {step} of track {tid!r}", field=f"tracks.{tid}.{name}", **loc,
        )
    empty = ~tr.valid.any(axis=1)
    if empty.any():
        row = int(np.flatnonzero(empty)[0])
        raise EmptyTrackError(
            f"track {tr.track_id[row]!r} has no valid step",
            field=f"tracks.{tr.track_id[row]}.valid", **loc,
        )


def _check_map(mf: MapFeatures, loc: Dict[str, str]) -> None:
    """Consistent offsets, finite map points within the position bound, known type codes."""
    m = len(mf.feature_id)
    off = mf.offsets
    if (mf.points_m.ndim != 2 or mf.points_m.shape[1] != 3 or mf.feature_type.shape != (m,)
            or off.shape != (m + 1,) or off[0] != 0 or off[-1] != len(mf.points_m)
            or (np.diff(off) < 0).any()):
        raise InvalidValueError("map feature arrays are inconsistent", field="map_features", **loc)
    bound = bounds.MAX_ABS_POSITION_M
    first = bounds.first_outside(mf.points_m, -bound, bound)
    if first is not None:
        seg = int(np.searchsorted(off, first[0], "right") - 1)
        value = float(mf.points_m[first])
        what = "non-finite map point" if not np.isfinite(value) else (
            f"map point coordinate {value:g} beyond ±{bound:g} m (apekit.data.bounds)")
        raise InvalidValueError(what, field=f"map_features.{mf.feature_id[seg]}.polyline", **loc)
    bad_types = ~np.isin(mf.feature_type, np.arange(NUM_MAP_FEATURE_TYPES))
    if bad_types.any():
        m = int(np.flatnonzero(bad_types)[0])
        raise UnknownMapFeatureError(
            f"unknown map feature type code {int(mf.feature_type[m])}",
            field=f"map_features.{mf.feature_id[m]}.type", **loc,
        )
