"""The full metric suite in one call, under a named convention, plus the paper's Perf Gain.

:func:`evaluate` computes the input views once (mode sorting, 2 Hz subsampling, k* selection)
and derives every metric from them. What each convention reports:

| field | ``"waymo"`` | ``"av2"`` |
|---|---|---|
| minADE / minFDE | independent minima at 3/5/8 s, per-type mean | ADE / FDE of k* (final step) |
| miss_rate | speed-scaled box | FDE(k*) > 2 m |
| mAP / soft_mAP | Waymo | Waymo's definition too (AV2 has none), at the Waymo times that fit |
| brier_minFDE | None (not a Waymo metric) | FDE(k*) + (1 − p_k*)² |

The Waymo box (miss rate, mAP) needs ``gt_heading`` and ``current_velocity``; without them those
fields are None and ``notes`` says why. Every result names its convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np

from apekit.errors import InvalidValueError
from apekit.metrics.av2 import av2_metric, select_av2
from apekit.metrics.inputs import (
    DEFAULT_DT_S,
    TrajectoryInputs,
    check_convention,
    check_k,
    object_type_index,
    validate_inputs,
)
from apekit.metrics.map_ap import map_from_hits, trajectory_codes
from apekit.metrics.miss_rate import (
    AV2_MISS_THRESHOLD_M,
    validate_miss_box_inputs,
    waymo_hits,
    waymo_miss_per_sample,
)
from apekit.metrics.result import MetricValue
from apekit.metrics.waymo import WaymoPrepared, prepare_waymo, waymo_ade_fde, waymo_metric
from apekit.typing import NDArrayInt

#: The fields of :class:`MetricResult`, in order.
METRIC_NAMES: Tuple[str, ...] = ("minADE", "minFDE", "miss_rate", "mAP", "soft_mAP", "brier_minFDE")


@dataclass(frozen=True)
class MetricResult:
    """Aggregate metrics of one evaluation.

    Attributes:
        convention: ``"waymo"`` or ``"av2"``: how every number below was computed.
        k: modes kept (Waymo: first min(K, k) by confidence; AV2: top-K).
        minADE, minFDE: metres. miss_rate: fraction in [0, 1]. mAP, soft_mAP: in [0, 1].
        brier_minFDE: metres (AV2 only). Each is None where not defined or not measurable.
        num_samples: N; num_modes: K given.
        counts: measurements behind each metric (``{"minADE": ..., ...}``).
        measurement_times_s: Waymo: the 3/5/8 s times that fit the horizon; AV2: the final time.
        notes: dropped measurement times, skipped samples, metrics left undefined and why.
        metrics: the full :class:`MetricValue` of each computed metric (per-sample arrays,
            per (type, time) breakdowns).
    """

    convention: str
    k: int
    minADE: Optional[float]
    minFDE: Optional[float]
    miss_rate: Optional[float]
    mAP: Optional[float]
    soft_mAP: Optional[float]
    brier_minFDE: Optional[float]
    num_samples: int
    num_modes: int
    counts: Mapping[str, int] = field(default_factory=dict)
    measurement_times_s: Tuple[float, ...] = ()
    notes: Tuple[str, ...] = ()
    metrics: Mapping[str, MetricValue] = field(default_factory=dict, repr=False)

    def as_dict(self) -> Dict[str, Any]:
        """JSON-able dict of the aggregates, counts, breakdowns and notes (no per-sample arrays)."""
        return {
            "convention": self.convention,
            "k": self.k,
            "minADE": self.minADE,
            "minFDE": self.minFDE,
            "miss_rate": self.miss_rate,
            "mAP": self.mAP,
            "soft_mAP": self.soft_mAP,
            "brier_minFDE": self.brier_minFDE,
            "num_samples": self.num_samples,
            "num_modes": self.num_modes,
            "counts": dict(self.counts),
            "measurement_times_s": list(self.measurement_times_s),
            "breakdown": {name: dict(m.breakdown) for name, m in self.metrics.items() if m.breakdown},
            "notes": list(self.notes),
        }


def _displacement_metrics(
    convention: str, inputs: TrajectoryInputs, prep: Optional[WaymoPrepared], type_idx: NDArrayInt,
    k: int, dt_s: float,
) -> Tuple[Dict[str, MetricValue], Tuple[str, ...]]:
    """minADE, minFDE (and for av2 miss rate, brier-minFDE) of ``convention``, with notes."""
    if convention == "waymo":
        ade, fde = waymo_ade_fde(prep)
        metrics = {"minADE": waymo_metric("minADE", ade, type_idx, prep.steps),
                   "minFDE": waymo_metric("minFDE", fde, type_idx, prep.steps)}
        return metrics, ("brier_minFDE: not a Waymo metric (use convention='av2')",)
    sel = select_av2(inputs, k)
    F = inputs.future_len
    missed = np.where(sel.final_valid, (sel.min_fde > AV2_MISS_THRESHOLD_M).astype(np.float64), np.nan)
    metrics = {"minADE": av2_metric("minADE", sel.min_ade, sel, dt_s, F),
               "minFDE": av2_metric("minFDE", sel.min_fde, sel, dt_s, F),
               "miss_rate": av2_metric("miss_rate", missed, sel, dt_s, F),
               "brier_minFDE": av2_metric("brier_minFDE", sel.brier_min_fde, sel, dt_s, F)}
    return metrics, ()


def _box_metrics(
    convention: str, inputs: TrajectoryInputs, prep: WaymoPrepared, type_idx: NDArrayInt,
    gt_heading: Any, current_velocity: Any, trajectory_type: Any, classify: Dict[str, Any],
) -> Tuple[Dict[str, MetricValue], Tuple[str, ...]]:
    """Waymo's miss rate (waymo only), mAP and Soft mAP from one hit test, with notes."""
    heading, speed = validate_miss_box_inputs(inputs, gt_heading, current_velocity)
    hits = waymo_hits(prep, heading, speed)
    metrics: Dict[str, MetricValue] = {}
    if convention == "waymo":
        per_sample = waymo_miss_per_sample(prep, hits)
        metrics["miss_rate"] = waymo_metric("miss_rate", per_sample, type_idx, prep.steps)
    codes = trajectory_codes(inputs, heading, current_velocity, trajectory_type, **classify)
    metrics["mAP"], metrics["soft_mAP"] = map_from_hits(prep, hits, codes, type_idx)
    if convention == "waymo":
        return metrics, ()
    times = ", ".join(f"{t:g}" for t in prep.steps.measurement_times_s) or "none"
    return metrics, (f"mAP, soft_mAP: Waymo's definition (AV2 defines none), at {times} s",)


def _missing_box_note(convention: str, gt_heading: Any, current_velocity: Any) -> str:
    missing = [n for n, v in (("gt_heading", gt_heading), ("current_velocity", current_velocity)) if v is None]
    what = "mAP, soft_mAP" if convention == "av2" else "miss_rate, mAP, soft_mAP"
    return f"{what}: not computed, Waymo's miss box needs {' and '.join(missing)}"


def evaluate(
    pred: Any, probs: Any, gt: Any, gt_valid: Any = None, *, convention: str = "waymo", k: int = 6,
    gt_heading: Any = None, current_velocity: Any = None, object_type: Any = None,
    trajectory_type: Any = None, current_xy: Any = None, current_heading: Any = None,
    gt_velocity: Any = None, type_rules: str = "current", dt_s: float = DEFAULT_DT_S,
) -> MetricResult:
    """Every metric of ``convention`` for ``N`` samples.

    Args:
        pred: ``[N, K, F, 2]`` predicted x, y (metres; extra columns ignored).
        probs: ``[N, K]`` confidences (AV2: probabilities in [0, 1], renormalised after top-K).
        gt: ``[N, F, 2]`` ground-truth x, y (metres; extra columns ignored), same frame.
        gt_valid: ``[N, F]`` validity (None: all valid). convention: ``"waymo"`` or ``"av2"``.
        k: modes kept.
        gt_heading: ``[N, F]`` ground-truth headings (radians) for Waymo's box.
        current_velocity: ``[N, 2]`` current velocity (m/s) for the speed scale.
        object_type: ``[N]`` UniTraj type codes (1 vehicle, 2 pedestrian, 3 cyclist); None:
            all vehicles. Waymo aggregates per type; other codes are left out of its means.
        trajectory_type: ``[N]`` mAP bucket codes 0–7 / −1; None classifies the ground truth
            with ``type_rules`` (``"current"`` / ``"legacy"``) from the current state at
            ``current_xy`` / ``current_heading`` (default (0, 0) and 0: the centre-agent frame)
            and ``gt_velocity`` ``[N, F, 2]`` (None: end speed estimated from positions).
        dt_s: step length (future step 0 is t + dt_s).

    Raises:
        InvalidValueError: wrong shapes, non-finite values, an unknown convention.
    """
    check_convention(convention)
    k = check_k(k)
    inputs = validate_inputs(pred, probs, gt, gt_valid)
    type_idx, _ = object_type_index(object_type, inputs.num_samples)
    have_box = gt_heading is not None and current_velocity is not None
    prep = prepare_waymo(inputs, k, dt_s) if convention == "waymo" or have_box else None
    metrics, notes = _displacement_metrics(convention, inputs, prep, type_idx, k, dt_s)
    if have_box:
        classify = dict(current_xy=current_xy, current_heading=current_heading,
                        gt_velocity=gt_velocity, rules=type_rules, dt_s=dt_s)
        box, box_notes = _box_metrics(convention, inputs, prep, type_idx, gt_heading,
                                      current_velocity, trajectory_type, classify)
        metrics.update(box)
        notes += box_notes
    else:
        notes += (_missing_box_note(convention, gt_heading, current_velocity),)
    notes += tuple(f"{name}: {n}" for name in METRIC_NAMES if name in metrics for n in metrics[name].notes)
    values = {name: metrics[name].value if name in metrics else None for name in METRIC_NAMES}
    return MetricResult(
        convention=convention, k=k, **values, num_samples=inputs.num_samples,
        num_modes=inputs.num_modes, counts={name: m.count for name, m in metrics.items()},
        measurement_times_s=metrics["minADE"].measurement_times_s, notes=notes, metrics=metrics,
    )


def perf_gain(metric_proposed: Any, metric_baseline: Any, *, higher_is_better: bool = False) -> Any:
    """The paper's Performance Gain in percent: ``100 · (1 − proposed / baseline)``.

    Positive means the proposed method is better for a lower-is-better metric (minADE, minFDE,
    miss rate). For a higher-is-better metric (mAP) pass ``higher_is_better=True`` to get
    ``100 · (proposed / baseline − 1)`` instead. Scalars or arrays (element-wise).

    Raises:
        InvalidValueError: a zero or non-finite baseline, or a non-finite proposed value.
    """
    p = np.asarray(metric_proposed, dtype=np.float64)
    b = np.asarray(metric_baseline, dtype=np.float64)
    if not np.isfinite(b).all() or (b == 0).any():
        raise InvalidValueError("baseline metric must be finite and non-zero", field="metric_baseline")
    if not np.isfinite(p).all():
        raise InvalidValueError("proposed metric must be finite", field="metric_proposed")
    ratio = p / b
    gain = 100.0 * (ratio - 1.0) if higher_is_better else 100.0 * (1.0 - ratio)
    return float(gain) if gain.ndim == 0 else gain
