"""ScenarioNet files and directories → scenarios, and the ``"scenarionet"`` source.

A ScenarioNet dataset is a directory of ``sd_*.pkl`` scenario files, either flat or one
sub-directory deep, usually with a ``dataset_summary.pkl`` (scenario file name → summary) and a
``dataset_mapping.pkl`` (scenario file name → sub-directory relative to the summary). Every
pickle, the two index files included, is read with
:func:`apekit.data.safe_pickle.load_pickle_safely`; a scenario may expand to at most
:meth:`~apekit.data.bounds.ValueBudget.for_file` values of its file's size. Index files must map
file names (strings) to summaries and sub-directories (strings); anything else is refused
naming the index file and the entry.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Iterator, List, Mapping

from apekit.data.bounds import ValueBudget
from apekit.data.readers.scenarionet.convert import scenario_from_dict
from apekit.data.readers.scenarionet.fields import describe
from apekit.data.safe_pickle import load_pickle_safely, loads_pickle_safely, read_file_bytes
from apekit.data.schema import Scenario
from apekit.data.sources import ScenarioSource, register_source
from apekit.errors import InvalidValueError
from apekit.typing import PathLike

SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"
_INDEX_FILES = (SUMMARY_FILE, MAPPING_FILE)


def load_scenarionet_scenario(path: PathLike) -> Scenario:
    """Read one ScenarioNet scenario pickle (safely) into a validated :class:`Scenario`.

    Raises:
        DataError: a typed error naming the file, the scenario and the field; nothing else.
    """
    source = str(path)
    data = read_file_bytes(path)
    raw = loads_pickle_safely(data, source=source)
    return scenario_from_dict(raw, source=source, budget=ValueBudget.for_file(len(data)))


def _scenario_files(directory: Path) -> List[Path]:
    """``*.pkl`` files in ``directory`` and its direct sub-directories, index files excluded, sorted."""
    found = [*directory.glob("*.pkl"), *directory.glob("*/*.pkl")]
    return sorted(p for p in found if p.is_file() and p.name not in _INDEX_FILES)


def _load_index(path: Path) -> Mapping:
    """An index pickle, which must hold a dict."""
    index = load_pickle_safely(path)
    if not isinstance(index, Mapping):
        raise InvalidValueError(f"expected a dict, found {describe(index)}", file=str(path))
    return index


def _index_name(value: object, path: Path, key: object) -> str:
    """A file name or sub-directory in an index file: a string (``None`` for "here")."""
    if value is None:
        return ""
    if not isinstance(value, str):
        where = key if isinstance(key, str) else "<key>"
        raise InvalidValueError(f"expected a file name, found {describe(value)}", file=str(path), field=where)
    return value


def _scenario_file_name(name: str, path: Path) -> str:
    """A summary key: a bare ``.pkl`` file name (no directory part, no NUL)."""
    bare = name not in ("", ".", "..") and "/" not in name and "\\" not in name and "\0" not in name
    if not bare or not name.endswith(".pkl"):
        raise InvalidValueError(f"a scenario in the summary must be a bare .pkl file name, found {describe(name)}",
                                file=str(path), field="<key>")
    return name


def _mapping_directory(sub: str, path: Path, name: str) -> str:
    """A mapping value: a directory relative to the index. ``..`` is allowed (ScenarioNet's
    ``combine_dataset`` writes sibling datasets as ``../<dir>``); absolute paths are not."""
    absolute = PurePosixPath(sub).is_absolute() or bool(PureWindowsPath(sub).drive or PureWindowsPath(sub).root)
    if "\0" in sub or absolute:
        raise InvalidValueError(f"a mapping entry must be a relative directory, found {describe(sub)}",
                                file=str(path), field=name)
    return sub


def _summary_items(directory: Path) -> List[str]:
    """Scenario files named by ``dataset_summary.pkl``, placed by ``dataset_mapping.pkl``
    (bare file names; relative sub-directories)."""
    summary_path = directory / SUMMARY_FILE
    summary = _load_index(summary_path)
    mapping_path = directory / MAPPING_FILE
    mapping = _load_index(mapping_path) if mapping_path.is_file() else {}
    items = []
    for name in summary:
        name = _scenario_file_name(_index_name(name, summary_path, name), summary_path)
        sub = _mapping_directory(_index_name(mapping.get(name), mapping_path, name), mapping_path, name)
        items.append(str(directory / sub / name))
    return items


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
