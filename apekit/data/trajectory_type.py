"""Waymo's trajectory-type classification (the mAP buckets), vectorised over samples.

From the current state (must be valid) to the last valid future state: D = displacement,
Δh = heading change, (dx, dy) = displacement in the start heading frame, v_max = max(start
speed, end speed). 1. STATIONARY if v_max < 2 m/s and D < D_stat. 2. Else if |Δh| < π/6:
STRAIGHT if |dy| < dy_straight, else STRAIGHT_RIGHT (dy < 0) or STRAIGHT_LEFT. 3. Else if dy < 0
(legacy: and Δh < −π/6): RIGHT_U_TURN if dx < dx_uturn else RIGHT_TURN. 4. Else LEFT_U_TURN /
LEFT_TURN alike. ``rules="current"`` (default): 3.0 m, 2.5 m, 0.0 m, Δh wrapped to [−π, π);
``"legacy"`` (MTR-era, UniTraj): 5.0 m, 5.0 m, −5.0 m, Δh not wrapped.

Codes are UniTraj's (:class:`TrajectoryType`); −1 = unclassifiable (no valid future step or an
invalid current state). :func:`map_bucket` bins right U-turns with right turns for Waymo's mAP.
Lives in the data layer: the sample builder stores the code; ``apekit.metrics`` re-exports it.
Details: ``docs/metrics.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Dict, Optional, Tuple

import numpy as np

from apekit.errors import InvalidValueError
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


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


# --------------------------------------------------------------------------------------------
# Input checks (the data layer keeps its own: it must not import apekit.metrics)
# --------------------------------------------------------------------------------------------
def _field(x: Any, name: str, shape: Tuple[Optional[int], ...], *, mask: bool = False,
           xy: bool = False) -> np.ndarray:
    """``x`` (array-like or CPU/GPU tensor) as a float array (float32 and float64 kept, others
    float64; no copy where none is needed), or bool when ``mask`` (non-zero: True).

    ``shape`` uses None for "any"; with ``xy`` the last axis needs at least 2 columns (extra
    ones, e.g. velocities after x, y, are dropped).
    """
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu()
        x = x.float() if x.is_floating_point() and x.element_size() < 4 else x  # bf16 / fp16
        x = x.numpy()
    a = np.asarray(x)
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
        raise InvalidValueError(f"expected a numeric array, got dtype {a.dtype}", field=name)
    fits = a.ndim == len(shape) and all(
        e is None or s == e or (xy and i == a.ndim - 1 and s >= e)
        for i, (s, e) in enumerate(zip(a.shape, shape))
    )
    if not fits:
        want = "[" + ", ".join("*" if e is None else str(e) for e in shape) + "]"
        raise InvalidValueError(f"{name} must have shape {want}, got {list(a.shape)}", field=name)
    if xy:
        a = a[..., :2]
    if not mask:
        keep = a.dtype in (np.float32, np.float64)
        return a if keep else a.astype(np.float64)
    if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
        raise InvalidValueError("mask has non-finite values", field=name)
    return a != 0


def _require_finite(a: np.ndarray, ok: NDArrayBool, name: str) -> None:
    """Raise naming ``name`` where ``a`` (``ok.shape`` or ``ok.shape + (C,)``) is non-finite and ``ok``."""
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(a.sum()):  # fast path: finite unless some entry is not (or it overflows)
            return
    cols = np.isfinite(a).reshape(ok.shape + (-1,))
    fin = cols[..., 0]
    for c in range(1, cols.shape[-1]):  # x, y: a couple of columns, not a loop over samples
        fin = fin & cols[..., c]
    bad = ~fin & ok
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidValueError(
            f"{name} has {int(bad.sum())} non-finite value(s) at valid steps, first at {first}",
            field=name,
        )


@dataclass(frozen=True)
class _Track:
    """Checked classifier inputs (float64 / bool numpy)."""

    gt: NDArrayFloat  # [N, F, 2]
    valid: NDArrayBool  # [N, F]
    heading: NDArrayFloat  # [N, F]
    start_velocity: NDArrayFloat  # [N, 2]
    start_xy: NDArrayFloat  # [N, 2]
    start_heading: NDArrayFloat  # [N]
    start_valid: NDArrayBool  # [N]


def _checked_track(gt, gt_valid, gt_heading, current_velocity, current_xy, current_heading,
                   current_valid) -> _Track:
    g = _field(gt, "ground_truth", (None, None, 2), xy=True)
    N, F = g.shape[:2]
    v = np.ones((N, F), bool) if gt_valid is None else _field(gt_valid, "gt_valid", (N, F), mask=True)
    h = _field(gt_heading, "gt_heading", (N, F))
    cur_v = _field(current_velocity, "current_velocity", (N, 2), xy=True)
    cur_xy = np.zeros((N, 2)) if current_xy is None else _field(current_xy, "current_xy", (N, 2))
    cur_h = np.zeros(N) if current_heading is None else _field(current_heading, "current_heading", (N,))
    cur_ok = np.ones(N, bool) if current_valid is None else _field(current_valid, "current_valid", (N,), mask=True)
    _require_finite(g, v, "ground_truth")
    _require_finite(h, v, "gt_heading")
    for arr, name in ((cur_v, "current_velocity"), (cur_xy, "current_xy"), (cur_h, "current_heading")):
        _require_finite(arr, cur_ok, name)
    return _Track(g, v, h, cur_v, cur_xy, cur_h, cur_ok)


# --------------------------------------------------------------------------------------------
# Classification of ground-truth futures
# --------------------------------------------------------------------------------------------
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
    dt_s: float = 0.1,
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
            end speed is the distance between the last valid state and the valid state before
            it (the current state if none) over their time gap.
        rules: ``"current"`` (default) or ``"legacy"`` (MTR-era / UniTraj thresholds).
        dt_s: step length in seconds, 10 Hz by default (only for the end-speed estimate).

    Raises:
        InvalidValueError: a wrong shape or a non-finite value where it is used (naming it).
    """
    t = _checked_track(gt, gt_valid, gt_heading, current_velocity, current_xy, current_heading,
                       current_valid)
    N, F = t.valid.shape
    n_idx = np.arange(N)
    last = F - 1 - np.argmax(t.valid[:, ::-1], axis=1)  # last valid future index
    if gt_velocity is not None:
        gv = _field(gt_velocity, "gt_velocity", (N, F, 2), xy=True)
        _require_finite(gv, t.valid, "gt_velocity")
        end_v = gv[n_idx, last].astype(np.float64)
        end_speed = np.hypot(end_v[:, 0], end_v[:, 1])
    else:
        end_speed = _estimated_end_speed(t.gt, t.valid, last, t.start_xy, dt_s)
    delta = t.gt[n_idx, last].astype(np.float64) - t.start_xy
    c, s = np.cos(t.start_heading), np.sin(t.start_heading)
    dx = delta[:, 0] * c + delta[:, 1] * s
    dy = -delta[:, 0] * s + delta[:, 1] * c
    start_speed = np.hypot(t.start_velocity[:, 0], t.start_velocity[:, 1])
    ok = t.valid.any(axis=1) & t.start_valid
    # Neutral values where not classifiable keep the arithmetic clean; the code is set to -1.
    zero = np.zeros(N)
    code = classify_from_deltas(
        np.where(ok, dx, zero), np.where(ok, dy, zero),
        np.where(ok, t.heading[n_idx, last].astype(np.float64) - t.start_heading, zero),
        np.where(ok, start_speed, zero), np.where(ok, end_speed, zero), rules=rules,
    )
    return np.where(ok, code, int(TrajectoryType.UNCLASSIFIED)).astype(np.int64)


def _estimated_end_speed(
    g: NDArrayFloat, v: NDArrayBool, last: NDArrayInt, cur_xy: NDArrayFloat, dt_s: float
) -> NDArrayFloat:
    """Speed between the last valid state and the previous valid one (or the current state)."""
    N, F = v.shape
    n_idx = np.arange(N)
    steps = np.arange(F)
    # Index of the latest valid step strictly before `last` (−1: the current state).
    before = np.where(v & (steps[None, :] < last[:, None]), steps[None, :], -1).max(axis=1)
    prev_xy = np.where((before >= 0)[:, None], g[n_idx, np.maximum(before, 0)].astype(np.float64), cur_xy)
    gap_s = (last - before) * dt_s
    d = g[n_idx, last].astype(np.float64) - prev_xy
    with np.errstate(invalid="ignore"):
        return np.where(v.any(axis=1), np.hypot(d[:, 0], d[:, 1]) / gap_s, 0.0)


def map_bucket(trajectory_type: Any) -> NDArrayInt:
    """mAP bucket of each code: Waymo bins RIGHT_U_TURN (4) with RIGHT_TURN (5); −1 stays −1."""
    t = np.asarray(trajectory_type).astype(np.int64)
    return np.where(t == TrajectoryType.RIGHT_U_TURN, int(TrajectoryType.RIGHT_TURN), t)


def classify_trajectory_unitraj(gt: Any, gt_valid: Any, gt_velocity: Any, current_velocity: Any) -> NDArrayInt:
    """UniTraj's ``get_trajectory_type``, vectorised over samples (centre-agent frame).

    End state: the last valid future step (position, velocity); end heading: the direction of
    the last step of the future positions, ``atan2`` of ``gt[last] − gt[last − 1]`` taken from
    the zero-filled ground truth as UniTraj does (an invalid step before it counts as the
    origin); start: the origin, heading 0, ``current_velocity``. Then the ``"legacy"`` rules
    (Waymo's MTR-era thresholds, heading not wrapped). Where ``last`` is 0 UniTraj's
    ``get_heading`` gets a single point and the whole scene fails; apekit takes the step from the
    current position (the origin). No valid future step: −1.

    Args:
        gt: ``[N, F, 2]`` future positions, zeros at invalid steps. gt_valid: ``[N, F]``.
        gt_velocity: ``[N, F, 2]`` future velocities. current_velocity: ``[N, 2]``.
    """
    g = _field(gt, "ground_truth", (None, None, 2), xy=True).astype(np.float64)
    N, F = g.shape[:2]
    v = _field(gt_valid, "gt_valid", (N, F), mask=True)
    gv = _field(gt_velocity, "gt_velocity", (N, F, 2), xy=True).astype(np.float64)
    cur_v = _field(current_velocity, "current_velocity", (N, 2), xy=True).astype(np.float64)
    g = np.where(v[..., None], g, 0.0)
    _require_finite(g, v, "ground_truth")
    n_idx = np.arange(N)
    ok = v.any(axis=1)
    last = F - 1 - np.argmax(v[:, ::-1], axis=1)
    end = g[n_idx, last]
    before = np.where((last >= 1)[:, None], g[n_idx, np.maximum(last - 1, 0)], 0.0)
    step = end - before
    heading = np.arctan2(step[:, 1], step[:, 0])
    end_v = gv[n_idx, last]
    code = classify_from_deltas(
        np.where(ok, end[:, 0], 0.0), np.where(ok, end[:, 1], 0.0), np.where(ok, heading, 0.0),
        np.where(ok, np.hypot(cur_v[:, 0], cur_v[:, 1]), 0.0), np.where(ok, np.hypot(end_v[:, 0], end_v[:, 1]), 0.0),
        rules="legacy",
    )
    return np.where(ok, code, int(TrajectoryType.UNCLASSIFIED)).astype(np.int64)
