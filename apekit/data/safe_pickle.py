"""An allow-listed unpickler for ScenarioNet files.

Unpickling calls whatever global a pickle names, so an untrusted ``.pkl`` can run arbitrary
code. :func:`load_pickle_safely` (a file) and :func:`loads_pickle_safely` (bytes) resolve only
the globals ScenarioNet scenario, summary and mapping files need (:data:`ALLOWED_GLOBALS`:
numpy's array, dtype and scalar reconstructors under both ``numpy.core`` and numpy 2's
``numpy._core`` names, a latin-1-only ``_codecs.encode``, ``collections.defaultdict`` and the
plain builtin value and container types) and refuse every other one with
:class:`~apekit.errors.UnsafePickleError` *before* anything is called. Old ``numpy.core`` names
are mapped straight onto the running numpy's functions, so no module is imported by name.

Why each entry is on the list: ``docs/data.md`` (Safe unpickling).
"""

from __future__ import annotations

import _compat_pickle
import builtins
import collections
import io
import pickle
from pathlib import Path
from typing import Any, Callable, Dict, Tuple

import numpy as np

from apekit.errors import CorruptFileError, DataError, UnsafePickleError
from apekit.typing import PathLike


def _numpy_attr(submodule: str, name: str) -> Callable[[], Any]:
    """Resolver for a numpy-internal function, looked up in numpy 2's ``numpy._core`` first."""

    def resolve() -> Any:
        import importlib

        for package in ("numpy._core", "numpy.core"):
            try:
                module = importlib.import_module(f"{package}.{submodule}")
                return getattr(module, name)
            except (ImportError, AttributeError):
                continue
        raise AttributeError(f"numpy has no {submodule}.{name}")  # pragma: no cover

    return resolve


def _const(obj: Any) -> Callable[[], Any]:
    return lambda: obj


def _latin1_encode(text: str, encoding: str = "latin1", errors: str = "strict") -> bytes:
    """Stand-in for ``_codecs.encode`` that only performs the latin-1 encoding pickle uses."""
    if encoding.replace("-", "").replace("_", "").lower() not in ("latin1", "iso88591"):
        raise pickle.UnpicklingError(f"_codecs.encode with codec {encoding!r} is not allowed")
    return str(text).encode("latin1", errors)


_NUMPY_INTERNALS = (("multiarray", "_reconstruct"), ("multiarray", "scalar"), ("numeric", "_frombuffer"))

#: ``(module, name)`` → a function returning the object the global stands for.
ALLOWED_GLOBALS: Dict[Tuple[str, str], Callable[[], Any]] = {
    **{
        (f"{pkg}.{sub}", name): _numpy_attr(sub, name)
        for pkg in ("numpy.core", "numpy._core")
        for sub, name in _NUMPY_INTERNALS
    },
    ("numpy", "ndarray"): _const(np.ndarray),
    ("numpy", "dtype"): _const(np.dtype),
    ("collections", "defaultdict"): _const(collections.defaultdict),
    ("_codecs", "encode"): _const(_latin1_encode),
    **{
        ("builtins", name): _const(getattr(builtins, name))
        for name in (
            "int", "float", "bool", "str", "complex", "bytes", "bytearray",
            "list", "tuple", "dict", "set", "frozenset",
        )
    },
}


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only :data:`ALLOWED_GLOBALS`.

    Args:
        file: a binary file object.
        source: the path reported in errors.
    """

    def __init__(self, file: io.BufferedIOBase, *, source: str) -> None:
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names (``__builtin__.set`` in protocols 0-2) map to Python 3 ones as with
        # pickle's ``fix_imports``; Python 3 pickles never use those module names.
        key = (module, name)
        key = _compat_pickle.NAME_MAPPING.get(key, (_compat_pickle.IMPORT_MAPPING.get(module, module), name))
        resolve = ALLOWED_GLOBALS.get(key)
        if resolve is None:
            raise UnsafePickleError(
                f"pickle refers to global {module}.{name}, which is not on the allow-list",
                file=self._source,
                field=f"{module}.{name}",
            )
        return resolve()

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(
            "pickle uses a persistent id, which ScenarioNet files never do", file=self._source
        )


def loads_pickle_safely(data: bytes, *, source: str = "<bytes>") -> Any:
    """Unpickle ``data`` with :class:`SafeUnpickler`; errors name ``source``."""
    try:
        return SafeUnpickler(io.BytesIO(data), source=source).load()
    except DataError:
        raise
    except (
        EOFError,
        pickle.UnpicklingError,
        ValueError,
        TypeError,
        AttributeError,
        IndexError,
        KeyError,
        MemoryError,
        OverflowError,
        RecursionError,
    ) as err:
        raise CorruptFileError(
            f"truncated or corrupt pickle ({type(err).__name__}: {err})", file=source
        ) from err


def load_pickle_safely(path: PathLike) -> Any:
    """Read and unpickle the file at ``path`` allowing only :data:`ALLOWED_GLOBALS`.

    Raises:
        UnsafePickleError: the pickle names any other global (nothing is called).
        CorruptFileError: the file cannot be opened, is truncated or is not a valid pickle.
    """
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        reason = f"{type(err).__name__}: {err.strerror or err}"
        raise CorruptFileError(f"cannot open ({reason})", file=source) from err
    return loads_pickle_safely(data, source=source)
