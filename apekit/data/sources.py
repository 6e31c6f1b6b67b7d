"""Registry of scenario sources (readers) and the one entry point to read any of them.

A source is a class registered with :func:`register_source`. It knows whether it can read a
path (``can_read``), splits the path into independent work items (``list_items``: one file, one
AV2 scenario directory, one synthetic seed ...) so building can run in parallel, and reads an
item into :class:`~apekit.data.schema.Scenario` objects (``read_item``). Readers import their
own heavy dependency lazily, inside ``read_item``.

Use :func:`resolve_source` to find the reader for a path and :func:`iter_scenarios` to read it
with an ``on_error`` policy.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Tuple, Type

from apekit.data.schema import Scenario
from apekit.errors import DataError, UnknownSourceError


class ScenarioSource:
    """Base class of readers. Subclasses set ``name`` and implement the three methods."""

    name: str = ""

    @classmethod
    def can_read(cls, path: str) -> bool:
        """True if this reader recognises ``path`` (a file, a directory or a spec string)."""
        raise NotImplementedError

    @classmethod
    def list_items(cls, path: str) -> List[str]:
        """Independent work items under ``path``, in a deterministic order."""
        raise NotImplementedError

    @classmethod
    def read_item(cls, item: str) -> Iterator[Scenario]:
        """Read one item. Raises :class:`~apekit.errors.DataError` naming file/record/field."""
        raise NotImplementedError


_SOURCES: Dict[str, Type[ScenarioSource]] = {}
#: Modules holding the built-in readers; imported on first use so ``import apekit`` stays light.
_BUILTIN_READER_MODULES = (
    "apekit.data.readers.synthetic",
    "apekit.data.readers.womd",
    "apekit.data.readers.av2",
    "apekit.data.readers.scenarionet",
)
_loaded_builtins = False


def register_source(cls: Type[ScenarioSource]) -> Type[ScenarioSource]:
    """Class decorator: register a reader under ``cls.name``. Duplicate names raise."""
    if not cls.name:
        raise ValueError(f"{cls.__qualname__} has no name")
    if cls.name in _SOURCES and _SOURCES[cls.name] is not cls:
        raise ValueError(f"a scenario source named {cls.name!r} is already registered")
    _SOURCES[cls.name] = cls
    return cls


def _load_builtins() -> None:
    global _loaded_builtins
    if not _loaded_builtins:
        for mod in _BUILTIN_READER_MODULES:
            importlib.import_module(mod)
        _loaded_builtins = True


def get_source(name: str) -> Type[ScenarioSource]:
    _load_builtins()
    try:
        return _SOURCES[name]
    except KeyError:
        raise UnknownSourceError(f"no scenario source named {name!r}; known: {sorted(_SOURCES)}") from None


def resolve_source(path: str) -> Type[ScenarioSource]:
    """The reader for ``path``: the first registered source whose ``can_read`` accepts it."""
    _load_builtins()
    for cls in _SOURCES.values():
        if cls.can_read(str(path)):
            return cls
    if not str(path).startswith("synthetic:") and not Path(path).exists():
        raise UnknownSourceError("path does not exist", file=str(path))
    raise UnknownSourceError(
        f"no reader recognises this path (readers: {', '.join(_SOURCES)})", file=str(path)
    )


@dataclass
class SkipReport:
    """What ``on_error="skip"`` left out: ``(item, error message)`` pairs."""

    skipped: List[Tuple[str, str]] = field(default_factory=list)

    def add(self, item: str, error: Exception) -> None:
        self.skipped.append((item, str(error)))

    def __len__(self) -> int:
        return len(self.skipped)

    def summary(self) -> str:
        if not self.skipped:
            return "nothing skipped"
        lines = [f"skipped {len(self.skipped)} item(s):"]
        lines += [f"  {item}: {msg}" for item, msg in self.skipped]
        return "\n".join(lines)


def read_item_checked(source: Type[ScenarioSource], item: str) -> List[Scenario]:
    """Read one item fully; any non-apekit exception is wrapped in a DataError naming the item."""
    try:
        return [s for s in source.read_item(item)]
    except DataError as err:
        raise err.located(file=item)
    except (OSError, EOFError, ValueError, KeyError, IndexError, TypeError, AttributeError) as err:
        from apekit.errors import CorruptFileError

        raise CorruptFileError(f"cannot read ({type(err).__name__}: {err})", file=item) from err


def iter_scenarios(
    path: str, *, on_error: str = "raise", report: SkipReport | None = None
) -> Iterator[Scenario]:
    """Read every scenario under ``path`` with the matching reader.

    Args:
        path: a ScenarioNet directory or pickle, a WOMD TFRecord (or directory of them), an AV2
            scenario directory (or a directory of them), or ``synthetic:<preset>[?n=..&seed=..]``.
        on_error: ``"raise"`` stops at the first bad item; ``"skip"`` records it in ``report``
            and goes on.
        report: collects skipped items when ``on_error="skip"``.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', not {on_error!r}")
    source = resolve_source(path)
    for item in source.list_items(str(path)):
        try:
            scenarios = read_item_checked(source, item)
        except DataError as err:
            if on_error == "raise":
                raise
            if report is not None:
                report.add(item, err)
            continue
        yield from scenarios
