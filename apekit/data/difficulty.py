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
