"""An allow-listed unpickler for ScenarioNet files.

Unpickling calls whatever global a pickle names, so an untrusted ``.pkl`` can run arbitrary
code. :func:`load_pickle_safely` (a file) and :func:`loads_pickle_safely` (bytes) resolve only
the globals ScenarioNet scenario, summary and mapping files need (:data:`ALLOWED_GLOBALS`) and
refuse every other one with :class:`~apekit.errors.UnsafePickleError` *before* anything is
called; any other ``numpy`` name (``numpy.save``, ...) is refused the same way.

No allowed global hands attacker-chosen state to numpy. The numpy names resolve to
reconstructors written here, which build numpy objects only from validated values:

- ``numpy.dtype`` (args ``(name, align, copy)``, then a BUILD state) gives a placeholder holding
  the dtype named by a validated ``(kind, itemsize)`` (bool, integer, float, complex, bytes,
  str, object; no structured, subarray or datetime dtype). Its BUILD state is checked (format
  version 3, no subarray / names / fields, an item size that matches) and only its byte order
  is used: the dtype is rebuilt as ``dtype.newbyteorder(order)``. ``dtype.__setstate__`` is never
  called, so a crafted state (the one that crashes numpy) never reaches numpy.
- ``numpy.core.multiarray._reconstruct`` (and numpy 2's ``numpy._core`` name) gives a placeholder
  array; its BUILD state ``(version, shape, dtype, is_fortran, data)`` is checked (a dtype made
  above, at most 32 non-negative dimensions, ``prod(shape) * itemsize == len(data)`` for byte
  data, ``prod(shape) == len(data)`` for an object array's list) before numpy sees it.
- ``numpy.core.numeric._frombuffer`` (protocol 5) and ``numpy.core.multiarray.scalar`` check
  the buffer's length against the shape and dtype the same way.
- ``numpy.ndarray`` is a marker only ``_reconstruct`` accepts: calling it (an allocation sized
  by the pickle) is impossible.

Placeholders are swapped for the real arrays, dtypes and scalars once the pickle is loaded
(shared references stay shared). BUILD on any other allowed object does nothing harmful: the
builtin types are immutable and have no ``__setstate__``, the wrappers below refuse it.
``builtins.bytes`` / ``bytearray`` / ``str`` are wrappers too: they refuse an integer size (an
allocation sized by the pickle) and any codec but ascii / latin-1 / utf-8, and ``str`` formats
no container (whose ``repr`` could be exponential in the pickle's size). Old ``numpy.core`` names
are served by the same code as ``numpy._core`` ones, so no numpy module is imported by name and
numpy 2 emits no deprecation warning.

Why each entry is on the list: ``docs/data.md`` (Safe unpickling).
"""

from __future__ import annotations

import _compat_pickle
import builtins
import collections
import io
import itertools
import math
import pickle
import re
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from apekit.data.bounds import UNTYPED_DATA_ERRORS, one_line
from apekit.errors import CorruptFileError, DataError, LimitExceededError, UnsafePickleError
from apekit.typing import PathLike

# ----------------------------------------------------------------------------- placeholders


class _Refusing:
    """Base of every non-builtin object a pickle can reach: no ``__dict__``, and BUILD on it
    (which would call ``__setstate__``) is refused."""

    __slots__ = ()

    def __setstate__(self, state: Any) -> None:
        raise pickle.UnpicklingError(f"BUILD on {self!r} is not allowed")

    def __reduce__(self):  # pragma: no cover - never re-pickled
        raise TypeError(f"{type(self).__name__} cannot be pickled")


class _Placeholder(_Refusing):
    """Stands for a numpy object while unpickling; :meth:`resolve` gives the real one."""

    __slots__ = ()

    def resolve(self) -> Any:
        raise NotImplementedError


class _NdarrayMarker(_Placeholder):
    """What ``numpy.ndarray`` resolves to: accepted by ``_reconstruct``, never callable."""

    __slots__ = ()

    def resolve(self) -> Any:
        return np.ndarray

    def __repr__(self) -> str:
        return "numpy.ndarray"


_NDARRAY = _NdarrayMarker()

#: ``(kind, item size)`` pickled dtype names (``f8``, ``b1``, ``U10``, ``O8``, ...).
_DTYPE_NAME = re.compile(r"([biufcSUO])(\d{1,9})\Z")
_FIXED_SIZES = {"b": (1,), "i": (1, 2, 4, 8), "u": (1, 2, 4, 8), "f": (2, 4, 8, 12, 16),
                "c": (8, 16, 24, 32), "O": (4, 8)}
_MAX_FLEXIBLE = 1 << 20  # characters (U) or bytes (S) of one element
_BYTE_ORDERS = ("<", ">", "|", "=")


class _DtypePlaceholder(_Placeholder):
    __slots__ = ("dtype",)

    def __init__(self, dtype: np.dtype) -> None:
        self.dtype = dtype

    def __setstate__(self, state: Any) -> None:
        self.dtype = _dtype_with_state(self.dtype, state)

    def resolve(self) -> np.dtype:
        return self.dtype

    def __repr__(self) -> str:
        return f"dtype({self.dtype.str!r})"


class _ArrayPlaceholder(_Placeholder):
    __slots__ = ("array",)

    def __init__(self, array: Optional[np.ndarray] = None) -> None:
        self.array = array

    def __setstate__(self, state: Any) -> None:
        self.array = _array_from_state(state)

    def resolve(self) -> np.ndarray:
        if self.array is None:  # never built: what numpy's _reconstruct gives
            self.array = np.empty(0, np.int8)
        return self.array

    def __repr__(self) -> str:
        return "ndarray"


class _ScalarPlaceholder(_Placeholder):
    """A numpy scalar (numpy scalars have a ``__setstate__``, so none is exposed to BUILD)."""

    __slots__ = ("value",)

    def __init__(self, value: Any) -> None:
        self.value = value

    def resolve(self) -> Any:
        return self.value

    def __repr__(self) -> str:
        return "numpy scalar"


_PLACEHOLDERS = frozenset({_NdarrayMarker, _DtypePlaceholder, _ArrayPlaceholder, _ScalarPlaceholder})
_CONTAINERS = frozenset({list, tuple, set, frozenset, dict, collections.defaultdict})


class _Wrapped(_Refusing):
    """An allowed callable that checks its arguments (no ``__dict__``, BUILD refused)."""

    __slots__ = ("_fn", "_name")

    def __init__(self, fn: Callable[..., Any], name: str) -> None:
        self._fn = fn
        self._name = name

    def __call__(self, *args: Any) -> Any:
        return self._fn(*args)

    def __repr__(self) -> str:
        return self._name


def _refuse(message: str) -> None:
    raise pickle.UnpicklingError(message)


def _as_dtype(value: Any, what: str) -> np.dtype:
    if not isinstance(value, _DtypePlaceholder):
        _refuse(f"{what}: expected a dtype, found {type(value).__name__}")
    return value.dtype


# ----------------------------------------------------------------------------- numpy rebuilt


def _new_dtype(name: Any, align: Any = False, copy: Any = True) -> _DtypePlaceholder:
    """``numpy.dtype(name, align, copy)`` as numpy pickles it: a validated simple type name."""
    if not isinstance(name, str) or align not in (False, 0) or not isinstance(copy, (bool, int)):
        _refuse("numpy.dtype called with arguments numpy never pickles")
    match = _DTYPE_NAME.match(name)
    if match is None:
        _refuse(f"dtype {name[:40]!r} is not a plain bool, number, bytes, str or object type")
    kind, size = match.group(1), int(match.group(2))
    if kind in "SU":
        if not 1 <= size <= _MAX_FLEXIBLE:
            _refuse(f"dtype {name!r} is not 1 to {_MAX_FLEXIBLE} per element")
    elif size not in _FIXED_SIZES[kind]:
        _refuse(f"dtype {name!r} has no such item size")
    try:
        dtype = np.dtype(name)
    except TypeError:
        _refuse(f"dtype {name!r} is not available here")
    if dtype.kind != kind or dtype.fields is not None or dtype.subdtype is not None:
        _refuse(f"dtype {name!r} is not a plain type")  # pragma: no cover - regex excludes these
    return _DtypePlaceholder(dtype)


def _dtype_with_state(dtype: np.dtype, state: Any) -> np.dtype:
    """The dtype a BUILD state asks for, rebuilt from ``dtype`` and the state's byte order only."""
    if not (isinstance(state, tuple) and len(state) == 8 and type(state[0]) is int and state[0] == 3):
        _refuse("dtype state is not numpy's version-3 form")
    _, order, subarray, names, fields, elsize, alignment, flags = state
    if order not in _BYTE_ORDERS or subarray is not None or names is not None or fields is not None:
        _refuse("dtype state has a byte order or a structure numpy never pickles for a plain type")
    if not all(isinstance(v, int) for v in (elsize, alignment, flags)):
        _refuse("dtype state has non-integer sizes or flags")
    if elsize not in (-1, dtype.itemsize) or (dtype.kind in "SU" and elsize != dtype.itemsize):
        _refuse(f"dtype state gives item size {elsize} for {dtype.str}")
    # alignment and flags follow from the kind; they are never taken from the file.
    if order in "<>" and dtype.itemsize > 1 and dtype.kind != "O":
        return dtype.newbyteorder(order)
    return dtype


_INT_ONLY = frozenset({int})


def _shape(value: Any, what: str) -> Tuple[Tuple[int, ...], int]:
    """A checked shape and its element count (Python integers: nothing overflows)."""
    if type(value) is not tuple or len(value) > 32:
        _refuse(f"{what}: shape is not a tuple of at most 32 dimensions")
    if value and not (_INT_ONLY.issuperset(map(type, value)) and min(value) >= 0 and max(value) < (1 << 48)):
        _refuse(f"{what}: shape has a dimension that is not an integer in [0, 2**48)")
    count = math.prod(value)
    if count == 0 and value and max(value) >= (1 << 31):
        _refuse(f"{what}: shape is too large")
    return value, count


def _check_buffer(data: Any, dtype: np.dtype, count: int, what: str) -> None:
    if not isinstance(data, (bytes, bytearray)):
        _refuse(f"{what}: data is a {type(data).__name__}, not bytes")
    if len(data) != count * dtype.itemsize:
        _refuse(f"{what}: {len(data)} bytes of data for {count} elements of {dtype.itemsize} bytes")


def _reconstruct(subtype: Any, shape: Any, typecode: Any) -> _ArrayPlaceholder:
    """``numpy.core.multiarray._reconstruct(ndarray, (0,), b'b')``: an empty placeholder array."""
    if subtype is not _NDARRAY or shape != (0,) or not isinstance(typecode, (bytes, str)) or len(typecode) != 1:
        _refuse("_reconstruct called with arguments numpy never pickles")
    return _ArrayPlaceholder()


def _array_from_state(state: Any) -> np.ndarray:
    """An ndarray from its checked BUILD state ``([1,] shape, dtype, is_fortran, data)``."""
    if isinstance(state, tuple) and len(state) == 5 and type(state[0]) is int and state[0] == 1:
        state = state[1:]
    if not (isinstance(state, tuple) and len(state) == 4):
        _refuse("array state is not numpy's (version, shape, dtype, is_fortran, data) form")
    shape, dtype, fortran, data = state
    shape, count = _shape(shape, "array state")
    dtype = _as_dtype(dtype, "array state")
    if fortran is not False and fortran is not True and fortran not in (0, 1):
        _refuse("array state: is_fortran is not a bool")
    if dtype.hasobject:
        if not isinstance(data, list) or len(data) != count:
            _refuse(f"array state: an object array of {count} elements needs a list of as many")
        data = [_resolve_tree(v) for v in data]
    else:
        _check_buffer(data, dtype, count, "array state")
    array = np.empty(0, np.int8)
    array.__setstate__((1, shape, dtype, bool(fortran), data))
    return array


def _frombuffer(buffer: Any, dtype: Any, shape: Any, order: Any) -> _ArrayPlaceholder:
    """``numpy.core.numeric._frombuffer`` (protocol 5): checked, then ``frombuffer`` + reshape."""
    dtype = _as_dtype(dtype, "_frombuffer")
    shape, count = _shape(shape, "_frombuffer")
    if dtype.hasobject or order not in ("C", "F"):
        _refuse("_frombuffer called with arguments numpy never pickles")
    _check_buffer(buffer, dtype, count, "_frombuffer")
    return _ArrayPlaceholder(np.frombuffer(buffer, dtype=dtype).reshape(shape, order=order))


def _scalar(dtype: Any, data: Any = None) -> Any:
    """``numpy.core.multiarray.scalar(dtype, data)``: a numpy scalar from exactly one element."""
    dtype = _as_dtype(dtype, "scalar")
    if dtype.hasobject:  # numpy returns the object itself
        return data
    _check_buffer(data, dtype, 1, "scalar")
    return _ScalarPlaceholder(np.frombuffer(data, dtype=dtype, count=1)[0])


# ----------------------------------------------------------------------------- builtins wrapped

_CODECS = ("latin1", "iso88591", "ascii", "usascii", "utf8")


def _codec(encoding: Any) -> str:
    if not isinstance(encoding, str) or encoding.replace("-", "").replace("_", "").lower() not in _CODECS:
        _refuse(f"codec {str(encoding)[:40]!r} is not allowed (latin-1, ascii and utf-8 are)")
    return encoding


def _errors(errors: Any) -> str:
    if errors not in ("strict", "replace", "ignore", "surrogateescape", "surrogatepass"):
        _refuse("unknown codec error handler")
    return errors


def _latin1_encode(text: Any, encoding: Any = "latin1", errors: Any = "strict") -> bytes:
    """``_codecs.encode`` as protocols 0-2 use it: latin-1 (or ascii / utf-8) text to bytes."""
    if not isinstance(text, str):
        _refuse("_codecs.encode of something that is not text")
    return text.encode(_codec(encoding), _errors(errors))


def _byte_string(kind: type) -> Callable[..., Any]:
    def make(*args: Any) -> Any:
        if not args:
            return kind()
        source = args[0]
        if isinstance(source, str):
            if len(args) > 3:
                _refuse(f"{kind.__name__}() with too many arguments")
            return kind(source, _codec(args[1] if len(args) > 1 else "utf-8"), *map(_errors, args[2:]))
        if len(args) > 1 or isinstance(source, (int, float)):
            _refuse(f"{kind.__name__}() of a size or with an encoding for non-text")
        if not isinstance(source, (bytes, bytearray, list, tuple)):
            _refuse(f"{kind.__name__}() of a {type(source).__name__}")
        return kind(source)

    return make


_STR_OF = (str, int, float, bool, complex, type(None))


def _str(*args: Any) -> str:
    if not args:
        return ""
    source = args[0]
    if len(args) > 1:
        if not isinstance(source, (bytes, bytearray)) or len(args) > 3:
            _refuse("str() with an encoding of something that is not bytes")
        return str(source, _codec(args[1]), *map(_errors, args[2:]))
    if not isinstance(source, _STR_OF):
        _refuse(f"str() of a {type(source).__name__}")
    return str(source)


# ----------------------------------------------------------------------------- the allow-list

_NUMPY_FUNCTIONS = {
    ("multiarray", "_reconstruct"): _reconstruct,
    ("multiarray", "scalar"): _scalar,
    ("numeric", "_frombuffer"): _frombuffer,
}

#: ``(module, name)`` → the object the global resolves to (numpy names: the reconstructors
#: above; ``bytes``, ``bytearray``, ``str``: checked wrappers; other builtins: themselves).
ALLOWED_GLOBALS: Dict[Tuple[str, str], Any] = {
    **{
        (f"{pkg}.{sub}", name): _Wrapped(fn, f"{pkg}.{sub}.{name}")
        for pkg in ("numpy.core", "numpy._core")
        for (sub, name), fn in _NUMPY_FUNCTIONS.items()
    },
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _Wrapped(_new_dtype, "numpy.dtype"),
    ("collections", "defaultdict"): collections.defaultdict,
    ("_codecs", "encode"): _Wrapped(_latin1_encode, "_codecs.encode"),
    ("builtins", "bytes"): _Wrapped(_byte_string(bytes), "builtins.bytes"),
    ("builtins", "bytearray"): _Wrapped(_byte_string(bytearray), "builtins.bytearray"),
    ("builtins", "str"): _Wrapped(_str, "builtins.str"),
    **{
        ("builtins", name): getattr(builtins, name)
        for name in ("int", "float", "bool", "complex", "list", "tuple", "dict", "set", "frozenset")
    },
}


# ----------------------------------------------------------------------------- placeholders out

_PLAIN = frozenset({int, float, str, bytes, bool, type(None), complex, bytearray})
_SEQUENCES = frozenset({tuple, list})


def _plain(seq: Any) -> bool:
    """True when ``seq`` holds only plain values, or only lists / tuples of plain values (a
    polyline as a list of points), so nothing in it can be a placeholder; type checks run in C."""
    kinds = set(map(type, seq))
    if _PLAIN.issuperset(kinds):
        return True
    return _SEQUENCES.issuperset(kinds) and _PLAIN.issuperset(map(type, itertools.chain.from_iterable(seq)))


def _resolve_tree(root: Any) -> Any:
    """``root`` with every placeholder replaced by its numpy object, containers mutated in place
    (tuples and frozensets rebuilt); shared references stay shared (a placeholder resolves to
    the same object every time, containers are visited once)."""
    done: Dict[int, Any] = {}
    keep: List[Any] = []  # replaced originals stay alive, so no id is reused during the walk
    plain, placeholders, containers = _PLAIN, _PLACEHOLDERS, _CONTAINERS

    def child(value: Any) -> Any:
        kind = type(value)
        if kind in placeholders:
            return value.resolve()
        if kind in containers or isinstance(value, dict):
            key = id(value)
            return done[key] if key in done else visit(value, key, kind)
        return value

    def visit(obj: Any, key: int, kind: type) -> Any:
        done[key] = obj
        if kind is list:
            if not _plain(obj):
                for i, value in enumerate(obj):
                    if type(value) not in plain:
                        new = child(value)
                        if new is not value:
                            obj[i] = new
        elif kind is tuple or kind is frozenset or kind is set:
            if not _plain(obj):
                items = [child(v) for v in obj]
                if any(a is not b for a, b in zip(items, obj)):
                    if kind is set:
                        obj.clear()
                        obj.update(items)
                        return obj
                    new = kind(items)
                    done[key] = new
                    keep.append(obj)
                    return new
        else:  # a dict (or defaultdict)
            if not plain.issuperset(map(type, obj)):
                for k in obj:
                    if type(k) not in plain and child(k) is not k:
                        _refuse("a numpy object is used as a dict key")
            if not plain.issuperset(map(type, obj.values())):
                for k, value in obj.items():  # assigning existing keys keeps the dict's size
                    if type(value) not in plain:
                        new = child(value)
                        if new is not value:
                            obj[k] = new
        return obj

    return child(root)


# ----------------------------------------------------------------------------- unpickler


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only :data:`ALLOWED_GLOBALS`.

    :meth:`load` returns the object with numpy placeholders replaced by real arrays.

    Args:
        file: a binary file object.
        source: the path reported in errors.
    """

    def __init__(self, file: io.BufferedIOBase, *, source: str) -> None:
        super().__init__(file)
        self._source = source
        self._numpy_used = False

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names (``__builtin__.set`` in protocols 0-2) map to Python 3 ones as with
        # pickle's ``fix_imports``; Python 3 pickles never use those module names.
        key = (module, name)
        key = _compat_pickle.NAME_MAPPING.get(key, (_compat_pickle.IMPORT_MAPPING.get(module, module), name))
        try:
            obj = ALLOWED_GLOBALS.get(key)
        except TypeError:  # unhashable names cannot come from pickle opcodes
            obj = None
        if obj is None:
            raise UnsafePickleError(
                f"pickle refers to global {module}.{name}, which is not on the allow-list",
                file=self._source,
                field=f"{module}.{name}",
            )
        if key[0].startswith("numpy"):
            self._numpy_used = True
        return obj

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(
            "pickle uses a persistent id, which ScenarioNet files never do", file=self._source
        )

    def load(self) -> Any:
        obj = super().load()
        return _resolve_tree(obj) if self._numpy_used else obj


def loads_pickle_safely(data: bytes, *, source: str = "<bytes>") -> Any:
    """Unpickle ``data`` with :class:`SafeUnpickler`; errors name ``source``.

    Raises:
        UnsafePickleError: a global outside the allow-list (nothing is called).
        CorruptFileError: anything else wrong with the bytes (truncated, invalid opcodes, numpy
            state that does not check out, ...), naming ``source``.
    """
    try:
        return SafeUnpickler(io.BytesIO(data), source=source).load()
    except DataError:
        raise
    except MemoryError as err:  # a counted opcode's length: the C unpickler allocates first
        raise CorruptFileError(
            f"a length in the pickle asks for more memory than is available ({len(data)}-byte input)",
            file=source,
        ) from err
    except (pickle.UnpicklingError, *UNTYPED_DATA_ERRORS) as err:
        detail = one_line(str(err))
        raise CorruptFileError(
            f"truncated or corrupt pickle ({type(err).__name__}: {detail})", file=source
        ) from err


def read_file_bytes(path: PathLike) -> bytes:
    """The bytes of the file at ``path``; :class:`CorruptFileError` naming it if unreadable,
    :class:`~apekit.errors.LimitExceededError` if it is larger than
    :data:`~apekit.data.bounds.MAX_FILE_BYTES` or cannot be held in memory."""
    from apekit.data.bounds import MAX_FILE_BYTES

    try:
        size = Path(path).stat().st_size
        if size > MAX_FILE_BYTES:
            raise LimitExceededError(f"the file is {size} bytes, more than the {MAX_FILE_BYTES} a scenario file "
                                     "may have (apekit.data.bounds.MAX_FILE_BYTES)", file=str(path))
        return Path(path).read_bytes()
    except DataError:  # the size bound above (a DataError is a ValueError)
        raise
    except MemoryError as err:
        raise LimitExceededError(f"the file ({size} bytes) cannot be held in memory", file=str(path)) from err
    except (OSError, ValueError) as err:  # ValueError: a NUL byte in the path
        reason = f"{type(err).__name__}: {getattr(err, 'strerror', None) or err}"
        raise CorruptFileError(f"cannot open ({reason})", file=str(path)) from err


def load_pickle_safely(path: PathLike) -> Any:
    """Read and unpickle the file at ``path`` allowing only :data:`ALLOWED_GLOBALS`.

    Raises:
        UnsafePickleError: the pickle names any other global (nothing is called).
        CorruptFileError: the file cannot be opened, is truncated or is not a valid pickle.
    """
    return loads_pickle_safely(read_file_bytes(path), source=str(path))
