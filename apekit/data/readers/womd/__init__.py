"""Reader for raw Waymo Open Motion Dataset files (TFRecords of ``Scenario`` protos), no TensorFlow.

Steps, each its own module: :mod:`.tfrecord` (record framing, masked CRC32-C checks),
:mod:`.protowire` (a minimal protobuf wire decoder), :mod:`.fields` (WOMD's proto field
numbers), :mod:`.decode` (tracks, map features, signal states) and :mod:`.reader` (one record
→ :class:`~apekit.data.schema.Scenario`, the ``"womd"`` source). How each proto field maps
onto the schema: ``docs/data.md`` (Waymo Open Motion).
"""

from apekit.data.readers.womd.fields import (
    NUM_SIGNAL_STATES,
    DynamicMapStateField,
    LaneStateField,
    MapFeatureField,
    MapPointField,
    ObjectStateField,
    RequiredPredictionField,
    ScenarioField,
    TrackField,
)
from apekit.data.readers.womd.reader import (
    DATASET_NAME,
    WOMDSource,
    decode_scenario,
    is_tfrecord_name,
    read_womd_file,
)

__all__ = [
    "WOMDSource", "decode_scenario", "read_womd_file", "is_tfrecord_name", "DATASET_NAME",
    "NUM_SIGNAL_STATES", "ScenarioField", "TrackField", "ObjectStateField",
    "RequiredPredictionField", "DynamicMapStateField", "LaneStateField", "MapFeatureField",
    "MapPointField",
]
