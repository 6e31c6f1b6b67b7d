"""Argoverse 2 motion-forecasting reader (pyarrow + json; the ``av2`` package is not needed).

An AV2 scenario is a directory holding ``scenario_<id>.parquet`` (one row per track and time
step) and ``log_map_archive_<id>.json`` (the local vector map). :func:`load_av2_scenario` turns
one such directory into a :class:`~apekit.data.schema.Scenario`; :class:`AV2Source` registers
the reader as ``"av2"``.

Steps: :mod:`.reader` (files, scenario, source), :mod:`.tracks` (parquet → tracks),
:mod:`.vector_map` (json → map features and lane centre lines). The conventions apekit fixes
where AV2 leaves them open are in ``docs/data.md`` (Argoverse 2).
"""

from apekit.data.readers.av2.reader import MAP_PREFIX, SCENARIO_PREFIX, AV2Source, load_av2_scenario
from apekit.data.readers.av2.tracks import (
    AV_TRACK_ID,
    DEFAULT_SIZE_M,
    NOMINAL_SIZE_M,
    OBJECT_TYPE_MAP,
    REQUIRED_COLUMNS,
)
from apekit.data.readers.av2.vector_map import (
    CENTERLINE_SPACING_M,
    LANE_TYPE_MAP,
    MARK_TYPE_TO_FEATURE,
    lane_centerlines,
    load_av2_map,
)

__all__ = [
    "AV2Source", "load_av2_scenario", "load_av2_map", "lane_centerlines",
    "SCENARIO_PREFIX", "MAP_PREFIX", "AV_TRACK_ID", "CENTERLINE_SPACING_M", "OBJECT_TYPE_MAP",
    "NOMINAL_SIZE_M", "DEFAULT_SIZE_M", "LANE_TYPE_MAP", "MARK_TYPE_TO_FEATURE", "REQUIRED_COLUMNS",
]
