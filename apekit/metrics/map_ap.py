"""Waymo mAP and Soft mAP (``../shared/specs/motion-metrics.md`` §3), vectorised.

Per sample and measurement time (skipped where the ground truth is invalid at τ(s)), the kept
modes (first min(K, 6) by confidence) are hit-tested with Waymo's miss box. Samples
(confidence, label) go to the bucket of the sample's trajectory type:

- mAP: the first hit is a true positive, every other mode a false positive (later hits too);
- Soft mAP: the first hit is a true positive, later hits are dropped, non-hits are false positives.

Each measured sample adds 1 to its bucket's ground-truth count. Confidences are raw, pooled over
all samples of an object type. AP per (type, time, bucket): sort by confidence descending (ties:
false positives first); AP = Σ (r_i − r_{i−1}) · max_{j≥i} p_j (all-points interpolation,
r_0 = 0). mAP(type, time) is the mean AP over buckets with at least one sample (0 if none);
the reported value is the mean over (type, time) pairs whose type occurs in the input.

Right U-turns (code 4) are binned with right turns (5), as Waymo's metric does. Samples whose
type is unclassifiable (−1) or whose object type Waymo does not score are left out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Tuple

import numpy as np

from apekit.errors import InvalidValueError
from apekit.metrics.displacement import (
    DEFAULT_DT_S,
    WAYMO_OBJECT_TYPES,
    MetricValue,
    WaymoSteps,
    check_k,
    object_type_index,
    prepare_waymo,
    to_numpy,
    validate_inputs,
)
from apekit.metrics.miss_rate import validate_miss_box_inputs, waymo_hits
from apekit.metrics.trajectory_type import NUM_TRAJECTORY_TYPES, classify_trajectory, map_bucket
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


# --------------------------------------------------------------------------------------------
# Average precision
# --------------------------------------------------------------------------------------------
def _segment_starts(keys: np.ndarray) -> NDArrayBool:
    """True where a new run of equal consecutive ``keys`` starts."""
    start = np.empty(keys.shape[0], dtype=bool)
    if keys.shape[0]:
        start[0] = True
        np.not_equal(keys[1:], keys[:-1], out=start[1:])
    return start


def _segment_positions(keys: np.ndarray) -> Tuple[NDArrayInt, NDArrayInt, NDArrayInt]:
    """For consecutive runs of equal ``keys``: (run index, position in run, run length), each [T]."""
    start = _segment_starts(keys)
    first = np.flatnonzero(start)
    idx = np.cumsum(start) - 1
    length = np.diff(np.append(first, keys.shape[0]))
    return idx, np.arange(keys.shape[0]) - first[idx], length[idx]


@dataclass(frozen=True)
class SortedColumns:
    """Structure of sample columns sorted by (group, confidence descending).

    Attributes:
        block_first: ``[B]`` first column of each group's block (``block_first[0] == 0``).
        block_group: ``[B]`` group id of each block (distinct).
        block_of: ``[M]`` block index of each column.
        run_of: ``[M]`` index of each column's run of equal (group, confidence), or None when
            there are no ties; run_last: ``[M]`` last column of that run (None without ties).
    """

    block_first: NDArrayInt
    block_group: NDArrayInt
    block_of: NDArrayInt
    run_of: Optional[NDArrayInt]
    run_last: Optional[NDArrayInt]

    @property
    def num_columns(self) -> int:
        return int(self.block_of.shape[0])

    @classmethod
    def from_sorted(cls, group: np.ndarray, confidence: np.ndarray) -> "SortedColumns":
        gstart = _segment_starts(group)
        block_first = np.flatnonzero(gstart)
        rstart = gstart | _segment_starts(confidence)
        block_of = np.cumsum(gstart) - 1
        if rstart.all():
            return cls(block_first, group[block_first], block_of, None, None)
        run_first = np.flatnonzero(rstart)
        run_of = np.cumsum(rstart) - 1
        run_last = (np.append(run_first[1:], group.shape[0]) - 1)[run_of]
        return cls(block_first, group[block_first], block_of, run_of, run_last)


def blocked_average_precision(
    keep: NDArrayBool, is_tp: NDArrayBool, cols: SortedColumns, n_gt: NDArrayFloat
) -> Tuple[NDArrayFloat, NDArrayInt]:
    """AP of many (row, group) buckets at once; samples pre-sorted, work on true positives only.

    The ``M`` sample columns are sorted by (group, confidence descending) once (``cols``);
    each of the ``S`` rows (measurement steps) keeps its own subset with its own labels.

    Recall only moves at true positives, and the best precision at or after a true positive is
    reached at a true positive, so AP = Σ_TP max_{TP j >= i} precision_j / n_gt: only the rank
    of each true positive among the kept samples of its bucket is needed. Ties (equal
    confidence) rank false positives first, i.e. a run's true positives take its last ranks.

    Args:
        keep: ``[S, M]`` True where a sample is part of row s.
        is_tp: ``[S, M]`` labels (a subset of ``keep``).
        cols: the column structure.
        n_gt: ``[S, G]`` ground-truth counts (>= the true positives of each bucket).

    Returns:
        (``[S, G]`` AP, 0 where a bucket has no sample; ``[S, G]`` samples per bucket).
    """
    S, M = keep.shape
    G = n_gt.shape[1]
    ap = np.zeros((S, G))
    n_samples = np.zeros((S, G), dtype=np.int64)
    if M == 0 or S == 0:
        return ap, n_samples
    kcum = np.cumsum(keep, axis=1, dtype=np.int32)  # kept samples up to and including column i
    kpad = np.concatenate([np.zeros((S, 1), np.int32), kcum], axis=1)
    block_end = np.append(cols.block_first[1:], M)
    before = kpad[:, cols.block_first]  # [S, B] kept samples before each block
    n_samples[:, cols.block_group] = kpad[:, block_end] - before
    s_t, i_t = np.nonzero(is_tp)  # row-major: by row, then column (= bucket, confidence)
    if s_t.size == 0:
        return ap, n_samples
    b_t = cols.block_of[i_t]
    if cols.run_of is None:
        rank = kcum[s_t, i_t] - before[s_t, b_t]
    else:
        _, pos, length = _segment_positions(s_t * M + cols.run_of[i_t])
        rank = kcum[s_t, cols.run_last[i_t]] - before[s_t, b_t] - (length - 1 - pos)
    seg, pos, _ = _segment_positions(s_t * cols.block_first.shape[0] + b_t)
    ctp = pos + 1
    g_t = cols.block_group[b_t]
    ngt = n_gt[s_t, g_t]
    if (ctp > ngt).any():
        raise InvalidValueError(
            "ground-truth count is smaller than the number of true positives", field="n_gt"
        )
    precision = ctp / rank
    # max over later true positives of the same bucket: one running max over the reversed list,
    # each bucket offset above everything after it (precision is in [0, 1]).
    offset = 2.0 * (seg[-1] - seg)[::-1]
    smax = (np.maximum.accumulate(precision[::-1] + offset) - offset)[::-1]
    seg_first = np.flatnonzero(_segment_starts(seg))
    area = np.add.reduceat(smax / ngt, seg_first)
    ap[s_t[seg_first], g_t[seg_first]] = area
    return ap, n_samples


def sorted_average_precision(
    group: NDArrayInt, tie_run: NDArrayInt, is_tp: NDArrayBool, n_gt: NDArrayFloat
) -> Tuple[NDArrayFloat, NDArrayInt]:
    """AP of many groups at once from samples already sorted by (group, confidence descending).

    Args:
        group: ``[M]`` group id of each sample, non-decreasing.
        tie_run: ``[M]`` id of each sample's run of equal (group, confidence), non-decreasing;
            inside a run false positives are ranked before true positives (the order of the
            labels inside a run does not matter).
        is_tp: ``[M]`` labels.
        n_gt: ``[G]`` ground-truth count of each group (> 0 wherever a group has samples).

    Returns:
        (``[G]`` AP, 0 for a group without samples; ``[G]`` number of samples per group).
    """
    group = np.asarray(group)
    M = group.shape[0]
    if M == 0:
        return np.zeros(n_gt.shape[0]), np.zeros(n_gt.shape[0], dtype=np.int64)
    cols = SortedColumns.from_sorted(group, np.asarray(tie_run))
    ap, n = blocked_average_precision(
        np.ones((1, M), bool), np.asarray(is_tp, bool)[None], cols, np.asarray(n_gt, np.float64)[None]
    )
    return ap[0], n[0]


def average_precision(confidences: Any, is_tp: Any, n_gt: int) -> float:
    """Waymo's AP of one bucket: all-points interpolation, ties ranked false positives first.

    Args:
        confidences: ``[M]`` raw confidences of the samples.
        is_tp: ``[M]`` bool labels.
        n_gt: number of ground truths (>= the number of true positives); recall is TP / n_gt.

    Returns:
        AP in [0, 1]; 0.0 without samples.
    """
    c = np.asarray(to_numpy(confidences), dtype=np.float64).reshape(-1)
    t = np.asarray(to_numpy(is_tp)).astype(bool).reshape(-1)
    if c.shape != t.shape:
        raise InvalidValueError(
            f"confidences {list(c.shape)} and is_tp {list(t.shape)} differ in length", field="is_tp"
        )
    if not np.isfinite(c).all():
        raise InvalidValueError("confidences has non-finite values", field="confidences")
    if c.size == 0:
        return 0.0
    if int(n_gt) < int(t.sum()) or n_gt <= 0:
        raise InvalidValueError(
            f"n_gt={n_gt} is smaller than the number of true positives ({int(t.sum())})", field="n_gt"
        )
    order = np.argsort(-c, kind="stable")
    cs = c[order]
    run = np.cumsum(_segment_starts(cs)) - 1
    ap, _ = sorted_average_precision(
        np.zeros(c.size, dtype=np.int64), run, t[order], np.array([float(n_gt)])
    )
    return float(ap[0])


# --------------------------------------------------------------------------------------------
# mAP from hit tests
# --------------------------------------------------------------------------------------------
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
        (mAP, Soft mAP) as :class:`MetricValue` (``per_sample`` empty: AP is not per sample).
    """
    N, K = confidences.shape
    S = measured.shape[1]
    T, B = len(WAYMO_OBJECT_TYPES), NUM_TRAJECTORY_TYPES
    G0 = T * B
    # Modes by descending confidence (stable), then the first hit of each sample and step.
    if K > 1 and not (confidences[:, 1:] <= confidences[:, :-1]).all():
        rank = np.argsort(-confidences, axis=1, kind="stable")
        confidences = np.take_along_axis(confidences, rank, axis=1)
        hits = np.take_along_axis(hits, rank[:, :, None], axis=1)
    first_hit = hits & (np.cumsum(hits, axis=1) == 1)
    eligible = (type_idx >= 0) & (bucket >= 0)
    obj_group = np.where(eligible, type_idx * B + bucket, -1)

    # One step-independent sort of the eligible (sample, mode) pairs by (group, -confidence):
    # any sort by confidence, then a stable (radix) sort by the small group id.
    flat_group = np.repeat(obj_group, K)
    elig = np.flatnonzero(flat_group >= 0)
    conf = confidences.reshape(-1)[elig]
    o1 = np.argsort(-conf)
    o12 = o1[np.argsort(flat_group[elig][o1].astype(np.int16), kind="stable")]
    order = elig[o12]
    grp = flat_group[order]
    conf = conf[o12]
    cols = SortedColumns.from_sorted(grp, conf)

    # Rows = measurement steps, columns = the sorted (sample, mode) pairs.
    meas_s = np.ascontiguousarray(np.take(measured, order // K, axis=0).T)
    hit_s = np.ascontiguousarray(np.take(hits.reshape(N * K, S), order, axis=0).T)
    first_s = np.ascontiguousarray(np.take(first_hit.reshape(N * K, S), order, axis=0).T)

    n_gt = np.zeros((S, G0))
    m_obj = measured & eligible[:, None]
    if m_obj.any():
        key = (np.arange(S)[None, :] * G0 + obj_group[:, None])[m_obj]
        n_gt = np.bincount(key, minlength=S * G0).astype(np.float64).reshape(S, G0)

    present = np.zeros(T, dtype=bool)
    present[np.unique(type_idx[type_idx >= 0])] = True
    names = tuple(WAYMO_OBJECT_TYPES.values())

    results = []
    for soft in (False, True):  # two variants, not a loop over samples or steps
        keep = meas_s & ~(hit_s & ~first_s) if soft else meas_s
        ap, n_samp = blocked_average_precision(keep, first_s, cols, n_gt)
        ap = ap.reshape(S, T, B)
        has = n_samp.reshape(S, T, B) > 0
        nb = has.sum(axis=2)
        per_ts = np.where(nb > 0, (ap * has).sum(axis=2) / np.maximum(nb, 1), 0.0)  # [S, T]
        use = np.broadcast_to(present[None, :], (S, T)) if S else np.zeros((0, T), bool)
        value: Optional[float] = float(per_ts[use].mean()) if use.any() else None
        breakdown = {
            f"{names[t]}@{steps.measurement_times_s[s]:g}s": float(per_ts[s, t])
            for t, s in zip(*np.nonzero(use.T))
        }
        notes = steps.notes()
        n_unclassified = int(((bucket < 0) & (type_idx >= 0)).sum())
        if n_unclassified:
            notes += (f"{n_unclassified} sample(s) with an unclassifiable trajectory type left out",)
        results.append(
            MetricValue(
                name="soft_mAP" if soft else "mAP",
                convention="waymo",
                value=value,
                per_sample=np.zeros(0),
                count=int(n_gt.sum()),
                measurement_times_s=steps.measurement_times_s,
                breakdown=breakdown,
                notes=notes,
            )
        )
    return results[0], results[1]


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
    if trajectory_type is None:
        codes = classify_trajectory(
            inputs.gt, inputs.valid, heading, current_velocity, current_xy=current_xy,
            current_heading=current_heading, gt_velocity=gt_velocity, rules=rules, dt_s=dt_s,
        )
    else:
        codes = check_trajectory_type(trajectory_type, inputs.num_samples)
    prep = prepare_waymo(inputs, k, dt_s)
    hits = waymo_hits(prep, heading, speed)
    measured = prep.valid[:, prep.steps.measurement_points]
    return waymo_map_from_hits(prep.confidences, hits, measured, map_bucket(codes), type_idx, prep.steps)
