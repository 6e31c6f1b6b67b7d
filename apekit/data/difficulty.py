"""UniTraj's ``kalman_difficulty``: how far a Kalman-filtered constant-velocity extrapolation
of the history lands from the ground truth at 2, 4 and 6 s.

A constant-velocity Kalman filter (state x, y, vx, vy) runs over the history positions,
vectorised over samples (the recursion over the T history steps is inherent to a filter; T is
small). Invalid steps only predict. The filtered state at the current step is extrapolated and
compared with the ground truth; the value is ``-1`` where the future is shorter or invalid.
"""

from __future__ import annotations

import numpy as np

HORIZONS_S = (2.0, 4.0, 6.0)


def kalman_difficulty(
    past_xy: np.ndarray,
    past_valid: np.ndarray,
    future_xy: np.ndarray,
    future_valid: np.ndarray,
    dt_s: float,
    *,
    process_noise: float = 1.0,
    measurement_noise: float = 0.5,
) -> np.ndarray:
    """Endpoint errors ``[S, 3]`` (metres) at 2/4/6 s.

    Args:
        past_xy: ``[S, T, 2]`` history positions (any frame), metres.
        past_valid: ``[S, T]`` bool.
        future_xy: ``[S, F, 2]`` ground-truth future positions, metres; step 0 is ``t + dt``.
        future_valid: ``[S, F]`` bool.
        dt_s: step length in seconds.
    """
    s, t_len = past_valid.shape
    f_len = future_valid.shape[1]
    out = np.full((s, len(HORIZONS_S)), -1.0, np.float32)
    if s == 0:
        return out
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt_s
    q = process_noise * np.diag([dt_s**3 / 3, dt_s**3 / 3, dt_s, dt_s])
    x = np.zeros((s, 4))
    P = np.tile(np.diag([1e3, 1e3, 1e3, 1e3]), (s, 1, 1))
    started = np.zeros(s, bool)
    r = measurement_noise**2
    for k in range(t_len):
        x = x @ F.T
        P = F @ P @ F.T + q
        v = past_valid[:, k]
        init = v & ~started
        x[init, :2] = past_xy[init, k]
        x[init, 2:] = 0.0
        upd = v & started
        if upd.any():
            S = P[upd][:, :2, :2] + r * np.eye(2)
            K = P[upd][:, :, :2] @ np.linalg.inv(S)
            innov = past_xy[upd, k] - x[upd, :2]
            x[upd] = x[upd] + np.einsum("sij,sj->si", K, innov)
            H = np.zeros((2, 4))
            H[0, 0] = H[1, 1] = 1.0
            P[upd] = (np.eye(4) - K @ H) @ P[upd]
        started |= v
    for j, h in enumerate(HORIZONS_S):
        step = int(round(h / dt_s)) - 1
        if step >= f_len:
            continue
        pred = x[:, :2] + x[:, 2:] * (step + 1) * dt_s
        ok = future_valid[:, step] & started
        err = np.linalg.norm(pred - future_xy[:, step], axis=1)
        out[ok, j] = err[ok]
    return out


def _unitraj_gains(steps: int) -> np.ndarray:
    """``[steps]`` position gains of UniTraj's ``estimate_kalman_filter`` (float32, as it computes
    them): with unit initial variances, Q = 1e-5 and R = 1e-4 the gains do not depend on the data,
    only on the step; ``gain[k]`` is the one of the k-th update (``gain[0]`` unused)."""
    q, r = np.float32(1e-5), np.float32(1e-4)
    p, pv = np.float32(1.0), np.float32(1.0)
    gains = np.zeros(max(steps, 1), np.float32)
    for k in range(1, steps):
        p = np.float32(p + pv + q)
        pv = np.float32(pv + q)
        gains[k] = np.float32(p / (p + r))
        p = np.float32(p - gains[k] * p)
        pv = np.float32(pv - np.float32(pv / (pv + r)) * pv)
    return gains


def kalman_difficulty_unitraj(
    past_xy: np.ndarray,
    past_valid: np.ndarray,
    future_xy: np.ndarray,
    future_valid: np.ndarray,
    dt_s: float,
) -> np.ndarray:
    """UniTraj's ``get_kalman_difficulty``, vectorised: endpoint errors ``[S, 3]`` at 2/4/6 s.

    The history is the trailing run of valid steps (UniTraj's ``count_valid_steps_past``); its
    velocity is the mean step ``(z[-1] − z[0]) / (n − 1)``, fixed; the filter
    (``estimate_kalman_filter``, from "On Exposing the Challenging Long Tail in Future Prediction
    of Traffic Actors") then tracks the positions with the gains of :func:`_unitraj_gains` and
    predicts ``x + v · h`` for a horizon of h steps (20/40/60 at 10 Hz), compared with the ground
    truth at step h − 1. A history of one valid step gives −1 (UniTraj's filter divides by zero
    and its ``except`` writes −1). UniTraj also compares with the all-zero ground truth of an
    invalid step when a later step is valid; apekit gives −1 there (documented difference), and
    an unavailable horizon is −1 on its own (UniTraj sets all three to −1 when the future is
    shorter than 6 s).

    Args:
        past_xy: ``[S, T, 2]`` history positions (any frame; zeros at invalid steps are fine).
        past_valid: ``[S, T]`` bool.
        future_xy: ``[S, F, 2]`` ground-truth future positions; step 0 is ``t + dt``.
        future_valid: ``[S, F]`` bool.
        dt_s: step length in seconds (the horizons are ``round(h / dt_s)`` steps).
    """
    s, t_len = past_valid.shape
    f_len = future_valid.shape[1]
    out = np.full((s, len(HORIZONS_S)), -1.0, np.float32)
    if s == 0:
        return out
    past = np.asarray(past_xy, np.float32)
    valid = np.asarray(past_valid, bool)
    # Trailing valid steps: the history starts at step t_len - n.
    n = np.argmin(np.concatenate([valid[:, ::-1], np.zeros((s, 1), bool)], axis=1), axis=1)
    first = t_len - n
    ok = n >= 2
    rows = np.arange(s)
    z0 = past[rows, np.minimum(first, t_len - 1)]
    vel = np.where(ok[:, None], (past[:, -1] - z0) / np.maximum(n - 1, 1)[:, None].astype(np.float32), 0.0)
    vel = vel.astype(np.float32)
    gains = _unitraj_gains(t_len)
    x = z0.copy()
    for t in range(t_len):
        k = t - first  # index within the history
        upd = ok & (k >= 1)
        if not upd.any():
            continue
        pred = x[upd] + vel[upd]
        x[upd] = pred + gains[k[upd]][:, None] * (past[upd, t] - pred)
    for j, h in enumerate(HORIZONS_S):
        steps = int(round(h / dt_s))
        if steps - 1 >= f_len or steps < 1:
            continue
        pred = x.astype(np.float64) + vel.astype(np.float64) * steps
        good = ok & future_valid[:, steps - 1]
        err = np.linalg.norm(pred - np.asarray(future_xy, np.float64)[:, steps - 1], axis=1)
        out[good, j] = err[good]
    return out
