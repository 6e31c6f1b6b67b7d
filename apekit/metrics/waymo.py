"""Waymo's view of the inputs: 2 Hz points, measurement steps, kept modes, minADE / minFDE.

2 Hz subsampling (every 5th 10 Hz step: indices 4, 9, ..., 79); the first ``min(K, k)`` modes by
confidence (stable); at each measurement time that fits the horizon (3, 5, 8 s) minADE (the
per-mode ADE of :mod:`apekit.metrics.displacement` over the 2 Hz points up to it) and minFDE
(defined only where the ground truth is valid exactly there) are independent minima; pooled mean
per (object type, step), then the plain mean over the pairs that have a measurement.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from apekit.errors import InvalidValueError
from apekit.metrics.displacement import ade_at_horizons
from apekit.metrics.inputs import DEFAULT_DT_S, WAYMO_OBJECT_TYPES, TrajectoryInputs, sort_modes
from apekit.metrics.result import MetricValue
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt

#: Waymo's measurement times (seconds after the current state).
WAYMO_MEASUREMENT_TIMES_S: Tuple[float, ...] = (3.0, 5.0, 8.0)
#: Waymo's prediction rate (points per second).
WAYMO_PREDICTION_HZ: float = 2.0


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
    """The Waymo view of the inputs, computed once and shared by every Waymo metric.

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
    N = prep.dist.shape[0]
    if pts.size == 0:
        nan = np.full((N, 0), np.nan)
        return nan, nan.copy()
    ade = ade_at_horizons(prep.dist, prep.valid, pts + 1).min(axis=1)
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
