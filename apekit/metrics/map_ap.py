"""Waymo mAP and Soft mAP (``../shared/specs/motion-metrics.md`` §3), vectorised.

Per sample and measurement time (skipped where the ground truth is invalid at τ(s)), the kept
modes (first min(K, 6) by confidence) are hit-tested with Waymo's miss box and go, as
(confidence, label) samples, to the bucket of the sample's trajectory type. mAP: the first hit is
a true positive, every other mode a false positive; Soft mAP: later hits are dropped instead.
Each measured sample adds 1 to its bucket's ground-truth count. AP per (type, time, bucket):
all-points interpolation, ties ranked false positives first. mAP(type, time) is the mean AP over
buckets with a sample (0 if none); the value is the mean over (type, time) pairs whose type
occurs; None when nothing was measured (every step invalid). Details: ``docs/metrics.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Tuple

import numpy as np

from apekit.data.trajectory_type import NUM_TRAJECTORY_TYPES, classify_trajectory, map_bucket
from apekit.errors import InvalidValueError
from apekit.metrics.bucket_ap import SortedColumns, blocked_average_precision
from apekit.metrics.inputs import (
    DEFAULT_DT_S,
    WAYMO_OBJECT_TYPES,
    TrajectoryInputs,
    check_k,
    object_type_index,
    to_numpy,
    validate_inputs,
)
from apekit.metrics.miss_rate import validate_miss_box_inputs, waymo_hits
from apekit.metrics.result import MetricValue
from apekit.metrics.waymo import WaymoPrepared, WaymoSteps, prepare_waymo
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


# --------------------------------------------------------------------------------------------
# mAP from hit tests
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _MapSamples:
    """The eligible (sample, mode) pairs sorted by (group, confidence descending), as rows of
    measurement steps: what both mAP variants need."""

    cols: SortedColumns
    measured: NDArrayBool  # [S, M]
    hit: NDArrayBool  # [S, M]
    first_hit: NDArrayBool  # [S, M]
    n_gt: NDArrayFloat  # [S, G]


def _map_samples(confidences: NDArrayFloat, hits: NDArrayBool, measured: NDArrayBool,
                 group: NDArrayInt, num_groups: int) -> _MapSamples:
    N, K = confidences.shape
    S = measured.shape[1]
    # Modes by descending confidence (stable), then the first hit of each sample and step.
    if K > 1 and not (confidences[:, 1:] <= confidences[:, :-1]).all():
        rank = np.argsort(-confidences, axis=1, kind="stable")
        confidences = np.take_along_axis(confidences, rank, axis=1)
        hits = np.take_along_axis(hits, rank[:, :, None], axis=1)
    first_hit = hits & (np.cumsum(hits, axis=1) == 1)
    # One step-independent sort of the eligible (sample, mode) pairs by (group, -confidence):
    # any sort by confidence, then a stable (radix) sort by the small group id.
    flat_group = np.repeat(group, K)
    elig = np.flatnonzero(flat_group >= 0)
    conf = confidences.reshape(-1)[elig]
    o1 = np.argsort(-conf)
    o12 = o1[np.argsort(flat_group[elig][o1].astype(np.int16), kind="stable")]
    order = elig[o12]
    cols = SortedColumns.from_sorted(flat_group[order], conf[o12])

    def rows(a: np.ndarray) -> np.ndarray:  # [N * K, S] -> [S, M] in the sorted order
        return np.ascontiguousarray(np.take(a, order, axis=0).T)

    n_gt = np.zeros((S, num_groups))
    m_obj = measured & (group >= 0)[:, None]
    if m_obj.any():
        key = (np.arange(S)[None, :] * num_groups + group[:, None])[m_obj]
        n_gt = np.bincount(key, minlength=S * num_groups).astype(np.float64).reshape(S, num_groups)
    meas = np.ascontiguousarray(np.take(measured, order // K, axis=0).T)
    return _MapSamples(cols, meas, rows(hits.reshape(N * K, S)), rows(first_hit.reshape(N * K, S)), n_gt)


def _map_value(samples: _MapSamples, soft: bool, present: NDArrayBool, steps: WaymoSteps,
               notes: Tuple[str, ...]) -> MetricValue:
    """One variant (mAP or Soft mAP) from the sorted samples."""
    S, T = samples.n_gt.shape[0], present.shape[0]
    B = NUM_TRAJECTORY_TYPES
    keep = samples.measured & ~(samples.hit & ~samples.first_hit) if soft else samples.measured
    ap, n_samp = blocked_average_precision(keep, samples.first_hit, samples.cols, samples.n_gt)
    ap = ap.reshape(S, T, B)
    has = n_samp.reshape(S, T, B) > 0
    nb = has.sum(axis=2)
    per_ts = np.where(nb > 0, (ap * has).sum(axis=2) / np.maximum(nb, 1), 0.0)  # [S, T]
    # every (type, time) pair whose type occurs counts (0 where it has no sample), unless
    # nothing at all was measured: then there is no mAP (None), not a 0.0
    use = np.broadcast_to(present[None, :], (S, T)) if samples.n_gt.any() else np.zeros((S, T), bool)
    value: Optional[float] = float(per_ts[use].mean()) if use.any() else None
    names = tuple(WAYMO_OBJECT_TYPES.values())
    breakdown = {
        f"{names[t]}@{steps.measurement_times_s[s]:g}s": float(per_ts[s, t])
        for t, s in zip(*np.nonzero(use.T))
    }
    return MetricValue(
        name="soft_mAP" if soft else "mAP", convention="waymo", value=value,
        per_sample=np.zeros(0), count=int(samples.n_gt.sum()),
        measurement_times_s=steps.measurement_times_s, breakdown=breakdown, notes=notes,
    )


def waymo_map_from_hits(
    confidences: NDArrayFloat,
    hits: NDArrayBool,
    measured: NDArrayBool,
    bucket: NDArrayInt,
    type_idx: NDArrayInt,
    steps: WaymoSteps,
) -> Tuple[MetricValue, MetricValue]:
    """mAP and Soft mAP from per-mode hit tests.

    Args:
        confidences: ``[N, K']`` raw confidences of the kept modes (any mode order).
        hits: ``[N, K', S]`` miss-box hits in the same mode order.
        measured: ``[N, S]`` True where the ground truth is valid at τ(s).
        bucket: ``[N]`` mAP bucket 0–7 (right U-turns already binned), −1 to leave out.
        type_idx: ``[N]`` Waymo type column 0–2, −1 to leave out.
        steps: the measurement steps (names the breakdown).

    Returns:
        (mAP, Soft mAP) as :class:`MetricValue` (``per_sample`` empty: AP is not per sample;
        ``value`` None when no classified sample was measured at any time).
    """
    T, B = len(WAYMO_OBJECT_TYPES), NUM_TRAJECTORY_TYPES
    eligible = (type_idx >= 0) & (bucket >= 0)
    group = np.where(eligible, type_idx * B + bucket, -1)
    samples = _map_samples(confidences, hits, measured, group, T * B)
    present = np.zeros(T, dtype=bool)
    present[np.unique(type_idx[type_idx >= 0])] = True
    notes = steps.notes()
    n_unclassified = int(((bucket < 0) & (type_idx >= 0)).sum())
    if n_unclassified:
        notes += (f"{n_unclassified} sample(s) with an unclassifiable trajectory type left out",)
    if not samples.n_gt.any() and present.any():
        notes += ("no classified sample measured at any time (ground truth invalid there): no mAP",)
    return (_map_value(samples, False, present, steps, notes),
            _map_value(samples, True, present, steps, notes))


def check_trajectory_type(trajectory_type: Any, n: int) -> NDArrayInt:
    """``[N]`` codes −1..7 as int64, or :class:`InvalidValueError`."""
    t = to_numpy(trajectory_type)
    if t.shape != (n,):
        raise InvalidValueError(
            f"trajectory_type must have shape [N] = [{n}], got {list(t.shape)}", field="trajectory_type"
        )
    t = t.astype(np.int64)
    bad = (t < -1) | (t >= NUM_TRAJECTORY_TYPES)
    if bad.any():
        raise InvalidValueError(
            f"trajectory_type codes must be in -1..7, got {int(t[bad][0])}", field="trajectory_type"
        )
    return t


def trajectory_codes(
    inputs: TrajectoryInputs, gt_heading: NDArrayFloat, current_velocity: Any, trajectory_type: Any,
    *, current_xy: Any = None, current_heading: Any = None, gt_velocity: Any = None,
    rules: str = "current", dt_s: float = DEFAULT_DT_S,
) -> NDArrayInt:
    """``[N]`` trajectory-type codes: ``trajectory_type`` checked, or (None) the ground truth
    classified with ``rules`` (:func:`~apekit.data.trajectory_type.classify_trajectory`)."""
    if trajectory_type is not None:
        return check_trajectory_type(trajectory_type, inputs.num_samples)
    return classify_trajectory(
        inputs.gt, inputs.valid, gt_heading, current_velocity, current_xy=current_xy,
        current_heading=current_heading, gt_velocity=gt_velocity, rules=rules, dt_s=dt_s,
    )


def map_from_hits(prep: WaymoPrepared, hits: NDArrayBool, codes: NDArrayInt,
                  type_idx: NDArrayInt) -> Tuple[MetricValue, MetricValue]:
    """:func:`waymo_map_from_hits` on a :class:`WaymoPrepared` view and trajectory-type codes."""
    measured = prep.valid[:, prep.steps.measurement_points]
    return waymo_map_from_hits(prep.confidences, hits, measured, map_bucket(codes), type_idx, prep.steps)


def mean_average_precision(
    pred: Any, probs: Any, gt: Any, gt_valid: Any, gt_heading: Any, current_velocity: Any, *,
    trajectory_type: Any = None, object_type: Any = None, k: int = 6, rules: str = "current",
    current_xy: Any = None, current_heading: Any = None, gt_velocity: Any = None,
    dt_s: float = DEFAULT_DT_S,
) -> Tuple[MetricValue, MetricValue]:
    """Waymo mAP and Soft mAP.

    Args:
        pred: ``[N, K, F, 2]`` metres; probs: ``[N, K]`` raw confidences.
        gt: ``[N, F, 2]``; gt_valid: ``[N, F]`` (None: all valid); gt_heading: ``[N, F]`` rad.
        current_velocity: ``[N, 2]`` m/s (speed scale and start speed of the classifier).
        trajectory_type: ``[N]`` codes 0–7 / −1 (e.g. a batch's ``trajectory_type``); None
            classifies the ground truth with ``rules`` (see :func:`classify_trajectory`, which
            also takes ``current_xy``, ``current_heading`` and ``gt_velocity``).
        object_type: ``[N]`` UniTraj codes (None: all vehicles).

    Returns:
        (mAP, Soft mAP) :class:`MetricValue` pair.
    """
    k = check_k(k)
    inputs = validate_inputs(pred, probs, gt, gt_valid)
    heading, speed = validate_miss_box_inputs(inputs, gt_heading, current_velocity)
    type_idx, _ = object_type_index(object_type, inputs.num_samples)
    codes = trajectory_codes(inputs, heading, current_velocity, trajectory_type, current_xy=current_xy,
                             current_heading=current_heading, gt_velocity=gt_velocity, rules=rules, dt_s=dt_s)
    prep = prepare_waymo(inputs, k, dt_s)
    return map_from_hits(prep, waymo_hits(prep, heading, speed), codes, type_idx)
