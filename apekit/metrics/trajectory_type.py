"""Waymo's trajectory-type classification (the mAP buckets), vectorised over samples.

From the current state (must be valid) to the last valid future state: D = displacement,
Δh = heading change, (dx, dy) = displacement rotated into the start heading frame,
v_max = max(start speed, end speed). Rules (``../shared/specs/motion-metrics.md`` §3):

1. STATIONARY if v_max < 2.0 m/s and D < D_stat.
2. Else if |Δh| < π/6: STRAIGHT if |dy| < dy_straight, else STRAIGHT_RIGHT (dy < 0) or
   STRAIGHT_LEFT.
3. Else if dy < 0 (legacy: and Δh < −π/6): RIGHT_U_TURN if dx < dx_uturn else RIGHT_TURN.
4. Else: LEFT_U_TURN if dx < dx_uturn else LEFT_TURN.

``rules="current"`` (Waymo since March 2024, the default): D_stat 3.0 m, dy_straight 2.5 m,
dx_uturn 0.0 m, Δh wrapped to [−π, π). ``rules="legacy"`` (MTR-era leaderboards, UniTraj):
5.0 m, 5.0 m, −5.0 m, Δh not wrapped, rule 3 also needs Δh < −π/6.

Codes are UniTraj's (``unitraj-batch.md``), not Waymo's enum order. The classifier emits
RIGHT_U_TURN (4) for right U-turns under both rule sets; Waymo's mAP then bins right U-turns
with right turns (:func:`map_bucket` maps 4 → 5), which :mod:`apekit.metrics.map_ap` applies.
−1 means unclassifiable (no valid future step, or the current state invalid): such a sample is
left out of mAP but still counts for minADE / minFDE / miss rate.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Dict, Optional

import numpy as np

from apekit.errors import InvalidValueError
from apekit.metrics.displacement import (
    DEFAULT_DT_S,
    as_bool_array,
    as_float_array,
    check_finite_where,
    check_shape,
)
from apekit.typing import NDArrayInt


class TrajectoryType(IntEnum):
    """UniTraj's trajectory-type codes (``trajectory_type`` in a batch)."""

    UNCLASSIFIED = -1
    STATIONARY = 0
    STRAIGHT = 1
    STRAIGHT_RIGHT = 2
    STRAIGHT_LEFT = 3
    RIGHT_U_TURN = 4
    RIGHT_TURN = 5
    LEFT_U_TURN = 6
    LEFT_TURN = 7


NUM_TRAJECTORY_TYPES: int = 8


@dataclass(frozen=True)
class ClassificationRules:
    """Thresholds of one rule set (metres, m/s, radians)."""

    max_speed_stationary_mps: float
    max_displacement_stationary_m: float
    max_lateral_straight_m: float
    min_longitudinal_uturn_m: float
    max_abs_heading_diff_straight_rad: float
    wrap_heading: bool
    right_turn_needs_heading: bool


RULES: Dict[str, ClassificationRules] = {
    "current": ClassificationRules(2.0, 3.0, 2.5, 0.0, np.pi / 6.0, True, False),
    "legacy": ClassificationRules(2.0, 5.0, 5.0, -5.0, np.pi / 6.0, False, True),
}


def wrap_angle(a: Any) -> np.ndarray:
    """Angles wrapped to [−π, π) (values already in range are returned unchanged, bit for bit)."""
    a = np.asarray(a, dtype=np.float64)
    two_pi = 2.0 * np.pi
    return a - two_pi * np.floor((a + np.pi) / two_pi)


def classify_from_deltas(
    dx: Any, dy: Any, heading_diff: Any, start_speed: Any, end_speed: Any,
    *, rules: str = "current",
) -> NDArrayInt:
    """Apply the rules to precomputed quantities (all ``[N]``).

    Args:
        dx, dy: displacement start → end in the start heading frame (metres).
        heading_diff: end heading − start heading (radians, wrapped here under current rules).
        start_speed, end_speed: speeds (m/s).

    Returns:
        ``[N]`` int64 codes 0–7 (:class:`TrajectoryType`).
    """
    if rules not in RULES:
        raise InvalidValueError(f"unknown rules {rules!r}; expected one of {list(RULES)}", field="rules")
    r = RULES[rules]
    dx = np.asarray(dx, dtype=np.float64)
    dy = np.asarray(dy, dtype=np.float64)
    dh = np.asarray(heading_diff, dtype=np.float64)
    if r.wrap_heading:
        dh = wrap_angle(dh)
    v_max = np.maximum(np.asarray(start_speed, np.float64), np.asarray(end_speed, np.float64))
    disp = np.hypot(dx, dy)
    T = TrajectoryType
    stationary = (v_max < r.max_speed_stationary_mps) & (disp < r.max_displacement_stationary_m)
    straightish = np.abs(dh) < r.max_abs_heading_diff_straight_rad
    right = dy < 0
    if r.right_turn_needs_heading:
        right = right & (dh < -r.max_abs_heading_diff_straight_rad)
    uturn = dx < r.min_longitudinal_uturn_m
    straight_code = np.where(
        np.abs(dy) < r.max_lateral_straight_m,
        T.STRAIGHT,
        np.where(dy < 0, T.STRAIGHT_RIGHT, T.STRAIGHT_LEFT),
    )
    right_code = np.where(uturn, T.RIGHT_U_TURN, T.RIGHT_TURN)
    left_code = np.where(uturn, T.LEFT_U_TURN, T.LEFT_TURN)
    code = np.where(
        stationary,
        T.STATIONARY,
        np.where(straightish, straight_code, np.where(right, right_code, left_code)),
    )
    return code.astype(np.int64)


def classify_trajectory(
    gt: Any,
    gt_valid: Any,
    gt_heading: Any,
    current_velocity: Any,
    *,
    current_xy: Any = None,
    current_heading: Any = None,
    current_valid: Any = None,
    gt_velocity: Any = None,
    rules: str = "current",
    dt_s: float = DEFAULT_DT_S,
) -> NDArrayInt:
    """Trajectory type of each ground-truth future: ``[N]`` codes 0–7, −1 if unclassifiable.

    Args:
        gt: ``[N, F, 2]`` future positions (metres). gt_valid: ``[N, F]`` (None: all valid).
        gt_heading: ``[N, F]`` future headings (radians).
        current_velocity: ``[N, 2]`` velocity at the current state (m/s): the start speed.
        current_xy: ``[N, 2]`` current position; None = (0, 0), the centre-agent frame.
        current_heading: ``[N]`` current heading; None = 0, the centre-agent frame.
        current_valid: ``[N]`` bool; an invalid current state is unclassifiable. None: valid.
        gt_velocity: ``[N, F, 2]`` future velocities (m/s) for the end speed. When None, the
            end speed is estimated as the distance between the last valid state and the valid
            state before it (the current state if none) over their time gap.
        rules: ``"current"`` (default) or ``"legacy"`` (MTR-era / UniTraj thresholds).
        dt_s: step length (only for the end-speed estimate).
    """
    g = as_float_array(gt, "ground_truth")
    if g.ndim != 3 or g.shape[-1] < 2:
        raise InvalidValueError(
            f"ground_truth must have shape [N, F, 2], got {list(g.shape)}", field="ground_truth"
        )
    N, F = g.shape[:2]
    g = g[..., :2]
    v = np.ones((N, F), bool) if gt_valid is None else as_bool_array(gt_valid, "gt_valid")
    check_shape(v, (N, F), "gt_valid", "[N, F]")
    check_finite_where(g, v, "ground_truth")
    h = as_float_array(gt_heading, "gt_heading")
    check_shape(h, (N, F), "gt_heading", "[N, F]")
    check_finite_where(h, v, "gt_heading")
    cur_v = as_float_array(current_velocity, "current_velocity")
    if cur_v.ndim != 2 or cur_v.shape[0] != N or cur_v.shape[1] < 2:
        raise InvalidValueError(
            f"current_velocity must have shape [N, 2] = [{N}, 2], got {list(cur_v.shape)}",
            field="current_velocity",
        )
    cur_v = cur_v[:, :2]
    cur_xy = np.zeros((N, 2)) if current_xy is None else as_float_array(current_xy, "current_xy")
    check_shape(cur_xy, (N, 2), "current_xy", "[N, 2]")
    cur_h = np.zeros(N) if current_heading is None else as_float_array(current_heading, "current_heading")
    check_shape(cur_h, (N,), "current_heading", "[N]")
    cur_ok = np.ones(N, bool) if current_valid is None else as_bool_array(current_valid, "current_valid")
    check_shape(cur_ok, (N,), "current_valid", "[N]")
    for arr, name in ((cur_v, "current_velocity"), (cur_xy, "current_xy"), (cur_h, "current_heading")):
        check_finite_where(arr, cur_ok, name)

    n_idx = np.arange(N)
    has_future = v.any(axis=1)
    last = F - 1 - np.argmax(v[:, ::-1], axis=1)  # last valid future index
    end_xy = g[n_idx, last].astype(np.float64)
    end_h = h[n_idx, last].astype(np.float64)
    if gt_velocity is not None:
        gv = as_float_array(gt_velocity, "gt_velocity")
        if gv.ndim != 3 or gv.shape[:2] != (N, F) or gv.shape[-1] < 2:
            raise InvalidValueError(
                f"gt_velocity must have shape [N, F, 2] = [{N}, {F}, 2], got {list(gv.shape)}",
                field="gt_velocity",
            )
        check_finite_where(gv[..., :2], v, "gt_velocity")
        end_v = gv[n_idx, last, :2].astype(np.float64)
        end_speed = np.hypot(end_v[:, 0], end_v[:, 1])
    else:
        end_speed = _estimated_end_speed(g, v, last, cur_xy, dt_s)

    delta = end_xy - cur_xy
    c, s = np.cos(cur_h), np.sin(cur_h)
    dx = delta[:, 0] * c + delta[:, 1] * s
    dy = -delta[:, 0] * s + delta[:, 1] * c
    start_speed = np.hypot(cur_v[:, 0], cur_v[:, 1])
    ok = has_future & cur_ok
    # Neutral values where not classifiable keep the arithmetic clean; the code is set to -1.
    zero = np.zeros(N)
    code = classify_from_deltas(
        np.where(ok, dx, zero), np.where(ok, dy, zero), np.where(ok, end_h - cur_h, zero),
        np.where(ok, start_speed, zero), np.where(ok, end_speed, zero), rules=rules,
    )
    return np.where(ok, code, int(TrajectoryType.UNCLASSIFIED)).astype(np.int64)


def _estimated_end_speed(
    g: np.ndarray, v: np.ndarray, last: NDArrayInt, cur_xy: np.ndarray, dt_s: float
) -> np.ndarray:
    """Speed between the last valid state and the previous valid one (or the current state)."""
    N, F = v.shape
    n_idx = np.arange(N)
    steps = np.arange(F)
    # Index of the latest valid step strictly before `last` (−1: the current state).
    before = np.where(v & (steps[None, :] < last[:, None]), steps[None, :], -1).max(axis=1)
    prev_xy = np.where(
        (before >= 0)[:, None], g[n_idx, np.maximum(before, 0)].astype(np.float64), cur_xy
    )
    end_xy = g[n_idx, last].astype(np.float64)
    gap_s = (last - before) * dt_s
    d = end_xy - prev_xy
    with np.errstate(invalid="ignore"):
        return np.where(v.any(axis=1), np.hypot(d[:, 0], d[:, 1]) / gap_s, 0.0)


def map_bucket(trajectory_type: Any) -> NDArrayInt:
    """mAP bucket of each code: Waymo bins RIGHT_U_TURN (4) with RIGHT_TURN (5); −1 stays −1."""
    t = np.asarray(trajectory_type).astype(np.int64)
    return np.where(t == TrajectoryType.RIGHT_U_TURN, int(TrajectoryType.RIGHT_TURN), t)


def trajectory_type_names(codes: Optional[Any] = None) -> Dict[int, str]:
    """``{code: name}`` for every code (or for the given ones)."""
    all_names = {int(t): t.name for t in TrajectoryType}
    if codes is None:
        return all_names
    return {int(c): all_names[int(c)] for c in np.unique(np.asarray(codes))}
