"""WOMD TFRecord file → :class:`~apekit.data.schema.Scenario` objects, and the ``"womd"`` source.

``timestamps_seconds`` become relative to the first step; ``tracks_to_predict[].track_index``,
``sdc_track_index`` (``-1`` if absent) and ``current_time_index`` (0 if absent) are copied;
``objects_of_interest`` and ``difficulty`` are not read. Errors name the file and the record as
``#<index>`` (plus ``/<scenario id>`` once known); malformed protobuf bytes raise
:class:`~apekit.errors.CorruptFileError` with the message path as field.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator, List

import numpy as np

from apekit.data.bounds import UNTYPED_DATA_ERRORS, untyped_to_data_error
from apekit.data.readers.womd import protowire as pw
from apekit.data.readers.womd.decode import (
    Loc,
    decode_map,
    decode_signals,
    decode_tracks,
    int_field,
    last,
    submessages,
    wire_errors,
)
from apekit.data.readers.womd.fields import RequiredPredictionField, ScenarioField
from apekit.data.readers.womd.tfrecord import iter_records
from apekit.data.schema import Scenario
from apekit.data.sources import ScenarioSource, register_source
from apekit.errors import DataError, InvalidValueError, MissingFieldError
from apekit.typing import PathLike

DATASET_NAME = "waymo"

_NAME_RE = re.compile(r"\.tfrecords?(-[^/\\]*)?$")


def decode_scenario(data: bytes, *, file: str = "", index: int = 0) -> Scenario:
    """Decode one serialized ``waymo.open_dataset.Scenario`` into a validated :class:`Scenario`.

    Args:
        data: the record bytes.
        file: the file it came from (for error messages and ``Scenario.source``).
        index: the record's index in the file (errors name it ``#<index>``).

    Raises:
        DataError: a :class:`~apekit.errors.CorruptFileError` for malformed protobuf bytes, or
            another DataError for valid bytes holding bad values; each names the file, the
            record and the field. This is the reader's one error-mapping boundary: anything
            untyped that bad bytes still raise inside numpy (``apekit.data.bounds
            .UNTYPED_DATA_ERRORS``) becomes a DataError naming the part being decoded.
    """
    loc: Loc = dict(file=file, record=f"#{index}")
    part = ["scenario"]
    try:
        return _decode(data, file, index, loc, part)
    except DataError:
        raise
    except UNTYPED_DATA_ERRORS as err:
        raise untyped_to_data_error(err, "cannot decode WOMD scenario", file=file, record=loc["record"],
                                    field=part[0]) from err


def _decode(data: bytes, file: str, index: int, loc: Loc, part: List[str]) -> Scenario:
    with wire_errors(loc, "scenario"):
        msg = pw.parse_message(data)
        sid_raw = last(msg, ScenarioField.SCENARIO_ID)
        scenario_id = pw.to_string(sid_raw) if sid_raw is not None else ""
    if not scenario_id:
        raise MissingFieldError("scenario has no scenario_id", field="scenario_id", **loc)
    loc["record"] = f"#{index}/{scenario_id}"
    with wire_errors(loc, "scenario"):
        timestamps = pw.repeated_doubles(msg.get(ScenarioField.TIMESTAMPS_SECONDS, []))
        current = int_field(msg, ScenarioField.CURRENT_TIME_INDEX, 0)
        sdc = int_field(msg, ScenarioField.SDC_TRACK_INDEX, -1)
        to_predict = np.array(
            [
                int_field(pw.parse_message(rp), RequiredPredictionField.TRACK_INDEX, 0)
                for rp in submessages(msg, ScenarioField.TRACKS_TO_PREDICT)
            ],
            dtype=np.int64,
        )
    if timestamps.size == 0:
        raise MissingFieldError("scenario has no timestamps", field="timestamps_seconds", **loc)
    num_steps = int(timestamps.size)
    part[0] = "tracks"
    tracks = decode_tracks(msg, num_steps, loc)
    if not -1 <= sdc < tracks.num_tracks:
        raise InvalidValueError(
            f"sdc_track_index {sdc} outside [0, {tracks.num_tracks})", field="sdc_track_index", **loc
        )
    part[0] = "map_features"
    map_features = decode_map(msg, loc)
    part[0] = "dynamic_map_states"
    signals = decode_signals(msg, num_steps, loc)
    part[0] = "scenario"
    scenario = Scenario(
        scenario_id=scenario_id,
        dataset_name=DATASET_NAME,
        timestamps_s=timestamps - timestamps[0],
        current_index=int(current),
        tracks=tracks,
        map_features=map_features,
        dynamic_map_states=signals,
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
