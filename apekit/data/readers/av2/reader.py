"""One AV2 scenario directory → :class:`~apekit.data.schema.Scenario`, and the ``"av2"`` source.

A scenario directory holds ``scenario_<id>.parquet`` (read by :mod:`.tracks`) and
``log_map_archive_<id>.json`` (read by :mod:`.vector_map`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Final, Iterator, List, Tuple

import numpy as np

from apekit.data.bounds import UNTYPED_DATA_ERRORS, untyped_to_data_error
from apekit.data.readers.av2.tracks import build_tracks, read_table
from apekit.data.readers.av2.vector_map import load_av2_map
from apekit.data.schema import DynamicMapStates, Scenario
from apekit.data.sources import ScenarioSource, register_source
from apekit.errors import DataError, InvalidValueError, MissingFieldError

SCENARIO_PREFIX: Final = "scenario_"
MAP_PREFIX: Final = "log_map_archive_"
#: How many sub-directories ``can_read`` inspects before deciding a directory is not AV2.
_PROBE_SUBDIRS: Final = 32


# --------------------------------------------------------------------------- files


def _is_scenario_file(name: str) -> bool:
    return name.startswith(SCENARIO_PREFIX) and name.endswith(".parquet")


def _is_map_file(name: str) -> bool:
    return name.startswith(MAP_PREFIX) and name.endswith(".json")


def _dir_has(path: str, predicate) -> bool:
    try:
        with os.scandir(path) as it:
            return any(e.is_file() and predicate(e.name) for e in it)
    except OSError:
        return False


def _is_scenario_dir(path: str) -> bool:
    return _dir_has(path, _is_scenario_file)


def _scenario_files(item: str) -> Tuple[Path, Path, str]:
    """``(parquet, map json, scenario id from the file name)`` of one scenario dir or file."""
    p = Path(item)
    if p.is_file():
        parquet, folder = p, p.parent
    else:
        folder = p
        if not folder.is_dir():
            raise MissingFieldError("AV2 scenario directory does not exist", file=item, field="scenario")
        found = sorted(q for q in folder.iterdir() if _is_scenario_file(q.name))
        if not found:
            raise MissingFieldError(
                "no scenario_<id>.parquet in this AV2 scenario directory",
                file=item, field="scenario_parquet",
            )
        if len(found) > 1:
            raise InvalidValueError(
                f"{len(found)} scenario parquet files in one AV2 scenario directory",
                file=item, field="scenario_parquet",
            )
        parquet = found[0]
    scenario_id = parquet.name[len(SCENARIO_PREFIX) : -len(".parquet")]
    map_json = folder / f"{MAP_PREFIX}{scenario_id}.json"
    if not map_json.is_file():
        others = sorted(q for q in folder.iterdir() if _is_map_file(q.name))
        if len(others) != 1:
            raise MissingFieldError(
                f"map archive {map_json.name} not found next to {parquet.name}",
                file=str(folder), record=scenario_id, field="log_map_archive",
            )
        map_json = others[0]
    return parquet, map_json, scenario_id


# --------------------------------------------------------------------------- scenario


def load_av2_scenario(scenario_dir) -> Scenario:
    """Read one AV2 motion-forecasting scenario.

    Args:
        scenario_dir: the directory holding ``scenario_<id>.parquet`` and
            ``log_map_archive_<id>.json``, or the parquet file itself.

    Returns:
        A validated :class:`Scenario` (``dataset_name="av2"``, ``source`` = ``scenario_dir``).

    Raises:
        MissingFieldError: a file, column or map key is missing.
        CorruptFileError: the parquet or json cannot be decoded.
        InvalidValueError: NaN states, duplicate rows, inconsistent per-scenario columns, ...
        UnknownMapFeatureError: an unknown lane type or lane mark type.
    """
    source = str(scenario_dir)
    parquet, map_json, file_id = _scenario_files(source)
    # The reader's one error-mapping boundary: what bad values still raise untyped inside numpy
    # or pyarrow becomes a DataError naming the file being read, the scenario and the part.
    where = [parquet, file_id, "tracks"]
    try:
        table = read_table(parquet, file_id)
        tracks, timestamps_s, current, to_predict, sdc, sid = build_tracks(table, parquet, file_id)
        where = [map_json, sid, "map"]
        map_features = load_av2_map(map_json, sid)
    except DataError:
        raise
    except UNTYPED_DATA_ERRORS as err:
        raise untyped_to_data_error(err, "cannot read AV2 scenario", file=str(where[0]), record=where[1],
                                    field=where[2]) from err
    return Scenario(
        scenario_id=sid,
        dataset_name="av2",
        timestamps_s=timestamps_s,
        current_index=current,
        tracks=tracks,
        map_features=map_features,
        dynamic_map_states=DynamicMapStates.empty(len(timestamps_s)),
        tracks_to_predict=to_predict,
        sdc_index=sdc,
        map_center_m=np.zeros(3),
        source=source,
    ).validate()


@register_source
class AV2Source(ScenarioSource):
    """Argoverse 2 motion forecasting: a scenario directory, a directory of them, or a
    ``scenario_<id>.parquet`` file. One work item per scenario directory."""

    name = "av2"

    @classmethod
    def can_read(cls, path: str) -> bool:
        p = Path(path)
        if p.is_file():
            return _is_scenario_file(p.name)
        if not p.is_dir():
            return False
        if _is_scenario_dir(str(p)):
            return True
        try:
            with os.scandir(p) as it:
                probed = 0
                for e in it:
                    if e.is_dir():
                        if _is_scenario_dir(e.path):
                            return True
                        probed += 1
                        if probed >= _PROBE_SUBDIRS:
                            break
        except OSError:
            return False
        return False

    @classmethod
    def list_items(cls, path: str) -> List[str]:
        """The scenario directories under ``path`` (sorted), or ``[path]`` for a single one.

        A sub-directory holding only one of the two AV2 files is listed too, so that reading it
        reports the missing file instead of skipping it silently.
        """
        p = Path(path)
        if p.is_file() or _is_scenario_dir(str(p)):
            return [str(p)]
        both = lambda n: _is_scenario_file(n) or _is_map_file(n)  # noqa: E731
        return sorted(str(d) for d in p.iterdir() if d.is_dir() and _dir_has(str(d), both))

    @classmethod
    def read_item(cls, item: str) -> Iterator[Scenario]:
        yield load_av2_scenario(item)
