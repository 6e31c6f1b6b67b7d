"""Which samples a scene yields, and which agents and map segments each sample keeps.

All functions work on one scene's packed arrays (:mod:`apekit.data.preprocess`) and are
vectorised over the scene's samples: distance matrices ``[S, A]`` and ``[S, M]`` with
``argpartition``/``argsort``, window validity from cumulative sums.

A sample is ``(current_step, centre_row)``: the centre agent's row in the packed tracks and the
step that becomes index ``T-1`` of the history.

The pairwise matrices are computed in chunks of samples of at most
:data:`~apekit.data.bounds.CHUNK_ELEMENTS` entries, so memory stays bounded however many
samples, agents or segments a scene has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apekit.data.bounds import CHUNK_ELEMENTS
from apekit.data.config import BuilderConfig
from apekit.data.preprocess import MapSegments
from apekit.data.schema import ObjectType
from apekit.typing import NDArrayFloat32, NDArrayInt


@dataclass(frozen=True)
class SampleIndex:
    """The samples of one scene.

    Attributes:
        current_step: ``[S]`` int32 step (on the packed time grid) that is "now".
        center_row: ``[S]`` int32 centre agent's track row.
        agent_rows: ``[S, N]`` int32 kept track rows, centre first, then by distance; -1 pads.
        road_rows: ``[S, R]`` int32 kept segment rows, nearest first; -1 pads.
    """

    current_step: NDArrayInt
    center_row: NDArrayInt
    agent_rows: NDArrayInt
    road_rows: NDArrayInt

    @property
    def num_samples(self) -> int:
        return int(self.current_step.shape[0])


def window_steps(num_steps: int, source_current: int, has_targets: bool, cfg: BuilderConfig) -> np.ndarray:
    """Current steps of the windows a scene yields.

    ``source`` → only the source's current step; ``sliding`` → every ``window_stride`` steps
    from the first step with a full history to the last with ``min_future_valid_steps`` of
    future; ``auto`` → ``source`` when the source designates targets, else ``sliding``.
    """
    mode = cfg.windows
    if mode == "auto":
        mode = "source" if has_targets else "sliding"
    if mode == "source":
        return np.array([source_current], dtype=np.int64)
    first = cfg.past_len - 1
    last = num_steps - 1 - cfg.min_future_valid_steps
    if last < first:
        return np.zeros(0, np.int64)
    return np.arange(first, last + 1, cfg.window_stride, dtype=np.int64)


def _window_count(valid: np.ndarray, start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """Valid-step counts of every track over ``[start, stop)`` per window: ``[W, A]``."""
    csum = np.concatenate([np.zeros((valid.shape[0], 1), np.int64), np.cumsum(valid, axis=1)], axis=1)
    t = valid.shape[1]
    s = np.clip(start, 0, t)
    e = np.clip(stop, 0, t)
    return (csum[:, e] - csum[:, s]).T


def candidate_samples(
    tracks: NDArrayFloat32,
    object_type: np.ndarray,
    tracks_to_predict: np.ndarray,
    source_current: int,
    cfg: BuilderConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """``(current_step [S], centre_row [S])`` of every eligible sample of a scene.

    Centre agents: the source's ``tracks_to_predict`` when it has any (valid at the current
    step, with a valid future step); else tracks of ``cfg.object_types`` valid at the current
    step with ``min_valid_fraction`` valid steps in the window, at least
    ``min_future_valid_steps`` valid future steps, and (vehicles only) moving at least
    ``min_moving_distance_m`` between their first and last valid step in the window.
    """
    valid = tracks[..., 9] > 0.5
    a_count, t_count = valid.shape
    has_targets = tracks_to_predict.size > 0
    steps = window_steps(t_count, source_current, has_targets, cfg)
    if steps.size == 0 or a_count == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    past_start = steps - cfg.past_len + 1
    fut_stop = steps + cfg.future_len + 1
    now_valid = valid[:, steps].T  # [W, A]
    fut_count = _window_count(valid, steps + 1, fut_stop)
    ok = now_valid & (fut_count >= cfg.min_future_valid_steps)
    if has_targets:
        is_target = np.zeros(a_count, bool)
        is_target[tracks_to_predict] = True
        ok &= is_target[None, :]
    else:
        ok &= np.isin(object_type, cfg.object_type_codes)[None, :]
        span = cfg.past_len + cfg.future_len
        win_count = _window_count(valid, past_start, fut_stop)
        ok &= win_count >= np.ceil(cfg.min_valid_fraction * span)
        # Displacement between the first and last valid step inside each window.
        w_all, a_all = np.nonzero(ok)
        step = max(1, CHUNK_ELEMENTS // span)
        for c0 in range(0, w_all.size, step):
            w_idx, a_idx = w_all[c0 : c0 + step], a_all[c0 : c0 + step]
            t_rng = past_start[w_idx, None] + np.arange(span)[None, :]
            inside = (t_rng >= 0) & (t_rng < t_count)
            t_cl = t_rng.clip(0, t_count - 1)
            v = valid[a_idx[:, None], t_cl] & inside
            first_t = t_cl[np.arange(len(w_idx)), v.argmax(axis=1)]
            last_t = t_cl[np.arange(len(w_idx)), span - 1 - v[:, ::-1].argmax(axis=1)]
            disp = np.linalg.norm(tracks[a_idx, last_t, :2] - tracks[a_idx, first_t, :2], axis=1)
            is_vehicle = object_type[a_idx] == int(ObjectType.VEHICLE)
            moving = ~is_vehicle | (disp >= cfg.min_moving_distance_m)
            ok[w_idx[~moving], a_idx[~moving]] = False
    w_idx, a_idx = np.nonzero(ok)
    return steps[w_idx], a_idx


def select_agents(tracks: NDArrayFloat32, current_step: np.ndarray, center_row: np.ndarray, cfg: BuilderConfig) -> NDArrayInt:
    """``[S, N]`` kept track rows per sample: centre first, then by distance at the current step.

    Tracks with no valid step in the sample's history are dropped; tracks invalid at the
    current step sort after every valid one (farthest), as UniTraj does.
    """
    n = cfg.max_num_agents
    s_all = current_step.shape[0]
    valid = tracks[..., 9] > 0.5
    a_count = valid.shape[0]
    if s_all == 0:
        return np.zeros((0, n), np.int32)
    step = max(1, CHUNK_ELEMENTS // max(a_count, 1))
    if s_all > step:
        return np.concatenate([
            select_agents(tracks, current_step[c0 : c0 + step], center_row[c0 : c0 + step], cfg)
            for c0 in range(0, s_all, step)
        ])
    s = s_all
    past_count = _window_count(valid, current_step - cfg.past_len + 1, current_step + 1)  # [S, A]
    pos_now = tracks[:, current_step, :2].transpose(1, 0, 2)  # [S, A, 2]
    center_pos = pos_now[np.arange(s), center_row]  # [S, 2]
    dist = np.linalg.norm(pos_now - center_pos[:, None], axis=2)
    now_valid = valid[:, current_step].T
    dist = np.where(now_valid, dist, 1e9)
    dist = np.where(past_count > 0, dist, np.inf)
    dist[np.arange(s), center_row] = -1.0
    order = np.argsort(dist, axis=1, kind="stable")[:, :n]
    keep = np.take_along_axis(dist, order, axis=1) < np.inf
    rows = np.where(keep, order, -1).astype(np.int32)
    if rows.shape[1] < n:
        rows = np.concatenate([rows, np.full((s, n - rows.shape[1]), -1, np.int32)], axis=1)
    del a_count
    return rows


def select_roads(segments: MapSegments, tracks: NDArrayFloat32, current_step: np.ndarray, center_row: np.ndarray, cfg: BuilderConfig) -> NDArrayInt:
    """``[S, R]`` kept segment rows per sample: the R nearest (by segment centre) within range."""
    r = cfg.max_num_roads
    s = current_step.shape[0]
    m = segments.num_segments
    if s == 0 or m == 0:
        return np.full((s, r), -1, np.int32)
    step = max(1, CHUNK_ELEMENTS // m)
    if s > step:
        return np.concatenate([
            select_roads(segments, tracks, current_step[c0 : c0 + step], center_row[c0 : c0 + step], cfg)
            for c0 in range(0, s, step)
        ])
    center_pos = tracks[center_row, current_step, :2]  # [S, 2]
    dist = np.linalg.norm(segments.center_m[None, :, :2] - center_pos[:, None], axis=2)  # [S, M]
    dist = np.where(dist <= cfg.map_range_m, dist, np.inf)
    if m > r:
        part = np.argpartition(dist, r - 1, axis=1)[:, :r]
        d_part = np.take_along_axis(dist, part, axis=1)
        order = np.take_along_axis(part, np.argsort(d_part, axis=1, kind="stable"), axis=1)
    else:
        order = np.argsort(dist, axis=1, kind="stable")
    keep = np.take_along_axis(dist, order, axis=1) < np.inf
    rows = np.where(keep, order, -1).astype(np.int32)
    if rows.shape[1] < r:
        rows = np.concatenate([rows, np.full((s, r - rows.shape[1]), -1, np.int32)], axis=1)
    return rows
