"""minADE / minFDE under the Waymo and Argoverse 2 conventions, plus UniTraj's per-sample minima.

Shapes: ``N`` samples (agents), ``K`` modes, ``F`` future steps at ``dt_s`` (0.1 s: step 0 is
t + 0.1 s), ``S`` measurement steps. Positions are metres in any frame shared by predictions and
ground truth (centre-agent frame or world).

Conventions (``../shared/specs/motion-metrics.md`` §1):

- ``"waymo"``: 2 Hz subsampling (every 5th 10 Hz step: indices 4, 9, ..., 79); the first
  ``min(K, k)`` modes after a stable sort by confidence; at each measurement time (3, 5, 8 s,
  those that fit the horizon) minADE and minFDE are independent minima over the modes; pooled
  mean per (object type, step), then the plain mean over the (type, step) pairs that have a
  measurement.
- ``"av2"``: stable sort by probability, top ``min(K, k)``, renormalise; ``k*`` is the mode of
  smallest FDE at the final step; minADE = ADE(k*), minFDE = FDE(k*),
  brier-minFDE = FDE(k*) + (1 - p_k*)^2.
- UniTraj (:func:`min_ade`, :func:`min_fde`): per-sample minima over all modes, minADE chosen on
  its own, minFDE at the last *valid* step; what routers and training use to rank candidates.

This module also holds the input checks and conversions every metric module shares.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from apekit.errors import InvalidValueError
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt

#: Convention names accepted everywhere.
CONVENTIONS: Tuple[str, ...] = ("waymo", "av2")
#: Waymo's measurement times (seconds after the current state).
WAYMO_MEASUREMENT_TIMES_S: Tuple[float, ...] = (3.0, 5.0, 8.0)
#: Waymo's prediction rate (points per second).
WAYMO_PREDICTION_HZ: float = 2.0
#: Object types Waymo averages over, with the names used in breakdowns (UniTraj codes).
WAYMO_OBJECT_TYPES: Dict[int, str] = {1: "VEHICLE", 2: "PEDESTRIAN", 3: "CYCLIST"}
DEFAULT_DT_S: float = 0.1


# --------------------------------------------------------------------------------------------
# Input conversion and checks (shared by every metric module)
# --------------------------------------------------------------------------------------------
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
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidValueError(
            f"{name} has {int(bad.sum())} non-finite value(s), first at index {first}", field=name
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
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidValueError(
            f"{name} has {int(bad.sum())} non-finite value(s) at valid steps, first at {first}",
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


def validate_inputs(pred: Any, probs: Any, gt: Any, gt_valid: Any = None) -> TrajectoryInputs:
    """Convert and check predictions, probabilities and ground truth.

    Args:
        pred: ``[N, K, F, >=2]`` predictions; columns beyond x, y (GMM parameters) are ignored.
        probs: ``[N, K]`` confidences.
        gt: ``[N, F, >=2]`` ground truth; columns beyond x, y (velocities) are ignored.
        gt_valid: optional ``[N, F]`` mask (bool or 0/1); None means every step is valid.

    Raises:
        InvalidValueError: wrong shapes (the message gives them), non-finite predictions or
            probabilities anywhere, non-finite ground truth at a valid step.
    """
    p = as_float_array(pred, "predictions")
    if p.ndim != 4 or p.shape[-1] < 2:
        raise InvalidValueError(
            f"predictions must have shape [N, K, F, 2], got {list(p.shape)}", field="predictions"
        )
    N, K, F = p.shape[:3]
    if K < 1 or F < 1:
        raise InvalidValueError(
            f"predictions need at least one mode and one step, got {list(p.shape)}",
            field="predictions",
        )
    g = as_float_array(gt, "ground_truth")
    if g.ndim != 3 or g.shape[-1] < 2 or g.shape[:2] != (N, F):
        raise InvalidValueError(
            f"ground_truth must have shape [N, F, 2] = [{N}, {F}, 2] to match predictions "
            f"{list(p.shape)}, got {list(g.shape)}",
            field="ground_truth",
        )
    c = as_float_array(probs, "probabilities")
    if c.shape != (N, K):
        raise InvalidValueError(
            f"probabilities must have shape [N, K] = [{N}, {K}] to match predictions "
            f"{list(p.shape)}, got {list(c.shape)}",
            field="probabilities",
        )
    if gt_valid is None:
        v = np.ones((N, F), dtype=bool)
    else:
        v = as_bool_array(gt_valid, "gt_valid")
        check_shape(v, (N, F), "gt_valid", "[N, F]")
    if p.shape[-1] != 2:
        p = p[..., :2]
    if g.shape[-1] != 2:
        g = g[..., :2]
    check_all_finite(p, "predictions")
    check_all_finite(c, "probabilities")
    check_finite_where(g, v, "ground_truth")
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


# --------------------------------------------------------------------------------------------
# Result type
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MetricValue:
    """One metric under one convention.

    Attributes:
        name: metric name (``"minADE"``, ``"minFDE"``, ``"miss_rate"``, ``"mAP"``, ...).
        convention: ``"waymo"`` or ``"av2"``.
        value: the aggregate; None when nothing could be measured.
        per_sample: ``[N]`` (av2) or ``[N, S]`` (waymo, one column per measurement time) values,
            NaN where the sample was skipped (invalid ground truth, unclassifiable, ...).
            Empty for mAP, which is not a per-sample quantity.
        count: number of (sample, step) measurements behind ``value``.
        measurement_times_s: the times the metric was measured at (seconds after the current
            state); fewer than Waymo's three when the future is shorter than 8 s.
        breakdown: per (type, time) values, keys like ``"VEHICLE@3s"`` (waymo); empty for av2.
        notes: anything the reader should know (dropped measurement times, skipped samples).
    """

    name: str
    convention: str
    value: Optional[float]
    per_sample: NDArrayFloat
    count: int
    measurement_times_s: Tuple[float, ...]
    breakdown: Mapping[str, float] = field(default_factory=dict)
    notes: Tuple[str, ...] = ()

    def as_dict(self) -> Dict[str, Any]:
        """JSON-able summary (per-sample values left out)."""
        return {
            "name": self.name,
            "convention": self.convention,
            "value": self.value,
            "count": self.count,
            "measurement_times_s": list(self.measurement_times_s),
            "breakdown": dict(self.breakdown),
            "notes": list(self.notes),
        }


# --------------------------------------------------------------------------------------------
# Waymo
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WaymoSteps:
    """How a 10 Hz future maps onto Waymo's 2 Hz points and measurement steps.

    Attributes:
        point_index: ``[J]`` 10 Hz future index of each 2 Hz point (4, 9, ..., 79).
        measurement_points: ``[S]`` 2 Hz index of each measurement (5, 9, 15 for 3/5/8 s).
        measurement_times_s: the measurement times that fit the horizon.
        dropped_times_s: Waymo's measurement times beyond the horizon (not measured).
    """

    point_index: NDArrayInt
    measurement_points: NDArrayInt
    measurement_times_s: Tuple[float, ...]
    dropped_times_s: Tuple[float, ...]

    @property
    def future_index(self) -> NDArrayInt:
        """``[S]`` 10 Hz future index τ(s) of each measurement (29, 49, 79)."""
        return self.point_index[self.measurement_points]

    def notes(self) -> Tuple[str, ...]:
        if not self.dropped_times_s:
            return ()
        fit = ", ".join(f"{t:g}" for t in self.measurement_times_s) or "none"
        drop = ", ".join(f"{t:g}" for t in self.dropped_times_s)
        return (f"future too short for Waymo's {drop} s measurement(s); measured at {fit} s only",)


def waymo_steps(
    future_len: int, dt_s: float = DEFAULT_DT_S, times_s: Sequence[float] = WAYMO_MEASUREMENT_TIMES_S
) -> WaymoSteps:
    """Waymo's 2 Hz points and measurement steps for a future of ``future_len`` steps of ``dt_s``."""
    if not dt_s > 0:
        raise InvalidValueError(f"dt_s must be positive, got {dt_s}", field="dt_s")
    ratio = 1.0 / (WAYMO_PREDICTION_HZ * dt_s)
    stride = int(round(ratio))
    if stride < 1 or abs(ratio - stride) > 1e-6:
        raise InvalidValueError(
            f"dt_s={dt_s} s is not a whole fraction of Waymo's 0.5 s prediction interval",
            field="dt_s",
        )
    num_points = future_len // stride
    point_index = np.arange(1, num_points + 1, dtype=np.int64) * stride - 1
    meas = np.array([int(round(t * WAYMO_PREDICTION_HZ)) - 1 for t in times_s], dtype=np.int64)
    fits = meas < num_points
    return WaymoSteps(
        point_index=point_index,
        measurement_points=meas[fits],
        measurement_times_s=tuple(float(t) for t, f in zip(times_s, fits) if f),
        dropped_times_s=tuple(float(t) for t, f in zip(times_s, fits) if not f),
    )


def as_complex(a: NDArrayFloat) -> np.ndarray:
    """``[..., 2]`` float x, y as ``[...]`` complex x + iy (a view when the layout allows).

    Complex arithmetic lets numpy subtract and take norms of point arrays with contiguous
    inner loops; ``abs`` of the difference is the L2 error.
    """
    ctype = np.complex64 if a.dtype == np.float32 else np.complex128
    if a.dtype not in (np.float32, np.float64):
        a = a.astype(np.float64)
    try:
        return a.view(ctype)[..., 0]
    except ValueError:  # last axis not contiguous (a slice of a wider array)
        return np.ascontiguousarray(a).view(ctype)[..., 0]


@dataclass(frozen=True)
class WaymoPrepared:
    """The Waymo view of the inputs: the kept modes at the 2 Hz points.

    Attributes:
        modes: ``[N, K']`` kept mode indices (K' = min(K, k): the first K' by descending
            confidence, stable); arrays below follow this mode order, which is the input order
            when no mode had to be dropped (sort ``confidences`` to get the ranking).
        confidences: ``[N, K']`` raw confidences of the kept modes.
        dist: ``[N, K', J']`` L2 errors (metres) at the 2 Hz points up to the last measurement.
        valid: ``[N, J']`` ground-truth validity there.
        diff: ``[N, K', S]`` complex prediction − ground truth at the measurement points
            (real: x, imaginary: y, metres).
        steps: the :class:`WaymoSteps` used.
    """

    modes: NDArrayInt
    confidences: NDArrayFloat
    dist: NDArrayFloat
    valid: NDArrayBool
    diff: np.ndarray
    steps: WaymoSteps


def prepare_waymo(inputs: TrajectoryInputs, k: int = 6, dt_s: float = DEFAULT_DT_S) -> WaymoPrepared:
    """Select the kept modes, subsample to 2 Hz and compute the errors once."""
    steps = waymo_steps(inputs.future_len, dt_s)
    N, K = inputs.num_samples, inputs.num_modes
    last = int(steps.measurement_points.max()) + 1 if steps.measurement_points.size else 0
    pidx = steps.point_index[:last]
    pc = as_complex(inputs.pred)  # [N, K, F]
    gc = as_complex(inputs.gt)[:, pidx]  # [N, J']
    stride = int(pidx[0]) + 1 if last else 1
    sub = pc[:, :, stride - 1 : stride * last : stride]  # [N, K, J'] strided view, no copy
    if K <= k:
        modes = np.broadcast_to(np.arange(K), (N, K))
        conf = inputs.probs
    else:  # keep the k most confident modes (Waymo scores the first k submitted)
        modes = sort_modes(inputs.probs, k)
        conf = np.take_along_axis(inputs.probs, modes, axis=1)
        sub = np.take_along_axis(sub, modes[:, :, None], axis=1)
    diff = sub - gc[:, None, :]
    dist = np.abs(diff)
    pts = steps.measurement_points
    return WaymoPrepared(modes, conf, dist, inputs.valid[:, pidx], diff[:, :, pts], steps)


def waymo_ade_fde(prep: WaymoPrepared) -> Tuple[NDArrayFloat, NDArrayFloat]:
    """Per-sample Waymo minADE and minFDE, each ``[N, S]`` (NaN where not defined).

    minADE at step s: per mode, mean error over the 2 Hz points j <= s with valid ground truth,
    then the minimum over modes (NaN if no valid point). minFDE at step s: minimum over modes of
    the error at s, defined only where the ground truth is valid exactly there.
    """
    pts = prep.steps.measurement_points
    N, K, J = prep.dist.shape
    if pts.size == 0:
        nan = np.full((N, 0), np.nan)
        return nan, nan.copy()
    # np.where, not a product: ground truth may be NaN at invalid steps.
    masked = np.where(prep.valid[:, None, :], prep.dist, 0.0)  # float32 stays float32
    upto = (np.arange(J)[:, None] <= pts[None, :]).astype(masked.dtype)  # [J', S]
    sums = (masked.reshape(N * K, J) @ upto).reshape(N, K, pts.size)  # error sums up to each step
    cnt = prep.valid.astype(np.float64) @ upto  # [N, S], shared by all modes
    min_sum = sums.min(axis=1)  # same count for every mode: min of sums = min of means
    with np.errstate(invalid="ignore", divide="ignore"):
        ade = np.where(cnt > 0, min_sum.astype(np.float64) / cnt, np.nan)
    fde = np.where(prep.valid[:, pts], prep.dist[:, :, pts].min(axis=1), np.nan)
    return ade, fde.astype(np.float64)


def waymo_aggregate(
    values: NDArrayFloat, type_idx: NDArrayInt, steps: WaymoSteps
) -> Tuple[Optional[float], Dict[str, float], int]:
    """Pooled mean per (type, step), then the plain mean over the pairs that have a measurement.

    Args:
        values: ``[N, S]`` per-sample values, NaN where skipped.
        type_idx: ``[N]`` Waymo type column (0 vehicle, 1 pedestrian, 2 cyclist, −1 left out).

    Returns:
        (value or None, breakdown ``{"VEHICLE@3s": ...}``, number of measurements used).
    """
    names = tuple(WAYMO_OBJECT_TYPES.values())
    S = values.shape[1]
    T = len(names)
    use = np.isfinite(values) & (type_idx >= 0)[:, None]
    flat = (type_idx[:, None] * S + np.arange(S)[None, :])[use]
    sums = np.bincount(flat, weights=values[use], minlength=T * S)
    cnts = np.bincount(flat, minlength=T * S)
    have = cnts > 0
    per = np.divide(sums, cnts, out=np.full(T * S, np.nan), where=have)
    breakdown = {
        f"{names[i // S]}@{steps.measurement_times_s[i % S]:g}s": float(per[i])
        for i in np.flatnonzero(have)
    }
    value = float(per[have].mean()) if have.any() else None
    return value, breakdown, int(cnts.sum())


# --------------------------------------------------------------------------------------------
# Argoverse 2
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Av2Selection:
    """The AV2 view of the inputs (top-K by probability, renormalised, k* by final FDE).

    Attributes:
        order: ``[N, K']`` kept mode indices by descending probability.
        probs: ``[N, K']`` renormalised probabilities in that order.
        fde: ``[N, K']`` final-step errors of the kept modes (metres).
        best: ``[N]`` position of k* within ``order``.
        best_mode: ``[N]`` k* as an index into the input modes.
        final_valid: ``[N]`` True where the final ground-truth step is valid (else skipped).
        min_fde: ``[N]`` FDE(k*), NaN where skipped; ``min_ade``: ``[N]`` ADE(k*) over the valid
            steps, NaN where skipped; ``p_best``: ``[N]`` renormalised probability of k*.
    """

    order: NDArrayInt
    probs: NDArrayFloat
    fde: NDArrayFloat
    best: NDArrayInt
    best_mode: NDArrayInt
    final_valid: NDArrayBool
    min_fde: NDArrayFloat
    min_ade: NDArrayFloat
    p_best: NDArrayFloat

    @property
    def brier_min_fde(self) -> NDArrayFloat:
        """``[N]`` FDE(k*) + (1 − p_k*)², NaN where skipped."""
        return self.min_fde + (1.0 - self.p_best) ** 2


def check_av2_probabilities(probs: NDArrayFloat) -> None:
    """AV2's probability checks (before renormalisation): every p in [0, 1]."""
    bad = (probs < 0.0) | (probs > 1.0)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidValueError(
            f"av2 convention needs probabilities in [0, 1]; {int(bad.sum())} outside, first at "
            f"{first} = {float(probs[first])}",
            field="probabilities",
        )


def select_av2(inputs: TrajectoryInputs, k: int = 6) -> Av2Selection:
    """AV2 mode selection: top-K by probability (stable), renormalise, k* = argmin final FDE.

    Samples whose final ground-truth step is invalid are skipped (NaN): k* is not defined.
    """
    check_av2_probabilities(inputs.probs)
    order = sort_modes(inputs.probs, k)
    p = np.take_along_axis(inputs.probs, order, axis=1).astype(np.float64)
    total = p.sum(axis=1, keepdims=True)
    if (total <= 0).any():
        first = int(np.flatnonzero(total[:, 0] <= 0)[0])
        raise InvalidValueError(
            f"the kept probabilities of sample {first} sum to 0; cannot renormalise",
            field="probabilities",
        )
    p = p / total
    N, K, F = inputs.pred.shape[:3]
    n_idx = np.arange(N)
    pc = as_complex(inputs.pred)  # [N, K, F]
    gc = as_complex(inputs.gt)  # [N, F]
    last = np.take_along_axis(pc[:, :, -1], order, axis=1)  # [N, K']
    fde = np.abs(last.astype(np.complex128) - gc[:, -1:].astype(np.complex128))
    best = np.argmin(fde, axis=1)  # first minimum: the more probable mode wins ties
    best_mode = order[n_idx, best]
    final_valid = inputs.valid[:, -1].copy()
    min_fde = np.where(final_valid, fde[n_idx, best], np.nan)
    traj = np.take(pc.reshape(N * K, F), n_idx * K + best_mode, axis=0)  # [N, F], k* only
    err = np.abs(traj - gc)
    vcount = inputs.valid.sum(axis=1)
    ade = np.where(inputs.valid, err, 0.0).sum(axis=1).astype(np.float64) / np.maximum(vcount, 1)
    min_ade = np.where(final_valid, ade, np.nan)
    p_best = p[n_idx, best]
    return Av2Selection(order, p, fde, best, best_mode, final_valid, min_fde, min_ade, p_best)


def mean_defined(values: NDArrayFloat) -> Tuple[Optional[float], int]:
    """Mean over the finite entries (None if there are none) and their number."""
    ok = np.isfinite(values)
    n = int(ok.sum())
    return (float(values[ok].mean()) if n else None), n


def _skip_note(n_skipped: int, why: str) -> Tuple[str, ...]:
    return (f"{n_skipped} sample(s) skipped: {why}",) if n_skipped else ()


def av2_metric(name: str, values: NDArrayFloat, selection: Av2Selection, dt_s: float, F: int) -> MetricValue:
    """Wrap an AV2 per-sample array (mean over samples with a valid final step)."""
    value, n = mean_defined(values)
    return MetricValue(
        name=name,
        convention="av2",
        value=value,
        per_sample=values,
        count=n,
        measurement_times_s=(round(F * dt_s, 6),),
        notes=_skip_note(int((~selection.final_valid).sum()), "ground truth invalid at the final step"),
    )


def waymo_metric(
    name: str, values: NDArrayFloat, type_idx: NDArrayInt, steps: WaymoSteps
) -> MetricValue:
    """Wrap a Waymo ``[N, S]`` per-sample array with its (type, step) aggregate."""
    value, breakdown, n = waymo_aggregate(values, type_idx, steps)
    notes = steps.notes()
    n_out = int((type_idx < 0).sum())
    if n_out:
        notes += (f"{n_out} sample(s) of a type Waymo does not score (not vehicle, pedestrian, "
                  "cyclist) left out of the aggregate",)
    return MetricValue(
        name=name,
        convention="waymo",
        value=value,
        per_sample=values,
        count=n,
        measurement_times_s=steps.measurement_times_s,
        breakdown=breakdown,
        notes=notes,
    )


# --------------------------------------------------------------------------------------------
# Public functions
# --------------------------------------------------------------------------------------------
def _displacement(
    which: str, pred: Any, probs: Any, gt: Any, gt_valid: Any, convention: str, k: int,
    object_type: Any, dt_s: float,
) -> MetricValue:
    check_convention(convention)
    k = check_k(k)
    inputs = validate_inputs(pred, probs, gt, gt_valid)
    if convention == "waymo":
        type_idx, _ = object_type_index(object_type, inputs.num_samples)
        prep = prepare_waymo(inputs, k, dt_s)
        ade, fde = waymo_ade_fde(prep)
        return waymo_metric(which, ade if which == "minADE" else fde, type_idx, prep.steps)
    sel = select_av2(inputs, k)
    values = sel.min_ade if which == "minADE" else sel.min_fde
    return av2_metric(which, values, sel, dt_s, inputs.future_len)


def minade(
    pred: Any, probs: Any, gt: Any, gt_valid: Any = None, *, convention: str = "waymo",
    k: int = 6, object_type: Any = None, dt_s: float = DEFAULT_DT_S,
) -> MetricValue:
    """minADE_k under ``convention`` (``"waymo"`` or ``"av2"``).

    Args:
        pred: ``[N, K, F, 2]`` predictions (metres). probs: ``[N, K]`` confidences.
        gt: ``[N, F, 2]`` ground truth (metres). gt_valid: ``[N, F]`` mask (None: all valid).
        k: modes kept after sorting by confidence (Waymo: first min(K, 6); AV2: top-K).
        object_type: ``[N]`` UniTraj type codes (1 vehicle, 2 pedestrian, 3 cyclist), waymo only;
            None counts every sample as a vehicle.
        dt_s: step length in seconds (future step 0 is t + dt_s).

    Returns:
        :class:`MetricValue`; ``per_sample`` is ``[N, S]`` (waymo) or ``[N]`` (av2: ADE of the
        min-FDE mode, NaN where the final step is invalid).
    """
    return _displacement("minADE", pred, probs, gt, gt_valid, convention, k, object_type, dt_s)


def minfde(
    pred: Any, probs: Any, gt: Any, gt_valid: Any = None, *, convention: str = "waymo",
    k: int = 6, object_type: Any = None, dt_s: float = DEFAULT_DT_S,
) -> MetricValue:
    """minFDE_k under ``convention``; same arguments as :func:`minade`.

    Waymo: at each measurement time, defined only where the ground truth is valid exactly there.
    AV2: FDE of k* at the final step, skipped where the final step is invalid.
    """
    return _displacement("minFDE", pred, probs, gt, gt_valid, convention, k, object_type, dt_s)


def brier_minfde(
    pred: Any, probs: Any, gt: Any, gt_valid: Any = None, *, k: int = 6, dt_s: float = DEFAULT_DT_S
) -> MetricValue:
    """AV2 brier-minFDE: FDE(k*) + (1 − p_k*)², p after top-K pruning and renormalisation.

    Probabilities must lie in [0, 1] before renormalisation (as ``av2`` checks).
    """
    k = check_k(k)
    inputs = validate_inputs(pred, probs, gt, gt_valid)
    sel = select_av2(inputs, k)
    return av2_metric("brier_minFDE", sel.brier_min_fde, sel, dt_s, inputs.future_len)


def _unitraj_dist(pred: Any, gt: Any, valid: Any) -> Tuple[NDArrayFloat, NDArrayBool]:
    p = as_float_array(pred, "predictions")
    if p.ndim != 4 or p.shape[-1] < 2:
        raise InvalidValueError(
            f"predictions must have shape [N, K, F, 2], got {list(p.shape)}", field="predictions"
        )
    dummy = np.zeros(p.shape[:2], dtype=p.dtype)
    inputs = validate_inputs(p, dummy, gt, valid)
    diff = inputs.pred - inputs.gt[:, None]
    return np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2), inputs.valid


def min_ade(pred: Any, gt: Any, valid: Any = None) -> NDArrayFloat:
    """UniTraj-style per-sample minADE over all K modes: ``[N]`` metres.

    Each mode's ADE is the mean error over the valid steps; the smallest is taken on its own
    (not the ADE of the min-FDE mode). NaN for a sample with no valid step.

    Args:
        pred: ``[N, K, F, 2]``; gt: ``[N, F, 2]``; valid: ``[N, F]`` (None: all valid).
    """
    dist, v = _unitraj_dist(pred, gt, valid)
    cnt = v.sum(axis=1)
    sums = np.where(v[:, None, :], dist, 0.0).sum(axis=2).min(axis=1)
    return np.where(cnt > 0, sums / np.maximum(cnt, 1), np.nan).astype(np.float64)


def min_fde(pred: Any, gt: Any, valid: Any = None) -> NDArrayFloat:
    """UniTraj-style per-sample minFDE at the last *valid* step: ``[N]`` metres (NaN if none)."""
    dist, v = _unitraj_dist(pred, gt, valid)
    F = v.shape[1]
    has = v.any(axis=1)
    last = F - 1 - np.argmax(v[:, ::-1], axis=1)
    fde = np.take_along_axis(dist, last[:, None, None], axis=2)[:, :, 0].min(axis=1)
    return np.where(has, fde, np.nan).astype(np.float64)


def ade_per_mode(pred: Any, gt: Any, valid: Any = None) -> NDArrayFloat:
    """``[N, K]`` ADE of every mode over the valid steps (NaN for a sample with none)."""
    dist, v = _unitraj_dist(pred, gt, valid)
    cnt = v.sum(axis=1)
    sums = np.where(v[:, None, :], dist, 0.0).sum(axis=2)
    return np.where(cnt[:, None] > 0, sums / np.maximum(cnt, 1)[:, None], np.nan).astype(np.float64)


def fde_per_mode(pred: Any, gt: Any) -> NDArrayFloat:
    """``[N, K]`` error of every mode at the final step (AV2's ``compute_fde``, batched)."""
    dist, _ = _unitraj_dist(pred, gt, None)
    return dist[:, :, -1].astype(np.float64)
