"""Checked access to the fields of an unpickled ScenarioNet scenario.

Every helper takes the field's dotted path (``tracks.<id>.state.position``, ...) and the
location (file and scenario id) so that an error names all three.
"""

from __future__ import annotations

from typing import Any, Dict, Iterator, Mapping, Optional, Tuple

import numpy as np

from apekit.errors import InvalidValueError, MissingFieldError
from apekit.typing import NDArrayFloat

Loc = Dict[str, Optional[str]]


def require(mapping: Mapping, key: str, path: str, loc: Loc) -> Any:
    """``mapping[key]``; a missing key (or a ``None`` value) raises :class:`MissingFieldError`."""
    value = mapping.get(key)
    if value is None:
        raise MissingFieldError(f"required field {key!r} is missing", field=path, **loc)
    return value


def require_dict(value: Any, path: str, loc: Loc) -> Mapping:
    if not isinstance(value, Mapping):
        raise InvalidValueError(f"expected a dict, found {type(value).__name__}", field=path, **loc)
    return value


def required_dict(mapping: Mapping, key: str, path: str, loc: Loc) -> Mapping:
    """``mapping[key]``, which must be present and a dict."""
    return require_dict(require(mapping, key, path, loc), path, loc)


def entries(raw: Mapping, prefix: str, loc: Loc) -> Iterator[Tuple[Any, str, Mapping]]:
    """``(key, "<prefix>.<key>", entry)`` for every entry of an id → dict table."""
    for key, entry in raw.items():
        base = f"{prefix}.{key}"
        yield key, base, require_dict(entry, base, loc)


def as_float(value: Any, path: str, loc: Loc) -> NDArrayFloat:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InvalidValueError(f"cannot read as numbers ({err})", field=path, **loc) from None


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
