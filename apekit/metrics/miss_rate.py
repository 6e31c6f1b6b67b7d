"""Miss rate: Waymo's speed-scaled lateral/longitudinal box and AV2's 2 m final-step radius.

Waymo (``../shared/specs/motion-metrics.md`` §2), per sample, measurement time and kept mode:
the error at τ(s) is rotated into the ground-truth heading frame
(lon = dx cos θ + dy sin θ, lat = −dx sin θ + dy cos θ); the thresholds λ(s) are scaled by the
current speed v0 (0.5 below 1.4 m/s, 1.0 above 11 m/s, linear in between); a mode hits when
|lat| <= scale·λ_lat and |lon| <= scale·λ_lon (equality is a hit). A sample misses when its
ground truth is valid at τ(s) and no mode hits; it is skipped when the ground truth is invalid.

AV2: a miss is FDE(k*) > 2.0 m, k* the min-FDE mode of the top-K after renormalisation.
"""

from __future__ import annotations

from typing import Any, Dict, Tuple

import numpy as np

from apekit.errors import InvalidValueError
from apekit.metrics.av2 import av2_metric, select_av2
from apekit.metrics.inputs import (
    DEFAULT_DT_S,
    TrajectoryInputs,
    as_float_array,
    check_convention,
    check_finite_where,
    check_k,
    check_shape,
    check_velocity,
    object_type_index,
    validate_inputs,
)
from apekit.metrics.result import MetricValue
from apekit.metrics.waymo import WaymoPrepared, prepare_waymo, waymo_metric
from apekit.typing import NDArrayBool, NDArrayFloat

#: Waymo's (lateral, longitudinal) miss thresholds in metres per measurement time (seconds).
WAYMO_MISS_THRESHOLDS_M: Dict[float, Tuple[float, float]] = {
    3.0: (1.0, 2.0),
    5.0: (1.8, 3.6),
    8.0: (3.0, 6.0),
}
#: Speed bounds (m/s) and threshold scales of Waymo's speed scaling.
SPEED_LOWER_MPS: float = 1.4
SPEED_UPPER_MPS: float = 11.0
SCALE_LOWER: float = 0.5
SCALE_UPPER: float = 1.0
#: AV2's miss threshold on FDE(k*).
AV2_MISS_THRESHOLD_M: float = 2.0


def speed_scale(speed_mps: Any) -> NDArrayFloat:
    """Waymo's threshold scale for current speeds ``[N]`` (m/s): 0.5 … 1.0."""
    v = np.asarray(speed_mps, dtype=np.float64)
    frac = (v - SPEED_LOWER_MPS) / (SPEED_UPPER_MPS - SPEED_LOWER_MPS)
    mid = SCALE_LOWER + (SCALE_UPPER - SCALE_LOWER) * frac
    return np.where(v < SPEED_LOWER_MPS, SCALE_LOWER, np.where(v > SPEED_UPPER_MPS, SCALE_UPPER, mid))


def lat_lon_errors(diff: np.ndarray, gt_heading: NDArrayFloat) -> Tuple[NDArrayFloat, NDArrayFloat]:
    """Lateral and longitudinal errors in the ground-truth heading frame.

    Args:
        diff: ``[N, K, S]`` complex prediction − ground truth (real x, imaginary y, metres),
            or ``[N, K, S, 2]`` float.
        gt_heading: ``[N, S]`` ground-truth headings (radians).

    Returns:
        (lat, lon), each ``[N, K, S]`` metres: lon = dx cos θ + dy sin θ,
        lat = −dx sin θ + dy cos θ.
    """
    if np.iscomplexobj(diff):
        dx, dy = diff.real.astype(np.float64), diff.imag.astype(np.float64)
    else:
        dx, dy = diff[..., 0].astype(np.float64), diff[..., 1].astype(np.float64)
    c = np.cos(gt_heading)[:, None]
    s = np.sin(gt_heading)[:, None]
    return -dx * s + dy * c, dx * c + dy * s


def waymo_thresholds(times_s: Tuple[float, ...]) -> Tuple[NDArrayFloat, NDArrayFloat]:
    """``[S]`` lateral and longitudinal thresholds (metres) for the given measurement times."""
    missing = [t for t in times_s if t not in WAYMO_MISS_THRESHOLDS_M]
    if missing:
        raise InvalidValueError(f"no Waymo miss thresholds for time(s) {missing} s", field="times_s")
    lat = np.array([WAYMO_MISS_THRESHOLDS_M[t][0] for t in times_s], dtype=np.float64)
    lon = np.array([WAYMO_MISS_THRESHOLDS_M[t][1] for t in times_s], dtype=np.float64)
    return lat, lon


def validate_miss_box_inputs(
    inputs: TrajectoryInputs, gt_heading: Any, current_velocity: Any
) -> Tuple[NDArrayFloat, NDArrayFloat]:
    """Check ``gt_heading`` ``[N, F]`` (finite at valid steps) and ``current_velocity`` ``[N, 2]``.

    Returns (heading ``[N, F]``, current speed ``[N]`` m/s).
    """
    N, F = inputs.num_samples, inputs.future_len
    if gt_heading is None:
        raise InvalidValueError("Waymo's miss box needs ground-truth headings", field="gt_heading")
    if current_velocity is None:
        raise InvalidValueError("Waymo's miss box needs the current velocity", field="current_velocity")
    h = as_float_array(gt_heading, "gt_heading")
    check_shape(h, (N, F), "gt_heading", "[N, F]")
    check_finite_where(h, inputs.valid, "gt_heading")
    v = check_velocity(current_velocity, N)
    return h, np.hypot(v[:, 0], v[:, 1]).astype(np.float64)


def waymo_hits(prep: WaymoPrepared, gt_heading: NDArrayFloat, speed_mps: NDArrayFloat) -> NDArrayBool:
    """``[N, K', S]`` True where a kept mode (``prep.modes`` order) is inside the miss box at τ(s).

    Entries at steps where the ground truth is invalid are False (the caller skips them).
    """
    pts = prep.steps.measurement_points
    lat_thr, lon_thr = waymo_thresholds(prep.steps.measurement_times_s)
    heading = gt_heading[:, prep.steps.future_index]
    valid = prep.valid[:, pts]
    heading = np.where(valid, heading, 0.0)
    lat, lon = lat_lon_errors(prep.diff, heading)
    scale = speed_scale(speed_mps)[:, None, None]
    hit = (np.abs(lat) <= scale * lat_thr) & (np.abs(lon) <= scale * lon_thr)
    return hit & valid[:, None, :]


def waymo_miss_per_sample(prep: WaymoPrepared, hits: NDArrayBool) -> NDArrayFloat:
    """``[N, S]`` 1.0 miss, 0.0 hit, NaN where the ground truth is invalid at τ(s)."""
    valid = prep.valid[:, prep.steps.measurement_points]
    missed = ~hits.any(axis=1)
    return np.where(valid, missed.astype(np.float64), np.nan)


def waymo_miss_rate(
    pred: Any, probs: Any, gt: Any, gt_valid: Any, gt_heading: Any, current_velocity: Any, *,
    k: int = 6, object_type: Any = None, dt_s: float = DEFAULT_DT_S,
) -> MetricValue:
    """Waymo miss rate with the speed-scaled box.

    Args:
        pred: ``[N, K, F, 2]`` metres; probs: ``[N, K]`` confidences (only the top ``k`` count).
        gt: ``[N, F, 2]`` metres; gt_valid: ``[N, F]`` (None: all valid).
        gt_heading: ``[N, F]`` ground-truth headings (radians, same frame as the positions).
        current_velocity: ``[N, 2]`` velocity at the current state (m/s) for the speed scale.
        object_type: ``[N]`` UniTraj codes for the per-type aggregate (None: all vehicles).

    Returns:
        :class:`MetricValue` with ``per_sample`` ``[N, S]``.
    """
    k = check_k(k)
    inputs = validate_inputs(pred, probs, gt, gt_valid)
    heading, speed = validate_miss_box_inputs(inputs, gt_heading, current_velocity)
    type_idx, _ = object_type_index(object_type, inputs.num_samples)
    prep = prepare_waymo(inputs, k, dt_s)
    hits = waymo_hits(prep, heading, speed)
    return waymo_metric("miss_rate", waymo_miss_per_sample(prep, hits), type_idx, prep.steps)


def av2_miss_rate(
    pred: Any, probs: Any, gt: Any, gt_valid: Any = None, *, k: int = 6,
    threshold_m: float = AV2_MISS_THRESHOLD_M, dt_s: float = DEFAULT_DT_S,
) -> MetricValue:
    """AV2 miss rate: FDE(k*) > ``threshold_m``; samples with an invalid final step skipped."""
    k = check_k(k)
    inputs = validate_inputs(pred, probs, gt, gt_valid)
    sel = select_av2(inputs, k)
    missed = np.where(sel.final_valid, (sel.min_fde > threshold_m).astype(np.float64), np.nan)
    return av2_metric("miss_rate", missed, sel, dt_s, inputs.future_len)


def missrate(
    pred: Any, probs: Any, gt: Any, gt_valid: Any = None, *, convention: str = "waymo",
    gt_heading: Any = None, current_velocity: Any = None, k: int = 6, object_type: Any = None,
    dt_s: float = DEFAULT_DT_S,
) -> MetricValue:
    """Miss rate under ``convention``: ``"waymo"`` (box; needs headings and velocity) or ``"av2"``."""
    check_convention(convention)
    if convention == "waymo":
        return waymo_miss_rate(
            pred, probs, gt, gt_valid, gt_heading, current_velocity,
            k=k, object_type=object_type, dt_s=dt_s,
        )
    return av2_miss_rate(pred, probs, gt, gt_valid, k=k, dt_s=dt_s)
