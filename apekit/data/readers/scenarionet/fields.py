"""Checked access to the fields of an unpickled ScenarioNet scenario.

Every helper takes the field's dotted path (``tracks.<id>.state.position``, ...) and the
location :class:`Loc` (file and scenario id) so that an error names all three. ``Loc`` also
carries the reader's cursor (the last field entered, which the reader's one error-mapping
boundary names when numpy or Python raises something untyped) and the file's
:class:`~apekit.data.bounds.ValueBudget`: every value converted to an array is charged to it
*before* the conversion, nested lists included (counted without expanding shared sub-lists),
so a small file cannot make the reader allocate more than the budget allows.

Nothing here calls ``str`` / ``repr`` / ``np.asarray`` on an unchecked object: names must be
strings or integers (:func:`as_name`), and messages describe other values by type only
(:func:`describe`), since the ``repr`` of a pickled structure with shared parts can be
exponentially long.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any, Iterator, Optional, Tuple

import numpy as np

from apekit.data.bounds import DEFAULT_VALUE_BUDGET, ValueBudget, checked_count, one_line
from apekit.errors import InvalidValueError, MissingFieldError
from apekit.typing import NDArrayFloat


class Loc(dict):
    """``file`` and ``record`` of the scenario being read (unpacks as ``**loc`` into errors).

    Attributes:
        field: the last field path a helper entered (named by the reader's boundary).
        budget: values this input may still expand to.
    """

    __slots__ = ("field", "budget")

    def __init__(self, file: Optional[str], record: Optional[str] = None,
                 budget: Optional[ValueBudget] = None) -> None:
        super().__init__(file=file, record=record)
        self.field: Optional[str] = None
        self.budget = budget if budget is not None else ValueBudget(DEFAULT_VALUE_BUDGET)


_PLAIN = frozenset({int, float, str, bytes, bool, type(None), complex})
_SEQUENCES = frozenset({list, tuple})
_NAME_TYPES = (str, int, np.integer, np.str_)
_MAX_DEPTH = 32


def describe(value: Any) -> str:
    """A short, safe description of a value for an error message."""
    if isinstance(value, (bool, int, float, np.number)) and not isinstance(value, complex):
        text = repr(value.item() if isinstance(value, np.generic) else value)
        return text if len(text) <= 40 else text[:37] + "..."
    if isinstance(value, str):
        return repr(value if len(value) <= 40 else value[:37] + "...")
    if isinstance(value, np.ndarray):
        return f"an array of shape {list(value.shape)}"
    return f"a {type(value).__name__}"


def as_name(value: Any, path: str, loc: Loc) -> str:
    """An id or type name: a string or an integer (numpy scalars and one-element arrays of
    those too), as ``str``."""
    if isinstance(value, np.ndarray) and value.size == 1 and value.dtype.kind in "iuUS":
        value = value.reshape(-1)[0]
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, bool) or not isinstance(value, _NAME_TYPES):
        loc.field = path
        raise InvalidValueError(f"expected a string or integer name, found {describe(value)}", field=path, **loc)
    return str(value)


def as_int(value: Any, path: str, loc: Loc) -> int:
    """An integer field (int, numpy integer, an integral finite float, or a numeric string)."""
    if isinstance(value, np.ndarray) and value.size == 1:
        value = value.reshape(-1)[0]
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
        return int(value)
    if isinstance(value, str) and len(value) <= 40:
        try:
            return int(value.strip())
        except ValueError:
            pass
    raise InvalidValueError(f"{describe(value)} is not an integer", field=path, **loc)


def _flat_count(seq: Any) -> Optional[int]:
    """Values in ``seq`` when it is flat or a list of lists / tuples of plain values, else None."""
    kinds = set(map(type, seq))
    if _PLAIN.issuperset(kinds):
        return len(seq)
    if _SEQUENCES.issuperset(kinds) and _PLAIN.issuperset(map(type, itertools.chain.from_iterable(seq))):
        return sum(map(len, seq))
    return None


def nested_size(value: Any, limit: int, path: str, loc: Loc) -> int:
    """Number of values ``np.asarray(value)`` would see in nested lists / tuples (arrays count
    their size), counted without expanding shared sub-lists; stops once above ``limit``."""
    memo: dict = {}

    def count(obj: Any, depth: int) -> int:
        if isinstance(obj, np.ndarray):
            return int(obj.size)
        if type(obj) not in (list, tuple):
            return 1
        key = id(obj)
        if key in memo:
            return memo[key]
        if depth > _MAX_DEPTH:
            raise InvalidValueError(f"lists nested deeper than {_MAX_DEPTH}", field=path, **loc)
        memo[key] = limit + 1  # a list that contains itself counts as too large
        n = _flat_count(obj)
        if n is None:
            n = 0
            for item in obj:
                n += count(item, depth + 1)
                if n > limit:
                    break
        memo[key] = n
        return n

    return count(value, 0)


def charge(n: int, what: str, path: str, loc: Loc) -> None:
    """Charge ``n`` values (about to be allocated) to the file's budget."""
    budget = loc.budget
    if n <= budget.left:
        budget.left -= n
    else:
        budget.take(n, what=what, field=path, **loc)  # raises


def as_array(value: Any, path: str, loc: Loc, dtype: Any) -> np.ndarray:
    """``np.asarray(value, dtype)`` after charging its size to the budget."""
    loc.field = path
    if isinstance(value, np.ndarray):
        n = int(value.size)
    elif isinstance(value, (list, tuple)):
        n = nested_size(value, loc.budget.left, path, loc)
    elif isinstance(value, (dict, set, frozenset)):
        raise InvalidValueError(f"cannot read {describe(value)} as numbers", field=path, **loc)
    else:
        n = 1
    charge(n, "values", path, loc)
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as err:
        reason = one_line(str(err), 120) or type(err).__name__
        raise InvalidValueError(f"cannot read as numbers ({reason})", field=path, **loc) from None


def as_float(value: Any, path: str, loc: Loc) -> NDArrayFloat:
    return as_array(value, path, loc, np.float64)


def as_scalar(value: Any, path: str, loc: Loc) -> float:
    """One number (a 0-d or one-element array or list counts)."""
    arr = as_float(value, path, loc)
    if arr.size != 1:
        raise InvalidValueError(f"expected one number, found {arr.size}", field=path, **loc)
    return float(arr.reshape(-1)[0])


def zeros(shape: Tuple[int, ...], path: str, loc: Loc) -> NDArrayFloat:
    """``np.zeros(shape)`` charged to the budget."""
    charge(math.prod(shape), "zeros", path, loc)
    return np.zeros(shape)


def checked_steps(n: int, path: str, loc: Loc) -> int:
    """A step count from the file, at most what the budget allows."""
    return checked_count(n, limit=loc.budget.limit, what="number of steps", field=path, **loc)


def require(mapping: Mapping, key: str, path: str, loc: Loc) -> Any:
    """``mapping[key]``; a missing key (or a ``None`` value) raises :class:`MissingFieldError`."""
    loc.field = path
    value = mapping.get(key)
    if value is None:
        raise MissingFieldError(f"required field {key!r} is missing", field=path, **loc)
    return value


def require_dict(value: Any, path: str, loc: Loc) -> Mapping:
    if not isinstance(value, Mapping):
        raise InvalidValueError(f"expected a dict, found {describe(value)}", field=path, **loc)
    return value


def required_dict(mapping: Mapping, key: str, path: str, loc: Loc) -> Mapping:
    """``mapping[key]``, which must be present and a dict."""
    return require_dict(require(mapping, key, path, loc), path, loc)


def entries(raw: Mapping, prefix: str, loc: Loc) -> Iterator[Tuple[str, str, Mapping]]:
    """``(key, "<prefix>.<key>", entry)`` for every entry of an id → dict table (keys as names)."""
    for key, entry in raw.items():
        name = as_name(key, f"{prefix}.<key>", loc)
        base = f"{prefix}.{name}"
        loc.field = base
        yield name, base, require_dict(entry, base, loc)


def per_step(value: Any, num_steps: int, path: str, loc: Loc) -> NDArrayFloat:
    """A ``[T]`` or ``[T, 1]`` series as a ``[T]`` float64 array."""
    arr = as_float(value, path, loc)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.shape != (num_steps,):
        raise InvalidValueError(f"shape {list(arr.shape)}, expected [{num_steps}]", field=path, **loc)
    return arr


def per_step_vec(value: Any, num_steps: int, width: int, path: str, loc: Loc) -> NDArrayFloat:
    """A ``[T, 2]`` or ``[T, 3]`` series as ``[T, width]`` (zero-padded or truncated)."""
    arr = as_float(value, path, loc)
    if arr.ndim != 2 or arr.shape[0] != num_steps or arr.shape[1] not in (2, 3):
        raise InvalidValueError(
            f"shape {list(arr.shape)}, expected [{num_steps}, 2 or 3]", field=path, **loc
        )
    if arr.shape[1] < width:
        arr = np.concatenate([arr, np.zeros((num_steps, width - arr.shape[1]))], axis=1)
    return arr[:, :width]


def point3(value: Any, path: str, loc: Loc) -> NDArrayFloat:
    """A single ``[2]`` or ``[3]`` point (any leading singleton dims) as ``[3]``."""
    arr = as_float(value, path, loc).reshape(-1)
    if arr.size not in (2, 3):
        raise InvalidValueError(f"expected a 2-D or 3-D point, found {arr.size} values", field=path, **loc)
    return np.concatenate([arr, np.zeros(3 - arr.size)])
