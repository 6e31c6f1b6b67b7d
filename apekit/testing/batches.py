"""Random UniTraj-format batches with the right keys, dtypes and shapes (for unit tests)."""

from __future__ import annotations

from typing import Any, Dict

import numpy as np
import torch

from apekit.typing import Batch


def random_batch(
    batch_size: int = 4,
    *,
    num_agents: int = 8,
    past_len: int = 21,
    future_len: int = 60,
    num_roads: int = 16,
    num_points: int = 20,
    seed: int = 0,
    valid_fraction: float = 0.9,
) -> Batch:
    """A batch of random but well-formed samples (centre agent at index 0, moving along +x).

    Shapes follow ``../shared/specs/unitraj-batch.md``: ``obj_trajs`` ``[B, N, T, 18 + T]``,
    ``map_polylines`` ``[B, R, P, 29]``, ``center_gt_trajs`` ``[B, F, 4]`` and so on.
    """
    rng = np.random.default_rng(seed)
    B, N, T, F, R, P = batch_size, num_agents, past_len, future_len, num_roads, num_points
    dt = 0.1
    speed = rng.uniform(0.0, 15.0, size=(B, N, 1))
    t_past = (np.arange(T) - (T - 1)) * dt
    pos = np.zeros((B, N, T, 3), np.float32)
    pos[..., 0] = speed * t_past + rng.normal(0, 20, size=(B, N, 1)) * (np.arange(N) > 0)[None, :, None]
    pos[..., 1] = rng.normal(0, 10, size=(B, N, 1)) * (np.arange(N) > 0)[None, :, None]
    mask = rng.random((B, N, T)) < valid_fraction
    mask[:, 0, :] = True
    feats = np.zeros((B, N, T, 18 + T), np.float32)
    feats[..., 0:3] = pos
    feats[..., 3:6] = [4.5, 2.0, 1.6]
    feats[..., 6] = 1.0
    feats[:, 0, :, 9] = 1.0
    feats[..., 11 : 11 + T] = np.eye(T, dtype=np.float32)[None, None]
    feats[..., 11 + T] = t_past - t_past[0]
    feats[..., 12 + T] = 0.0
    feats[..., 13 + T] = 1.0
    feats[..., 14 + T] = speed
    feats *= mask[..., None]
    t_fut = np.arange(1, F + 1) * dt
    fut = np.zeros((B, N, F, 4), np.float32)
    fut[..., 0] = pos[:, :, -1:, 0] + speed * t_fut
    fut[..., 1] = pos[:, :, -1:, 1]
    fut[..., 2] = speed
    fut_mask = np.ones((B, N, F), bool)
    roads = np.zeros((B, R, P, 29), np.float32)
    xs = rng.uniform(-50, 50, size=(B, R, 1)) + np.arange(P) * 1.0
    roads[..., 0] = xs
    roads[..., 1] = rng.uniform(-30, 30, size=(B, R, 1))
    roads[..., 3] = 1.0
    roads[..., 6] = xs - 1.0
    roads[..., 7] = roads[..., 1]
    roads[..., 9 + 2] = 1.0
    road_mask = rng.random((B, R, P)) < valid_fraction
    roads *= road_mask[..., None]
    center_world = np.zeros((B, 10), np.float32)
    center_world[:, 3:6] = [4.5, 2.0, 1.6]
    center_world[:, 7] = speed[:, 0, 0]
    center_world[:, 9] = 1.0
    d: Dict[str, Any] = {
        "obj_trajs": torch.from_numpy(feats),
        "obj_trajs_mask": torch.from_numpy(mask),
        "obj_trajs_pos": torch.from_numpy(pos * mask[..., None]),
        "obj_trajs_last_pos": torch.from_numpy(pos[:, :, -1]),
        "track_index_to_predict": torch.zeros(B, dtype=torch.int64),
        "center_objects_world": torch.from_numpy(center_world),
        "center_objects_id": [f"agent{i}" for i in range(B)],
        "center_objects_type": torch.ones(B, dtype=torch.int64),
        "map_center": torch.zeros(B, 3),
        "obj_trajs_future_state": torch.from_numpy(fut),
        "obj_trajs_future_mask": torch.from_numpy(fut_mask),
        "center_gt_trajs": torch.from_numpy(fut[:, 0].copy()),
        "center_gt_trajs_mask": torch.ones(B, F, dtype=torch.bool),
        "center_gt_final_valid_idx": torch.full((B,), float(F - 1)),
        "center_gt_trajs_src": torch.zeros(B, T + F, 10),
        "map_polylines": torch.from_numpy(roads),
        "map_polylines_mask": torch.from_numpy(road_mask),
        "map_polylines_center": torch.from_numpy(roads[..., :3].mean(axis=2)),
        "scenario_id": [f"scn{i}" for i in range(B)],
        "dataset_name": ["random"] * B,
        "kalman_difficulty": torch.zeros(B, 3),
        "trajectory_type": torch.ones(B, dtype=torch.int64),
        "dt_s": torch.full((B,), dt),
    }
    return {"batch_size": B, "input_dict": d}
