"""Waymo's average precision of buckets of (confidence, label) samples, vectorised.

AP = Σ (r_i − r_{i−1}) · max_{j ≥ i} precision_j over the samples sorted by confidence
(descending; ties rank false positives first), r_0 = 0 (all-points interpolation; unmatched
ground truths keep recall below 1). :func:`average_precision` is one bucket;
:func:`blocked_average_precision` many (step, bucket) pairs at once, as mAP needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Tuple

import numpy as np

from apekit.errors import InvalidValueError
from apekit.metrics.inputs import to_numpy
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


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
