"""Field numbers of WOMD's ``scenario.proto`` / ``map.proto`` and how each map kind is read.

Taken from WOMD's public proto files (proto2: repeated scalars may arrive packed or not; the
decoder accepts both).
"""

from __future__ import annotations

from enum import IntEnum
from typing import Dict, Mapping, Optional

from apekit.data.readers.womd import protowire as pw
from apekit.data.schema import MapFeatureType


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

LANE_TYPES = {
    0: MapFeatureType.LANE_UNDEFINED,
    1: MapFeatureType.LANE_FREEWAY,
    2: MapFeatureType.LANE_SURFACE_STREET,
    3: MapFeatureType.LANE_BIKE_LANE,
}
ROAD_LINE_TYPES = {0: MapFeatureType.ROAD_LINE_UNKNOWN} | {
    k: MapFeatureType(MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE + k - 1) for k in range(1, 9)
}
ROAD_EDGE_TYPES = {
    0: MapFeatureType.ROAD_EDGE_UNKNOWN,
    1: MapFeatureType.ROAD_EDGE_BOUNDARY,
    2: MapFeatureType.ROAD_EDGE_MEDIAN,
}


class FeatureKind:
    """How one ``feature_data`` alternative is read."""

    def __init__(
        self, name: str, type_field: Optional[int], types: Optional[Mapping[int, MapFeatureType]],
        points_field: int, fixed_type: Optional[MapFeatureType] = None, closed: bool = False,
    ) -> None:
        self.name = name
        self.type_field = type_field  # enum field number in the sub-message, or None
        self.types = types  # enum value → MapFeatureType
        self.points_field = points_field  # repeated MapPoint field number
        self.fixed_type = fixed_type
        self.closed = closed


KINDS: Dict[int, FeatureKind] = {
    MapFeatureField.LANE: FeatureKind("lane", 2, LANE_TYPES, 8),
    MapFeatureField.ROAD_LINE: FeatureKind("road_line", 1, ROAD_LINE_TYPES, 2),
    MapFeatureField.ROAD_EDGE: FeatureKind("road_edge", 1, ROAD_EDGE_TYPES, 2),
    MapFeatureField.STOP_SIGN: FeatureKind("stop_sign", None, None, 2, MapFeatureType.STOP_SIGN),
    MapFeatureField.CROSSWALK: FeatureKind("crosswalk", None, None, 1, MapFeatureType.CROSSWALK, True),
    MapFeatureField.SPEED_BUMP: FeatureKind("speed_bump", None, None, 1, MapFeatureType.SPEED_BUMP, True),
    MapFeatureField.DRIVEWAY: FeatureKind("driveway", None, None, 1, MapFeatureType.DRIVEWAY, True),
}

#: Column of each ObjectState field in the ``[N, 10]`` float64 state table.
STATE_COLUMNS = ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy", "valid")
STATE_FIELD_COLUMN = {int(f): i for i, f in enumerate(ObjectStateField)}

#: The usual ObjectState encoding: every field present, in field order (59 bytes).
STATE_LAYOUT = pw.FixedLayout(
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

#: The usual MapPoint encoding: x, y, z all present (27 bytes).
POINT_LAYOUT = pw.FixedLayout(
    [("x", MapPointField.X, "double"), ("y", MapPointField.Y, "double"), ("z", MapPointField.Z, "double")]
)
