"""Input conversion and checks shared by every metric module (numpy; torch tensors accepted).

Every public metric validates through here: shapes (messages give them and name the argument),
non-finite values (rejected, except ground truth at invalid steps), and a physical bound on
coordinates (:data:`MAX_ABS_COORDINATE_M`) so that squared differences cannot overflow.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

from apekit.errors import InvalidValueError
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt

#: Convention names accepted everywhere.
CONVENTIONS: Tuple[str, ...] = ("waymo", "av2")
#: Object types Waymo averages over, with the names used in breakdowns (UniTraj codes).
WAYMO_OBJECT_TYPES: Dict[int, str] = {1: "VEHICLE", 2: "PEDESTRIAN", 3: "CYCLIST"}
DEFAULT_DT_S: float = 0.1
#: Largest accepted |x| or |y| in metres (1000 km): far beyond any scene, and its square
#: (1e12) is exact enough in float32 and can never overflow (float32 overflows above ~1.8e19).
MAX_ABS_COORDINATE_M: float = 1e6


def to_numpy(x: Any) -> Optional[np.ndarray]:
    """``np.asarray`` of ``x``; torch tensors are detached and moved to the CPU first."""
    if x is None:
        return None
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        t = x.detach().cpu()
        try:
            return t.numpy()
        except TypeError:  # bfloat16 and other dtypes numpy lacks
            return t.float().numpy()
    return np.asarray(x)


def as_float_array(x: Any, name: str) -> NDArrayFloat:
    """``x`` as a floating array (float32 stays float32, integers become float64)."""
    a = to_numpy(x)
    if a.dtype == np.float16:
        return a.astype(np.float32)
    if not np.issubdtype(a.dtype, np.floating):
        if not (np.issubdtype(a.dtype, np.integer) or a.dtype == np.bool_):
            raise InvalidValueError(f"expected a numeric array, got dtype {a.dtype}", field=name)
        return a.astype(np.float64)
    return a


def as_bool_array(x: Any, name: str) -> NDArrayBool:
    """``x`` as a bool array (UniTraj's float masks: non-zero is True)."""
    a = to_numpy(x)
    if a.dtype == np.bool_:
        return a
    if not (np.issubdtype(a.dtype, np.number)):
        raise InvalidValueError(f"expected a mask array, got dtype {a.dtype}", field=name)
    if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
        raise InvalidValueError("mask has non-finite values", field=name)
    return a != 0


def check_shape(a: np.ndarray, expected: Sequence[Optional[int]], name: str, what: str) -> None:
    """Raise :class:`InvalidValueError` unless ``a.shape`` matches ``expected`` (None = any)."""
    ok = a.ndim == len(expected) and all(e is None or e == s for e, s in zip(expected, a.shape))
    if not ok:
        want = "[" + ", ".join("*" if e is None else str(e) for e in expected) + "]"
        raise InvalidValueError(
            f"{name} must have shape {what} = {want}, got {list(a.shape)}", field=name
        )


def _first_bad(bad: NDArrayBool) -> Tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(bad)[0])


def check_all_finite(a: np.ndarray, name: str) -> None:
    """Raise :class:`InvalidValueError` naming ``name`` if ``a`` holds NaN or inf.

    Fast path: the sum of a finite array is finite unless it overflows, so only a non-finite
    sum pays for the element-wise check (which also finds the first bad index).
    """
    if a.size == 0:
        return
    with np.errstate(over="ignore", invalid="ignore"):
        total = np.add.reduce(a, axis=None)
    if np.isfinite(total):
        return
    bad = ~np.isfinite(a)
    if bad.any():
        raise InvalidValueError(
            f"{name} has {int(bad.sum())} non-finite value(s), first at index {_first_bad(bad)}",
            field=name,
        )


def check_finite_where(a: np.ndarray, mask: NDArrayBool, name: str) -> None:
    """Like :func:`check_all_finite` but only entries where ``mask`` is True count.

    ``a`` is ``mask.shape`` or ``mask.shape + (C,)`` (e.g. x, y columns).
    """
    if a.size == 0:
        return
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(np.add.reduce(a, axis=None)):
            return
    cols = a.reshape(mask.shape + (-1,))
    fin = np.isfinite(cols[..., 0])
    for c in range(1, cols.shape[-1]):  # the few trailing columns, not samples
        fin &= np.isfinite(cols[..., c])
    bad = ~fin & mask
    if bad.any():
        raise InvalidValueError(
            f"{name} has {int(bad.sum())} non-finite value(s) at valid steps, first at "
            f"{_first_bad(bad)}",
            field=name,
        )


def check_coordinates(a: np.ndarray, name: str, mask: Optional[NDArrayBool] = None) -> None:
    """Raise naming ``name`` unless every coordinate of ``a`` (``[..., 2]``; only where ``mask``
    ``[...]`` is True) is finite and within ``±MAX_ABS_COORDINATE_M``."""
    if a.size == 0:
        return
    bound = MAX_ABS_COORDINATE_M
    if np.min(a) >= -bound and np.max(a) <= bound:  # fast path, no temporaries; NaN fails it
        return
    if mask is None:
        check_all_finite(a, name)
    else:
        check_finite_where(a, mask, name)
    mag = np.abs(a).max(axis=-1)
    if mask is not None:
        mag = np.where(mask, mag, 0.0)
    bad = mag > bound  # NaN (only where masked out) compares False
    if bad.any():
        raise InvalidValueError(
            f"{name} has {int(bad.sum())} coordinate(s) beyond ±{bound:g} m, first at "
            f"{_first_bad(bad)} = {float(mag[bad][0]):g}; positions must be metres in a scene frame",
            field=name,
        )


def check_convention(convention: str) -> str:
    if convention not in CONVENTIONS:
        raise InvalidValueError(
            f"unknown convention {convention!r}; expected one of {list(CONVENTIONS)}",
            field="convention",
        )
    return convention


def check_k(k: int) -> int:
    if int(k) != k or k < 1:
        raise InvalidValueError(f"k must be a positive integer, got {k!r}", field="k")
    return int(k)


def check_velocity(velocity: Any, n: int, name: str = "current_velocity") -> NDArrayFloat:
    """``[N, 2]`` finite velocities (m/s; extra columns dropped), or :class:`InvalidValueError`."""
    v = as_float_array(velocity, name)
    if v.ndim != 2 or v.shape[0] != n or v.shape[1] < 2:
        raise InvalidValueError(f"{name} must have shape [N, 2] = [{n}, 2], got {list(v.shape)}", field=name)
    v = v[:, :2]
    check_all_finite(v, name)
    return v


@dataclass(frozen=True)
class TrajectoryInputs:
    """Validated metric inputs.

    Attributes:
        pred: ``[N, K, F, 2]`` predicted x, y (metres).
        probs: ``[N, K]`` confidences / probabilities (raw, as given).
        gt: ``[N, F, 2]`` ground-truth x, y (metres).
        valid: ``[N, F]`` bool, True where the ground truth is valid.
    """

    pred: NDArrayFloat
    probs: NDArrayFloat
    gt: NDArrayFloat
    valid: NDArrayBool

    @property
    def num_samples(self) -> int:
        return int(self.pred.shape[0])

    @property
    def num_modes(self) -> int:
        return int(self.pred.shape[1])

    @property
    def future_len(self) -> int:
        return int(self.pred.shape[2])


def _xy_array(x: Any, name: str, lead: Tuple[Optional[int], ...], what: str, hint: str = "") -> NDArrayFloat:
    """A float array ``lead + (>=2,)`` cut to its x, y columns (``what``/``hint`` for messages)."""
    a = as_float_array(x, name)
    ok = a.ndim == len(lead) + 1 and a.shape[-1] >= 2
    ok = ok and all(e is None or e == s for e, s in zip(lead, a.shape))
    if not ok:
        raise InvalidValueError(f"{name} must have shape {what}{hint}, got {list(a.shape)}", field=name)
    return a if a.shape[-1] == 2 else a[..., :2]


def validate_positions(pred: Any, gt: Any, gt_valid: Any = None) -> Tuple[NDArrayFloat, NDArrayFloat, NDArrayBool]:
    """``(pred [N, K, F, 2], gt [N, F, 2], valid [N, F])`` converted and checked.

    Args:
        pred: ``[N, K, F, >=2]`` predictions; columns beyond x, y (GMM parameters) are ignored.
        gt: ``[N, F, >=2]`` ground truth; columns beyond x, y (velocities) are ignored.
        gt_valid: optional ``[N, F]`` mask (bool or 0/1); None means every step is valid.

    Raises:
        InvalidValueError: wrong shapes (the message gives them), non-finite predictions,
            non-finite ground truth at a valid step, a coordinate beyond
            :data:`MAX_ABS_COORDINATE_M`.
    """
    p = _xy_array(pred, "predictions", (None, None, None), "[N, K, F, 2]")
    N, K, F = p.shape[:3]
    if K < 1 or F < 1:
        raise InvalidValueError(
            f"predictions need at least one mode and one step, got {list(p.shape)}",
            field="predictions",
        )
    hint = f" = [{N}, {F}, 2] to match predictions {list(p.shape)}"
    g = _xy_array(gt, "ground_truth", (N, F), "[N, F, 2]", hint)
    if gt_valid is None:
        v = np.ones((N, F), dtype=bool)
    else:
        v = as_bool_array(gt_valid, "gt_valid")
        check_shape(v, (N, F), "gt_valid", "[N, F]")
    check_coordinates(p, "predictions")
    check_coordinates(g, "ground_truth", v)
    return p, g, v


def validate_inputs(pred: Any, probs: Any, gt: Any, gt_valid: Any = None) -> TrajectoryInputs:
    """:func:`validate_positions` plus ``probs`` ``[N, K]`` confidences (finite).

    Raises:
        InvalidValueError: as :func:`validate_positions`; wrong-shaped or non-finite ``probs``.
    """
    p, g, v = validate_positions(pred, gt, gt_valid)
    N, K = p.shape[:2]
    c = as_float_array(probs, "probabilities")
    if c.shape != (N, K):
        raise InvalidValueError(
            f"probabilities must have shape [N, K] = [{N}, {K}] to match predictions "
            f"{list(p.shape)}, got {list(c.shape)}",
            field="probabilities",
        )
    check_all_finite(c, "probabilities")
    return TrajectoryInputs(pred=p, probs=c, gt=g, valid=v)


def object_type_index(object_type: Any, n: int) -> Tuple[NDArrayInt, Tuple[str, ...]]:
    """Map UniTraj object codes ``[N]`` to Waymo type columns 0..2 (−1: not evaluated by Waymo).

    ``None`` treats every sample as a vehicle. Returns the index and the type names.
    """
    names = tuple(WAYMO_OBJECT_TYPES.values())
    if object_type is None:
        return np.zeros(n, dtype=np.int64), names
    t = to_numpy(object_type)
    if t.shape != (n,):
        raise InvalidValueError(
            f"object_type must have shape [N] = [{n}], got {list(t.shape)}", field="object_type"
        )
    if not (np.issubdtype(t.dtype, np.integer) or np.issubdtype(t.dtype, np.floating)):
        raise InvalidValueError(f"object_type must be integer codes, got {t.dtype}", field="object_type")
    t = t.astype(np.int64)
    idx = np.full(n, -1, dtype=np.int64)
    for col, code in enumerate(WAYMO_OBJECT_TYPES):  # three codes, not a loop over samples
        idx[t == code] = col
    return idx, names


def sort_modes(probs: NDArrayFloat, k: int) -> NDArrayInt:
    """``[N, min(K, k)]`` mode indices by descending probability (stable: ties keep order)."""
    order = np.argsort(-probs, axis=1, kind="stable")
    return order[:, : min(k, probs.shape[1])]
