"""The agent-centric transform of a batch's track windows, in one compiled pass.

:func:`agent_tensors` reads each sample's window of ``T + F`` steps of its ``N`` agents straight
from the store's track-state table (``[S, 10]`` float32, the :data:`~apekit.data.layout.WORLD`
columns), moves it into the frame of the sample's centre agent at its current step, and writes
every agent key of the UniTraj batch (``obj_trajs`` ``[B, N, T, 18 + T]``, its masks, positions and
futures, the centre agent's world-frame window) in one pass over the window: no intermediate
planes, no Python loop over samples, agents or steps. The loops are compiled by numba
(``cache=True``: compiled once per machine, then loaded from numba's cache, under ``__pycache__``
beside this file or ``NUMBA_CACHE_DIR``).

The arithmetic is the float32 arithmetic of the numpy formulation it replaced, operation for
operation (rotation ``cos·dx + sin·dy``, acceleration ``Δv / dt`` times both steps' validity,
every feature multiplied by its step's validity, so that a masked negative value is ``-0.0``), and
the heading's sine and cosine are numpy's (the kernel takes them as planes): the batches are
bit-identical to that formulation's (checked on every preset when it was replaced).

Columns are written through the named layout of :mod:`apekit.data.layout` (passed to the kernel
as column numbers), never by number here.
"""

from __future__ import annotations

from typing import Dict

import numpy as np
from numba import njit

from apekit.data.layout import FUTURE, WORLD, agent_columns
from apekit.data.schema import ObjectType
from apekit.errors import InvalidValueError

# column numbers handed to the kernel, in this order (agent_columns(T) supplies the T-dependent ones)
_WORLD_COLS = np.array([WORLD.x, WORLD.y, WORLD.z, WORLD.size.start, WORLD.heading, WORLD.vx, WORLD.vy,
                        WORLD.valid], np.int64)
_FUTURE_COLS = np.array([FUTURE.x, FUTURE.y, FUTURE.vx, FUTURE.vy], np.int64)
_TYPE_CODES = np.array([int(ObjectType.VEHICLE), int(ObjectType.PEDESTRIAN), int(ObjectType.CYCLIST)], np.int64)


def _agent_cols(past_len: int) -> np.ndarray:
    c = agent_columns(past_len)
    return np.array([c.x, c.y, c.z, c.size.start, c.vehicle, c.pedestrian, c.cyclist, c.is_centre, c.is_sdc,
                     c.time_onehot.start, c.timestamp, c.heading_sin, c.heading_cos, c.vx, c.vy, c.ax, c.ay],
                    np.int64)


@njit(cache=True, nogil=True)
def _relative_heading(states, window_row, t_cl, centre_heading, heading_col, past_len, out):  # pragma: no cover
    """``out[b, n, t]`` = heading at past step t − the centre agent's current heading (rad)."""
    B, N = window_row.shape
    for b in range(B):
        for n in range(N):
            base = window_row[b, n]
            for t in range(past_len):
                out[b, n, t] = states[base + t_cl[b, t], heading_col] - centre_heading[b]


@njit(cache=True, nogil=True)
def _agent_window(states, window_row, t_cl, agent_ok, in_t, centre, cos, sin, is_sdc, otype, type_codes,
                  heading_sin, heading_cos, wc, ac, fc, past_len, future_len, dt, zero_masked,
                  obj, past_mask, pos, last_pos, fut, fut_mask, src):  # pragma: no cover
    """Every agent key of a batch in one pass (see :func:`agent_tensors` for the arguments)."""
    B, N = window_row.shape
    T = past_len
    one = np.float32(1.0)
    zero = np.float32(0.0)
    wx, wy, wz, wsize, wvx, wvy, wvalid = wc[0], wc[1], wc[2], wc[3], wc[5], wc[6], wc[7]
    cx_, cy_, cz_, csize, cveh, cped, ccyc, ccen, csdc, ctime, cstamp, chs, chc, cvx, cvy, cax, cay = (
        ac[0], ac[1], ac[2], ac[3], ac[4], ac[5], ac[6], ac[7], ac[8], ac[9], ac[10], ac[11], ac[12], ac[13],
        ac[14], ac[15], ac[16])
    fx, fy, fvx, fvy = fc[0], fc[1], fc[2], fc[3]
    D = obj.shape[3]
    for b in range(B):
        ox = centre[b, wx]
        oy = centre[b, wy]
        oz = centre[b, wz]
        c = cos[b]
        s = sin[b]
        ns = -s
        for n in range(N):
            ok = agent_ok[b, n]
            base = window_row[b, n]
            veh = one if otype[b, n] == type_codes[0] else zero
            ped = one if otype[b, n] == type_codes[1] else zero
            cyc = one if otype[b, n] == type_codes[2] else zero
            cen = one if n == 0 else zero
            sdc = one if is_sdc[b, n] else zero
            prev_vx = zero
            prev_vy = zero
            prev_pv = zero
            last = -1
            for t in range(T + future_len):
                r = base + t_cl[b, t]
                v = (states[r, wvalid] > 0.5) and ok and in_t[b, t]
                pv = one if v else zero
                dx = states[r, wx] - ox
                dy = states[r, wy] - oy
                lx = c * dx + s * dy
                ly = ns * dx + c * dy
                vx = states[r, wvx]
                vy = states[r, wvy]
                lvx = c * vx + s * vy
                lvy = ns * vx + c * vy
                if n == 0:  # the centre agent's world-frame window, zero where invalid
                    for k in range(states.shape[1]):
                        src[b, t, k] = states[r, k] if v else zero
                if t < T:
                    lz = states[r, wz] - oz
                    o = obj[b, n, t]
                    for k in range(D):  # the time one-hot's zeros (and any column not set below)
                        o[k] = zero * pv
                    o[cx_] = lx * pv
                    o[cy_] = ly * pv
                    if not zero_masked:
                        o[cz_] = lz * pv
                        for k in range(3):
                            o[csize + k] = states[r, wsize + k] * pv
                    o[cveh] = veh * pv
                    o[cped] = ped * pv
                    o[ccyc] = cyc * pv
                    o[ccen] = cen * pv
                    o[csdc] = sdc * pv
                    o[ctime + t] = one * pv
                    o[cstamp] = (np.float32(t) * dt) * pv
                    o[chs] = heading_sin[b, n, t] * pv
                    o[chc] = heading_cos[b, n, t] * pv
                    o[cvx] = lvx * pv
                    o[cvy] = lvy * pv
                    # Δv / dt where this and the previous step are valid (0 at the first step)
                    if t == 0:
                        ax = (lvx - lvx) / dt
                        ay = (lvy - lvy) / dt
                        both = pv * zero
                    else:
                        ax = (lvx - prev_vx) / dt
                        ay = (lvy - prev_vy) / dt
                        both = pv * prev_pv
                    o[cax] = (ax * both) * pv
                    o[cay] = (ay * both) * pv
                    past_mask[b, n, t] = v
                    pos[b, n, t, 0] = lx * pv
                    pos[b, n, t, 1] = ly * pv
                    pos[b, n, t, 2] = lz * pv
                    if v:
                        last = t
                    prev_vx = lvx
                    prev_vy = lvy
                    prev_pv = pv
                else:
                    f = t - T
                    fut[b, n, f, fx] = lx * pv
                    fut[b, n, f, fy] = ly * pv
                    fut[b, n, f, fvx] = lvx * pv
                    fut[b, n, f, fvy] = lvy * pv
                    fut_mask[b, n, f] = v
            # the last valid past position; when none is valid, the last step's, already zero
            at = last if last >= 0 else T - 1
            for k in range(3):
                last_pos[b, n, k] = pos[b, n, at, k]


def _check_windows(num_rows: int, window_row: np.ndarray, t_idx: np.ndarray, n_steps: np.ndarray, past_len: int,
                   **per_slot: np.ndarray) -> None:
    """The kernel reads rows ``window_row + clip(t, 0, n_steps − 1)`` of the state table without
    bounds checks: refuse shapes that disagree and windows that leave the table (a corrupt
    cache), naming the field."""
    B, N = window_row.shape
    if t_idx.ndim != 2 or t_idx.shape[0] != B or t_idx.shape[1] <= past_len or past_len < 1:
        raise InvalidValueError(f"window steps must be [B={B}, T+F] with T={past_len} < T+F, got "
                                f"{list(t_idx.shape)}", field="sample_current_step")
    if n_steps.shape != (B,):
        raise InvalidValueError(f"scene step counts must be [B={B}], got {list(n_steps.shape)}",
                                field="scene_num_steps")
    for name, v in per_slot.items():
        if np.shape(v) != (B, N):
            raise InvalidValueError(f"{name} must be [B={B}, N={N}], got {list(np.shape(v))}", field="sample_agent_rows")
    if B == 0 or N == 0:
        return
    if int(n_steps.min()) < 1:
        raise InvalidValueError("a sample's scene has no step", field="scene_num_steps")
    lo, hi = int(window_row.min()), int((window_row + (n_steps - 1)[:, None]).max())
    if lo < 0 or hi >= num_rows:
        raise InvalidValueError(f"the samples' track windows reach rows {lo}..{hi} of a track-state table of "
                                f"{num_rows} rows (a corrupt cache: rebuild it)", field="track_states")


def agent_tensors(states: np.ndarray, window_row: np.ndarray, t_idx: np.ndarray, n_steps: np.ndarray,
                  agent_ok: np.ndarray, is_sdc: np.ndarray, otype: np.ndarray, past_len: int, dt_s: float,
                  zero_masked_attributes: bool) -> Dict[str, np.ndarray]:
    """The agent keys of a batch from its track windows.

    Args:
        states: ``[S, 10]`` float32 world-frame track states (:data:`~apekit.data.layout.WORLD`
            columns: metres, rad, m/s, valid flag), the store's table (may be memory-mapped).
        window_row: ``[B, N]`` int64 row of ``states`` holding agent n's first step in its
            scene (agent slot 0 is the centre agent; padded slots any row, masked by ``agent_ok``).
        t_idx: ``[B, T + F]`` int64 scene step of each window step (may fall outside the scene).
        n_steps: ``[B]`` int64 steps of each sample's scene.
        agent_ok: ``[B, N]`` bool, the slot holds an agent.
        is_sdc: ``[B, N]`` bool, the slot's agent is the self-driving car.
        otype: ``[B, N]`` int64 :class:`~apekit.data.schema.ObjectType` code of each slot.
        past_len: T (the current step is window step T − 1).
        dt_s: step length (s).
        zero_masked_attributes: z and size columns of ``obj_trajs`` left zero (UniTraj's masked
            attributes).

    Returns:
        ``obj_trajs`` ``[B, N, T, 18 + T]``, ``obj_trajs_mask`` ``[B, N, T]`` bool,
        ``obj_trajs_pos`` ``[B, N, T, 3]``, ``obj_trajs_last_pos`` ``[B, N, 3]``,
        ``obj_trajs_future_state`` ``[B, N, F, 4]``, ``obj_trajs_future_mask`` ``[B, N, F]`` bool,
        ``center_gt_trajs_src`` ``[B, T + F, 10]`` (the centre agent's world-frame window, zero
        where invalid) and ``center_objects_world`` ``[B, 10]`` (its state at the current step),
        float32 unless stated; positions in metres in the centre agent's frame.
    """
    states = np.asarray(states)
    if states.dtype != np.float32 or states.ndim != 2 or states.shape[1] != WORLD.dim:
        raise InvalidValueError(f"track states must be [S, {WORLD.dim}] float32, got {states.dtype} "
                                f"{list(states.shape)}", field="track_states")
    window_row = np.ascontiguousarray(window_row, np.int64)
    B, N = window_row.shape
    T = int(past_len)
    t_idx = np.asarray(t_idx, np.int64)
    F = t_idx.shape[1] - T
    n_steps = np.asarray(n_steps, np.int64)
    _check_windows(states.shape[0], window_row, t_idx, n_steps, T, agent_ok=agent_ok, is_sdc=is_sdc, otype=otype)
    in_t = (t_idx >= 0) & (t_idx < n_steps[:, None])
    t_cl = np.ascontiguousarray(np.clip(t_idx, 0, n_steps[:, None] - 1), np.int64)
    centre = np.ascontiguousarray(states[window_row[:, 0] + t_cl[:, T - 1]])  # [B, 10]
    heading = centre[:, WORLD.heading]
    cos, sin = np.cos(heading), np.sin(heading)
    rel = np.empty((B, N, T), np.float32)
    _relative_heading(states, window_row, t_cl, heading, WORLD.heading, T, rel)
    D = agent_columns(T).dim
    out = {
        "obj_trajs": np.empty((B, N, T, D), np.float32),
        "obj_trajs_mask": np.empty((B, N, T), bool),
        "obj_trajs_pos": np.empty((B, N, T, 3), np.float32),
        "obj_trajs_last_pos": np.empty((B, N, 3), np.float32),
        "obj_trajs_future_state": np.empty((B, N, F, FUTURE.dim), np.float32),
        "obj_trajs_future_mask": np.empty((B, N, F), bool),
        "center_gt_trajs_src": np.empty((B, T + F, WORLD.dim), np.float32),
    }
    _agent_window(states, window_row, t_cl, np.ascontiguousarray(agent_ok, bool), in_t, centre, cos, sin,
                  np.ascontiguousarray(is_sdc, bool), np.ascontiguousarray(otype, np.int64), _TYPE_CODES,
                  np.sin(rel), np.cos(rel), _WORLD_COLS, _agent_cols(T), _FUTURE_COLS, T, F,
                  np.float32(dt_s), bool(zero_masked_attributes), out["obj_trajs"], out["obj_trajs_mask"],
                  out["obj_trajs_pos"], out["obj_trajs_last_pos"], out["obj_trajs_future_state"],
                  out["obj_trajs_future_mask"], out["center_gt_trajs_src"])
    out["center_objects_world"] = centre
    return out
