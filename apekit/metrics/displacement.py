"""Per-mode ADE / FDE and their per-sample minima (UniTraj's convention), numpy.

The definitions, shared with the torch twin :mod:`apekit.metrics.torch_displacement` (same
function names, tested against each other):

- ADE of a mode: mean L2 error (metres) over the steps where the ground truth is valid; invalid
  steps leave both the sum and the count (their ground truth may hold anything, NaN included).
- FDE of a mode: L2 error at the sample's *last valid* step (with every step valid: the final
  step, AV2's ``compute_fde``).
- min_ade / min_fde: the smallest over the modes, each chosen on its own.
- **A sample with no valid step gets NaN** (ADE, FDE and the minima), in both backends; callers
  that rank or average drop such samples (``np.isfinite`` / ``valid.any(axis=1)``).

Horizon ``h`` (:func:`min_ade_fde_at_horizons`) means the first ``h`` steps only: exactly the
functions above applied to ``pred[..., :h, :]``, ``gt[:, :h]``, ``valid[:, :h]``.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Tuple

import numpy as np

from apekit.errors import InvalidValueError
from apekit.metrics.inputs import validate_positions
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


# --------------------------------------------------------------------------------------------
# Array-level core (no input checks; also used by the Waymo and AV2 conventions)
# --------------------------------------------------------------------------------------------
def check_horizons(horizons: Optional[Sequence[int]], future_len: int) -> NDArrayInt:
    """``[H]`` horizons as int64 (None: the whole future), each in ``1..future_len``."""
    if horizons is None:
        return np.array([future_len], dtype=np.int64)
    h = np.asarray(horizons).reshape(-1)
    if h.size and not np.issubdtype(h.dtype, np.integer):
        if not np.all(h == np.round(h)):
            raise InvalidValueError(f"horizons must be whole steps, got {h.tolist()}", field="horizons")
    h = h.astype(np.int64)
    if h.size and (h.min() < 1 or h.max() > future_len):
        raise InvalidValueError(
            f"horizons must lie in 1..{future_len} (the future length), got {h.tolist()}",
            field="horizons",
        )
    return h


def ade_at_horizons(dist: NDArrayFloat, valid: NDArrayBool, horizons: Optional[Sequence[int]] = None) -> NDArrayFloat:
    """``[N, K, H]`` ADE of every mode over the valid steps among the first ``h`` (float64).

    Args:
        dist: ``[N, K, F]`` L2 errors (any value at invalid steps). valid: ``[N, F]`` bool.
        horizons: ``H`` step counts in ``1..F``; None: ``[F]`` (the whole future).

    NaN where no step up to ``h`` is valid. The sums are one matrix product with a 0/1
    ``[F, H]`` "step t counts for horizon h" matrix, in the dtype of ``dist``.
    """
    h = check_horizons(horizons, dist.shape[-1])
    N, K, F = dist.shape
    masked = np.where(valid[:, None, :], dist, 0.0)  # np.where: dist may be NaN where invalid
    upto = (np.arange(F)[:, None] < h[None, :]).astype(masked.dtype)  # [F, H]
    sums = (masked.reshape(N * K, F) @ upto).reshape(N, K, h.size).astype(np.float64)
    count = valid.astype(np.float64) @ upto.astype(np.float64)  # [N, H], shared by the modes
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count[:, None, :] > 0, sums / count[:, None, :], np.nan)


def last_valid_index(valid: NDArrayBool) -> NDArrayInt:
    """``[N, F]``: entry ``t`` is the last valid step ``<= t`` of each sample, −1 if none."""
    steps = np.arange(valid.shape[-1], dtype=np.int64)
    return np.maximum.accumulate(np.where(valid, steps, -1), axis=-1)


def fde_at_horizons(dist: NDArrayFloat, valid: NDArrayBool, horizons: Optional[Sequence[int]] = None) -> NDArrayFloat:
    """``[N, K, H]`` error of every mode at the last valid step among the first ``h`` (float64).

    Same arguments as :func:`ade_at_horizons`; NaN where no step up to ``h`` is valid.
    """
    h = check_horizons(horizons, dist.shape[-1])
    last = last_valid_index(valid)[:, h - 1]  # [N, H]
    at = np.take_along_axis(dist, np.maximum(last, 0)[:, None, :], axis=-1)  # [N, K, H]
    return np.where(last[:, None, :] >= 0, at.astype(np.float64), np.nan)


# --------------------------------------------------------------------------------------------
# Public functions (validated inputs; torch tensors accepted and converted)
# --------------------------------------------------------------------------------------------
def mode_errors(pred: Any, gt: Any, valid: Any = None) -> Tuple[NDArrayFloat, NDArrayBool]:
    """``([N, K, F] L2 errors, [N, F] validity)`` after the shared input checks.

    Args:
        pred: ``[N, K, F, 2]`` metres (extra columns ignored); gt: ``[N, F, 2]``;
            valid: ``[N, F]`` bool or 0/1 (None: all valid).
    """
    p, g, v = validate_positions(pred, gt, valid)
    with np.errstate(over="ignore"):  # only ground truth at invalid steps can be that large
        diff = p - g[:, None]
        return np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2), v


def ade_per_mode(pred: Any, gt: Any, valid: Any = None) -> NDArrayFloat:
    """``[N, K]`` ADE of every mode over the valid steps (NaN for a sample with none)."""
    dist, v = mode_errors(pred, gt, valid)
    return ade_at_horizons(dist, v)[..., 0]


def fde_per_mode(pred: Any, gt: Any, valid: Any = None) -> NDArrayFloat:
    """``[N, K]`` error of every mode at the last valid step (NaN for a sample with none)."""
    dist, v = mode_errors(pred, gt, valid)
    return fde_at_horizons(dist, v)[..., 0]


def min_ade(pred: Any, gt: Any, valid: Any = None) -> NDArrayFloat:
    """``[N]`` smallest ADE over the modes (metres; NaN for a sample with no valid step)."""
    return ade_per_mode(pred, gt, valid).min(axis=1)


def min_fde(pred: Any, gt: Any, valid: Any = None) -> NDArrayFloat:
    """``[N]`` smallest FDE (last valid step) over the modes (NaN for a sample with none)."""
    return fde_per_mode(pred, gt, valid).min(axis=1)


def min_ade_fde_at_horizons(
    pred: Any, gt: Any, valid: Any, horizons: Sequence[int]
) -> Tuple[NDArrayFloat, NDArrayFloat]:
    """``([N, H] min_ade, [N, H] min_fde)`` of the first ``h`` steps, for every ``h`` at once.

    Column ``j`` equals :func:`min_ade` / :func:`min_fde` of the inputs cut to ``horizons[j]``
    steps (NaN where none of those steps is valid).
    """
    dist, v = mode_errors(pred, gt, valid)
    return ade_at_horizons(dist, v, horizons).min(axis=1), fde_at_horizons(dist, v, horizons).min(axis=1)
