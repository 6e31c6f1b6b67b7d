"""Documented bounds on scenario data, and the checked helpers every size taken from a file uses.

Hostile or corrupt input must end in a typed :class:`~apekit.errors.DataError` naming file,
record and field: never in an allocation sized by a number in the file, a hang, memory
corruption or a NaN in a batch. Two kinds of bound do that.

**Physical bounds** (checked at ingest by :meth:`apekit.data.schema.Scenario.validate`, on the
float64 values every reader produces, at valid steps only). Each is far below float32's largest
value (3.4e38), so nothing that passes becomes ``inf`` at the builder's float32 cast, and the
builder's products and differences of them (rotations, squared distances, Δv/dt) stay finite:

================================  ==========  ===============================================
bound                             value       why
================================  ==========  ===============================================
:data:`MAX_ABS_POSITION_M`        1e5 m       ``|x|, |y|, |z|`` of every track position and
                                              map point (world frame). The shared real files
                                              reach 9 km (WOMD, Waymo via ScenarioNet); every
                                              supported dataset uses a local frame. float32
                                              still resolves 8 mm at 1e5.
:data:`MAX_ABS_MAP_CENTER_M`      1e7 m       ``metadata.map_center``: may carry a UTM offset
                                              (northings reach 1e7 m).
:data:`MAX_SPEED_MPS`             500 m/s     ``|(vx, vy)|`` of a track: 20x the fastest
                                              track in the real files, so tracking glitches
                                              still pass.
:data:`MAX_SIZE_M`                100 m       track length / width / height, each in
                                              ``[0, 100]`` (a missing size is 0).
:data:`MAX_ABS_HEADING_RAD`       1e3 rad     ``|heading|``: headings may be unwrapped
                                              (the real files reach 7.8 rad).
:data:`MAX_DURATION_S`            600 s       ``timestamps_s[-1]``; timestamps must also be
                                              strictly increasing. Scenarios of every
                                              supported dataset last 9-20 s; a ``ts`` in
                                              milliseconds (x1000) is refused, not resampled.
:data:`MIN_STEP_S`                1 ms        smallest ``metadata.sample_rate`` accepted
                                              (1 kHz).
:data:`MAX_MAP_LENGTH_M`          2000 km     total polyline length of one scene's map (the
                                              real files reach 47 km): bounds the points the
                                              resampler makes at ``point_spacing_m``.
================================  ==========  ===============================================

**Size bounds**, checked *before* the allocation they guard:

- :data:`VALUES_PER_FILE_BYTE`, :data:`MIN_VALUE_BUDGET`: a reader materialises at most
  ``max(16 x file size, 2**20)`` numeric values from one file (:class:`ValueBudget`; the real
  ScenarioNet files hold about 0.5 per byte). An array shared through pickle memo references,
  or a nested list whose sub-lists are shared, counts every time it is used, so a few hundred
  bytes cannot expand into gigabytes. A scenario dict given without a file gets
  :data:`DEFAULT_VALUE_BUDGET`.
- :data:`MAX_MAP_POINTS`: points the arc-length resampler may produce for one scene (5e6:
  :data:`MAX_MAP_LENGTH_M` at the default 0.5 m spacing, plus every feature's end point).
- :data:`MAX_SAMPLES_PER_SCENE`: samples one scene may yield (1e5; the real files yield at
  most a few hundred).
- :data:`MAX_ARRAY_BYTES`: no array the builder derives from one scene exceeds 1 GiB (the
  packed tracks of 1000 tracks over 600 s at 10 Hz take 240 MB).
- :data:`MAX_FILE_BYTES`: a scenario file read whole (a ScenarioNet pickle, an index file)
  holds at most 1 GiB (the real ones hold 1-30 MB); a larger one, or one that does not fit in
  memory, is refused naming it.
- :data:`CHUNK_ELEMENTS`: pairwise ``[samples, segments]`` / ``[samples, agents]`` matrices are
  computed in chunks of at most this many entries.

Helpers: :func:`checked_count` (a count computed from file data, as a checked Python ``int``),
:func:`check_nbytes` / :func:`checked_zeros` (an array's size checked before allocation),
:class:`ValueBudget`, :func:`first_outside` (vectorised range check), and
:data:`UNTYPED_DATA_ERRORS` with :func:`untyped_to_data_error` for the one error-mapping
boundary of each reader and of the builder.
"""

from __future__ import annotations

import math
import struct
from typing import Any, Optional, Sequence, Tuple

import numpy as np

from apekit.errors import DataError, InvalidValueError, LimitExceededError

# ----------------------------------------------------------------------------- physical bounds

MAX_ABS_POSITION_M: float = 1.0e5
MAX_ABS_MAP_CENTER_M: float = 1.0e7
MAX_SPEED_MPS: float = 500.0
MAX_SIZE_M: float = 100.0
MAX_ABS_HEADING_RAD: float = 1.0e3
MAX_DURATION_S: float = 600.0
MIN_STEP_S: float = 1.0e-3
MAX_MAP_LENGTH_M: float = 2.0e6

# ----------------------------------------------------------------------------- size bounds

VALUES_PER_FILE_BYTE: int = 16
MIN_VALUE_BUDGET: int = 1 << 20
DEFAULT_VALUE_BUDGET: int = 1 << 26
MAX_MAP_POINTS: int = 5_000_000
MAX_SAMPLES_PER_SCENE: int = 100_000
MAX_ARRAY_BYTES: int = 1 << 30
MAX_FILE_BYTES: int = 1 << 30
CHUNK_ELEMENTS: int = 1 << 22

#: What bad data can raise inside numpy or the standard library. Each reader and the builder
#: catch these at one boundary (after ``except DataError: raise``: DataError is a ValueError)
#: and raise a typed :class:`~apekit.errors.DataError` naming file, record and field instead.
UNTYPED_DATA_ERRORS: Tuple[type, ...] = (
    ArithmeticError,  # OverflowError, ZeroDivisionError, FloatingPointError
    AttributeError,
    EOFError,
    LookupError,  # IndexError, KeyError, unknown codecs
    MemoryError,
    RecursionError,
    SystemError,
    TypeError,
    ValueError,  # UnicodeError included
    struct.error,
)


def _where(file: Optional[str], record: Optional[str], field: Optional[str]) -> dict:
    return {"file": file, "record": record, "field": field}


def checked_count(
    n: Any,
    *,
    limit: int,
    what: str,
    file: Optional[str] = None,
    record: Optional[str] = None,
    field: Optional[str] = None,
) -> int:
    """``n`` (an element count computed from file data: int, numpy integer or float) as a Python
    ``int``, checked to be finite and in ``[0, limit]`` before anything of that size exists.

    Raises:
        LimitExceededError: ``n`` is above ``limit``; InvalidValueError: NaN, inf or negative.
    """
    loc = _where(file, record, field)
    if isinstance(n, np.ndarray) and n.ndim == 0:
        n = n[()]
    if not isinstance(n, (int, float, np.integer, np.floating)):
        raise InvalidValueError(f"{what}: {type(n).__name__} is not a count", **loc)
    value = None if isinstance(n, (int, np.integer)) else float(n)
    if value is not None:
        if not math.isfinite(value):
            raise InvalidValueError(f"{what}: non-finite count {value}", **loc)
        if value > limit:
            raise LimitExceededError(f"{what}: {value:.6g} exceeds the bound of {limit}", **loc)
        n = math.floor(value)
    n = int(n)
    if n < 0:
        raise InvalidValueError(f"{what}: negative count {n}", **loc)
    if n > limit:
        raise LimitExceededError(f"{what}: {n} exceeds the bound of {limit}", **loc)
    return n


def check_nbytes(
    shape: Sequence[int],
    dtype: Any,
    *,
    what: str,
    limit: int = MAX_ARRAY_BYTES,
    file: Optional[str] = None,
    record: Optional[str] = None,
    field: Optional[str] = None,
) -> Tuple[int, ...]:
    """Check that an array of ``shape`` and ``dtype`` fits in ``limit`` bytes (products in Python
    integers, so nothing overflows); return the shape as Python ints."""
    loc = _where(file, record, field)
    dims = tuple(checked_count(d, limit=limit, what=what, **loc) for d in shape)
    nbytes = np.dtype(dtype).itemsize * math.prod(dims)
    if nbytes > limit:
        raise LimitExceededError(
            f"{what}: an array of shape {list(dims)} ({nbytes} bytes) exceeds the bound of "
            f"{limit} bytes",
            **loc,
        )
    return dims


def checked_zeros(shape: Sequence[int], dtype: Any, *, what: str, **loc: Optional[str]) -> np.ndarray:
    """``np.zeros(shape, dtype)`` after :func:`check_nbytes`."""
    return np.zeros(check_nbytes(shape, dtype, what=what, **loc), dtype)


class ValueBudget:
    """How many more numeric values a reader may materialise from one file.

    Args:
        limit: the number of values; :meth:`for_file` derives it from a file's size.
    """

    __slots__ = ("limit", "left")

    def __init__(self, limit: int = DEFAULT_VALUE_BUDGET) -> None:
        self.limit = int(limit)
        self.left = int(limit)

    @classmethod
    def for_file(cls, nbytes: int) -> "ValueBudget":
        """``max(VALUES_PER_FILE_BYTE * nbytes, MIN_VALUE_BUDGET)`` values."""
        return cls(max(VALUES_PER_FILE_BYTE * int(nbytes), MIN_VALUE_BUDGET))

    def take(self, n: int, *, what: str, **loc: Optional[str]) -> None:
        """Use ``n`` values; raise :class:`LimitExceededError` if fewer are left."""
        if n > self.left:
            raise LimitExceededError(
                f"{what}: {n} more values would exceed the {self.limit} this input may expand to "
                f"({VALUES_PER_FILE_BYTE} per byte of file, apekit.data.bounds)",
                **loc,
            )
        self.left -= n


def first_outside(
    values: np.ndarray, lo: float, hi: float, mask: Optional[np.ndarray] = None
) -> Optional[Tuple[int, ...]]:
    """Index of the first entry of ``values`` not in ``[lo, hi]`` (NaN and inf included) where
    ``mask`` (broadcast over trailing axes) is True, or None when every one is inside."""
    if values.size == 0:
        return None
    with np.errstate(invalid="ignore"):
        if mask is None:
            if values.min() >= lo and values.max() <= hi:  # fast path; NaN fails it
                return None
            bad = ~((values >= lo) & (values <= hi))
        else:
            m = mask.reshape(mask.shape + (1,) * (values.ndim - mask.ndim))
            bad = ~((values >= lo) & (values <= hi)) & m
    if not bad.any():
        return None
    return tuple(int(i) for i in np.argwhere(bad)[0])


def one_line(text: str, limit: int = 200) -> str:
    """The first line of ``text``, at most ``limit`` characters, unprintable ones as ``?``."""
    first = text.splitlines()[0] if text else ""
    return "".join(ch if ch.isprintable() else "?" for ch in first[:limit])


def untyped_to_data_error(
    err: BaseException,
    what: str,
    *,
    file: Optional[str] = None,
    record: Optional[str] = None,
    field: Optional[str] = None,
) -> DataError:
    """The typed error for an untyped exception caught at a reader's or the builder's boundary:
    :class:`LimitExceededError` for ``MemoryError``, else :class:`InvalidValueError`."""
    loc = _where(file, record, field)
    detail = one_line(str(err))
    reason = f"{type(err).__name__}: {detail}" if detail else type(err).__name__
    if isinstance(err, MemoryError):
        return LimitExceededError(f"{what}: out of memory ({reason})", **loc)
    return InvalidValueError(f"{what} ({reason})", **loc)
