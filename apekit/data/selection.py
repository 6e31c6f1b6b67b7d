"""Which samples a scene yields, and which agents and map segments each sample keeps.

All functions work on one scene's packed arrays (:mod:`apekit.data.preprocess`) and are
vectorised over the scene's samples: distance matrices ``[S, A]`` and ``[S, M]`` with
``argpartition``/``argsort``, window validity from cumulative sums.

A sample is ``(current_step, centre_row)``: the centre agent's row in the packed tracks and the
step that becomes index ``T-1`` of the history.

Map segments per sample, by ``BuilderConfig.map_selection``: :func:`select_roads` (apekit's
pieces: the R nearest within ``map_range_m``), :func:`select_roads_ahead` (UniTraj's
``manually_split_lane: True``), :func:`select_box_pieces` (UniTraj's ``manually_split_lane:
False``: the pieces themselves depend on the sample).

The pairwise matrices are computed in chunks of samples of at most
:data:`~apekit.data.bounds.CHUNK_ELEMENTS` entries, so memory stays bounded however many
samples, agents or segments a scene has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from apekit.data.bounds import CHUNK_ELEMENTS
from apekit.data.config import BuilderConfig
from apekit.data.preprocess import MapSegments, segment_point_index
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


def _ahead(tracks: NDArrayFloat32, current_step: np.ndarray, center_row: np.ndarray, offset_m: float):
    """``(xy [S, 2], cos [S], sin [S])``: the point ``offset_m`` ahead of each centre agent
    along its heading (float64), and the heading's cosine and sine."""
    state = tracks[center_row, current_step].astype(np.float64)
    c, s = np.cos(state[:, 6]), np.sin(state[:, 6])
    return state[:, :2] + offset_m * np.stack([c, s], axis=1), c, s


def _pad_rows(rows: np.ndarray, r: int) -> NDArrayInt:
    rows = rows.astype(np.int32)
    if rows.shape[1] < r:
        rows = np.concatenate([rows, np.full((rows.shape[0], r - rows.shape[1]), -1, np.int32)], axis=1)
    return rows


def select_roads_ahead(segments: MapSegments, tracks: NDArrayFloat32, current_step: np.ndarray,
                       center_row: np.ndarray, cfg: BuilderConfig) -> NDArrayInt:
    """``[S, R]`` segment rows per sample by UniTraj's ``get_manually_split_map_data`` rule: when
    the scene has more than R segments, the R whose centre (mean of its points) is nearest the
    point ``map_center_offset_m`` ahead of the agent, nearest first; otherwise every segment, in
    map order (no range limit in either case)."""
    r = cfg.max_num_roads
    s = current_step.shape[0]
    m = segments.num_segments
    if s == 0 or m == 0:
        return np.full((s, r), -1, np.int32)
    if m <= r:
        return _pad_rows(np.tile(np.arange(m), (s, 1)), r)
    step = max(1, CHUNK_ELEMENTS // m)
    if s > step:
        return np.concatenate([
            select_roads_ahead(segments, tracks, current_step[c0 : c0 + step], center_row[c0 : c0 + step], cfg)
            for c0 in range(0, s, step)
        ])
    ahead, _, _ = _ahead(tracks, current_step, center_row, cfg.map_center_offset_m)
    centre = segments.center_m[:, :2].astype(np.float64)
    dist = np.hypot(centre[None, :, 0] - ahead[:, None, 0], centre[None, :, 1] - ahead[:, None, 1])  # [S, M]
    part = np.argpartition(dist, r - 1, axis=1)[:, :r]
    order = np.take_along_axis(part, np.argsort(np.take_along_axis(dist, part, axis=1), axis=1, kind="stable"), axis=1)
    return order.astype(np.int32)


@njit(cache=True, nogil=True)
def _box_runs_kernel(xy, first, ox, oy, cos, sin, off, half, lx, ly, run_at, run_sample, run_point):  # pragma: no cover
    q = xy.shape[0]
    k = 0
    runs = 0
    last = -2  # flat index of the last inside point
    for i in range(ox.shape[0]):
        c = cos[i]
        s = sin[i]
        ns = -s
        for j in range(q):
            dx = xy[j, 0] - ox[i]
            dy = xy[j, 1] - oy[i]
            x = c * dx + s * dy
            y = ns * dx + c * dy
            if abs(x - off) < half and abs(y) < half:
                f = i * q + j
                if f != last + 1 or first[j]:
                    run_at[runs] = k
                    run_sample[runs] = i
                    run_point[runs] = j
                    runs += 1
                last = f
                lx[k] = x
                ly[k] = y
                k += 1
    return k, runs


def _box_runs(xy: np.ndarray, first: np.ndarray, ox: np.ndarray, oy: np.ndarray, cos: np.ndarray,
              sin: np.ndarray, off: float, half: float):
    """The map points inside each sample's box and the runs they form.

    A point is inside when, in the sample's centre frame (float64 metres: ``lx = cos·dx +
    sin·dy``, ``ly = −sin·dx + cos·dy``), ``|lx − off| < half`` and ``|ly| < half``; the inside
    points, sample after sample and in point order, form runs — a run starts at a feature's first
    point (``first``) or after a point that is not inside.

    Args:
        xy: ``[Q, 2]`` float64 map points (world frame, metres).
        first: ``[Q]`` bool, the point starts a feature.
        ox, oy, cos, sin: ``[n]`` float64 each sample's centre position and heading's cosine, sine.

    Returns:
        ``(lx [K], ly [K], run_at [U], run_sample [U], run_point [U])``: the inside points in the
        centre frame, and each run's first position among them, its sample and its first point.
    """
    n, q = ox.shape[0], xy.shape[0]
    if xy.shape != (q, 2) or np.shape(first) != (q,) or not ox.shape == oy.shape == cos.shape == sin.shape == (n,):
        raise ValueError(f"box points: xy {list(xy.shape)}, first {list(np.shape(first))} and the [n] centres "
                         "disagree in shape")
    lx, ly = np.empty(n * q, np.float64), np.empty(n * q, np.float64)
    run_at, run_sample, run_point = (np.empty(n * q, np.int64) for _ in range(3))
    k, u = _box_runs_kernel(np.ascontiguousarray(xy), np.ascontiguousarray(first, bool), ox, oy, cos, sin,
                            float(off), float(half), lx, ly, run_at, run_sample, run_point)
    return lx[:k], ly[:k], run_at[:u], run_sample[:u], run_point[:u]


def select_box_pieces(features: MapSegments, tracks: NDArrayFloat32, current_step: np.ndarray,
                      center_row: np.ndarray, cfg: BuilderConfig) -> tuple[MapSegments, NDArrayInt]:
    """Per-sample pieces by UniTraj's ``get_map_data`` rule (``manually_split_lane: False``).

    In each centre agent's frame, the points of every feature with
    ``|x − map_center_offset_m| < map_range_m`` and ``|y| < map_range_m`` form runs (maximal
    stretches of consecutive points of one feature); a run of more than P points is thinned to P
    (:func:`~apekit.data.preprocess.segment_point_index`). Runs are ranked by UniTraj's distance,
    the sum over the P slots of the distance of each point to the point ahead, an empty slot
    counting as a point at the agent (``|offset|``), over the number of kept points; the R
    smallest are kept, smallest first (ties keep UniTraj's order: lanes, road lines and edges,
    stop signs, crosswalks and speed bumps, each in map order, a feature's runs in order).

    Args:
        features: one segment per whole feature (:func:`~apekit.data.preprocess.split_polylines`
            with ``mode="unitraj_box"``), in UniTraj's order.

    Returns:
        ``(pieces, rows)``: the distinct pieces of all samples over the same point table, and
        ``[S, R]`` int32 rows into them (-1 pads).
    """
    r, p = cfg.max_num_roads, cfg.num_points_per_polyline
    s_all = current_step.shape[0]
    q = features.point_xyz.shape[0]
    empty = (features.with_segments(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 3))),
             np.full((s_all, r), -1, np.int32))
    if s_all == 0 or q == 0 or features.num_segments == 0:
        return empty
    # Feature of every point, and its rank in UniTraj's order.
    rank_of_point = np.full(q, -1, np.int64)
    owner = np.repeat(np.arange(features.num_segments), features.count)
    pos = np.repeat(features.start.astype(np.int64), features.count) + (
        np.arange(owner.size) - np.repeat(np.concatenate([[0], np.cumsum(features.count)[:-1]]), features.count))
    rank_of_point[pos] = owner
    first = np.zeros(q, bool)
    first[features.start] = True
    xy = features.point_xyz[:, :2].astype(np.float64)
    off = float(cfg.map_center_offset_m)
    half = float(cfg.map_range_m)
    starts, counts, rows_out = [], [], []
    step = max(1, CHUNK_ELEMENTS // (2 * q))  # a few [n, Q] float64 arrays at a time
    n_pieces = 0
    for c0 in range(0, s_all, step):
        cs, cr = current_step[c0 : c0 + step], center_row[c0 : c0 + step]
        n_s = cs.shape[0]
        state = tracks[cr, cs].astype(np.float64)
        # the points inside each sample's box, in the centre frame, and their runs (one
        # compiled pass over [n, Q]; nothing of that size is kept): a run starts at a feature's
        # first point or after a point outside the box
        lx, ly, run_c, sample, q0 = _box_runs(xy, first, state[:, 0].copy(), state[:, 1].copy(),
                                              np.cos(state[:, 6]), np.sin(state[:, 6]), off, half)
        n = np.diff(np.append(run_c, lx.size))
        # UniTraj's ranking distance of every run.
        d = np.hypot(lx - off, ly)
        del lx, ly
        total = np.add.reduceat(d, run_c) if run_c.size else np.zeros(0)
        long = np.flatnonzero(n > p)
        if long.size:
            idx, _ = segment_point_index(q0[long], n[long], p)
            total[long] = d[run_c[long][:, None] + (idx - q0[long][:, None])].sum(axis=1)
        kept = np.minimum(n, p)
        dist = (total + (p - kept) * abs(off)) / kept
        # Per sample: UniTraj's order, then by distance (stable), the first R.
        order = np.lexsort((q0, rank_of_point[q0], dist, sample))
        sample, q0, n = sample[order], q0[order], n[order]
        counts_per = np.bincount(sample, minlength=n_s)
        first_of = np.concatenate([[0], np.cumsum(counts_per)[:-1]])
        j = np.arange(sample.size) - first_of[sample]
        take = j < r
        rows = np.full((n_s, r), -1, np.int64)
        rows[sample[take], j[take]] = n_pieces + np.arange(int(take.sum()))
        n_pieces += int(take.sum())
        starts.append(q0[take])
        counts.append(n[take])
        rows_out.append(rows)
    start = np.concatenate(starts)
    count = np.concatenate(counts)
    rows = np.concatenate(rows_out)
    if start.size == 0:
        return empty
    # Samples of a scene share pieces: keep each distinct run once.
    key = start.astype(np.int64) * (q + 1) + count
    uniq, inverse = np.unique(key, return_inverse=True)
    u_start, u_count = np.divmod(uniq, q + 1)
    rows = np.where(rows >= 0, inverse.reshape(-1)[np.maximum(rows, 0)], -1).astype(np.int32)
    idx, valid = segment_point_index(u_start, u_count, p)
    pts = np.where(valid[..., None], features.point_xyz[idx], np.float32(0.0))
    centre = (pts.sum(axis=1) / np.maximum(valid.sum(axis=1, keepdims=True), 1)).astype(np.float32)
    return features.with_segments(u_start, u_count, u_start, centre), rows
