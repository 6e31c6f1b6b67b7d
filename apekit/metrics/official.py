"""minADE / minFDE / brier-minFDE as the official tools compute them, under a named convention.

``"waymo"`` (:mod:`apekit.metrics.waymo`) or ``"av2"`` (:mod:`apekit.metrics.av2`); each result
is a :class:`~apekit.metrics.result.MetricValue` that names its convention. For UniTraj's
per-sample minima (ranking candidates, training logs) see :mod:`apekit.metrics.displacement`.
"""

from __future__ import annotations

from typing import Any

from apekit.metrics.av2 import av2_metric, select_av2
from apekit.metrics.inputs import DEFAULT_DT_S, check_convention, check_k, object_type_index, validate_inputs
from apekit.metrics.result import MetricValue
from apekit.metrics.waymo import prepare_waymo, waymo_ade_fde, waymo_metric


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


def official_min_ade(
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


def official_min_fde(
    pred: Any, probs: Any, gt: Any, gt_valid: Any = None, *, convention: str = "waymo",
    k: int = 6, object_type: Any = None, dt_s: float = DEFAULT_DT_S,
) -> MetricValue:
    """minFDE_k under ``convention``; same arguments as :func:`official_min_ade`.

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
