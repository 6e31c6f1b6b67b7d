"""Random UniTraj-format batches with the right keys, dtypes and shapes (for unit tests)."""

from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch

from apekit.data.layout import DEFAULT_DT_S, FUTURE, MAP, WORLD, agent_columns
from apekit.data.geometry import BatchGeometry
from apekit.data.schema import MapFeatureType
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
    geometry: Optional[BatchGeometry] = None,
) -> Batch:
    """A batch of random but well-formed samples (centre agent at index 0, moving along +x).

    Shapes follow ``../shared/specs/unitraj-batch.md`` (:data:`apekit.data.geometry.BATCH_SPEC`):
    ``obj_trajs`` ``[B, N, T, 18 + T]``, ``map_polylines`` ``[B, R, P, 29]``, ``center_gt_trajs``
    ``[B, F, 4]`` and so on. ``geometry`` (a :class:`~apekit.data.geometry.BatchGeometry`), when
    given, sets N, T, F, R, P and the step length instead of the keywords (default step 0.1 s).
    """
    B, N, T, F, R, P, dt = _dimensions(batch_size, num_agents, past_len, future_len, num_roads,
                                       num_points, geometry)
    # One generator, drawn from in a fixed order: agents first, then the map.
    rng = np.random.default_rng(seed)
    c = agent_columns(T)
    speed, pos, mask, feats = _agent_history(rng, B, N, T, dt, valid_fraction)
    fut, fut_mask = _agent_future(pos[:, :, -1:, c.x], pos[:, :, -1:, c.y], speed, F, dt)
    roads, road_mask = _map_polylines(rng, B, R, P, valid_fraction)
    d: Dict[str, Any] = {
        "obj_trajs": torch.from_numpy(feats),
        "obj_trajs_mask": torch.from_numpy(mask),
        "obj_trajs_pos": torch.from_numpy(pos * mask[..., None]),
        "obj_trajs_last_pos": torch.from_numpy(pos[:, :, -1]),
        "track_index_to_predict": torch.zeros(B, dtype=torch.int64),
        "center_objects_world": torch.from_numpy(_centre_world(speed)),
        "center_objects_id": [f"agent{i}" for i in range(B)],
        "center_objects_type": torch.ones(B, dtype=torch.int64),
        "map_center": torch.zeros(B, 3),
        "obj_trajs_future_state": torch.from_numpy(fut),
        "obj_trajs_future_mask": torch.from_numpy(fut_mask),
        "center_gt_trajs": torch.from_numpy(fut[:, 0].copy()),
        "center_gt_trajs_mask": torch.ones(B, F, dtype=torch.bool),
        "center_gt_final_valid_idx": torch.full((B,), float(F - 1)),
        "center_gt_trajs_src": torch.zeros(B, T + F, WORLD.dim),
        "map_polylines": torch.from_numpy(roads),
        "map_polylines_mask": torch.from_numpy(road_mask),
        "map_polylines_center": torch.from_numpy(roads[..., MAP.position].mean(axis=2)),
        "scenario_id": [f"scn{i}" for i in range(B)],
        "dataset_name": ["random"] * B,
        "kalman_difficulty": torch.zeros(B, 3),
        "trajectory_type": torch.ones(B, dtype=torch.int64),
        "dt_s": torch.full((B,), dt),
    }
    return {"batch_size": B, "input_dict": d}


def _dimensions(batch_size: int, num_agents: int, past_len: int, future_len: int, num_roads: int,
                num_points: int, geometry: Optional[BatchGeometry]) -> Tuple[int, int, int, int, int, int, float]:
    """``(B, N, T, F, R, P, dt)``: from the keywords, or from ``geometry`` when given."""
    B, N, T, F, R, P = batch_size, num_agents, past_len, future_len, num_roads, num_points
    dt = DEFAULT_DT_S
    if geometry is not None:
        g = BatchGeometry.coerce(geometry)
        N, T, F, R, P, dt = (g.max_num_agents, g.past_len, g.future_len, g.max_num_roads,
                             g.num_points_per_polyline, g.dt_s)
    return B, N, T, F, R, P, dt


def _agent_history(rng: np.random.Generator, B: int, N: int, T: int, dt: float,
                   valid_fraction: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Agents moving along +x at a random speed: ``speed`` ``[B, N, 1]`` (m/s), positions
    ``[B, N, T, 3]`` (the centre agent, index 0, ends at the origin), validity ``[B, N, T]``
    (the centre agent always valid) and ``obj_trajs`` features ``[B, N, T, 18 + T]`` (zero
    where invalid). Draws four arrays from ``rng``, in this order."""
    c = agent_columns(T)
    speed = rng.uniform(0.0, 15.0, size=(B, N, 1))
    t_past = (np.arange(T) - (T - 1)) * dt
    pos = np.zeros((B, N, T, 3), np.float32)
    pos[..., c.x] = speed * t_past + rng.normal(0, 20, size=(B, N, 1)) * (np.arange(N) > 0)[None, :, None]
    pos[..., c.y] = rng.normal(0, 10, size=(B, N, 1)) * (np.arange(N) > 0)[None, :, None]
    mask = rng.random((B, N, T)) < valid_fraction
    mask[:, 0, :] = True
    feats = np.zeros((B, N, T, c.dim), np.float32)
    feats[..., c.position] = pos
    feats[..., c.size] = [4.5, 2.0, 1.6]
    feats[..., c.vehicle] = 1.0
    feats[:, 0, :, c.is_centre] = 1.0
    feats[..., c.time_onehot] = np.eye(T, dtype=np.float32)[None, None]
    feats[..., c.timestamp] = t_past - t_past[0]
    feats[..., c.heading_sin] = 0.0
    feats[..., c.heading_cos] = 1.0
    feats[..., c.vx] = speed
    feats *= mask[..., None]
    return speed, pos, mask, feats


def _agent_future(last_x: np.ndarray, last_y: np.ndarray, speed: np.ndarray, F: int,
                  dt: float) -> Tuple[np.ndarray, np.ndarray]:
    """Every agent's future ``[B, N, F, 4]`` at constant speed along +x from its last position
    (``last_x``, ``last_y`` ``[B, N, 1]``), all valid ``[B, N, F]``. Draws nothing."""
    B, N = speed.shape[:2]
    t_fut = np.arange(1, F + 1) * dt
    fut = np.zeros((B, N, F, FUTURE.dim), np.float32)
    fut[..., FUTURE.x] = last_x + speed * t_fut
    fut[..., FUTURE.y] = last_y
    fut[..., FUTURE.vx] = speed
    fut_mask = np.ones((B, N, F), bool)
    return fut, fut_mask


def _map_polylines(rng: np.random.Generator, B: int, R: int, P: int,
                   valid_fraction: float) -> Tuple[np.ndarray, np.ndarray]:
    """R straight lanes along +x of P points 1 m apart, ``[B, R, P, 29]`` (zero where invalid),
    and their validity ``[B, R, P]``. Draws three arrays from ``rng``, in this order."""
    roads = np.zeros((B, R, P, MAP.dim), np.float32)
    xs = rng.uniform(-50, 50, size=(B, R, 1)) + np.arange(P) * 1.0
    roads[..., MAP.x] = xs
    roads[..., MAP.y] = rng.uniform(-30, 30, size=(B, R, 1))
    roads[..., MAP.direction_x] = 1.0
    roads[..., MAP.prev_x] = xs - 1.0
    roads[..., MAP.prev_y] = roads[..., MAP.y]
    roads[..., MAP.type_column(MapFeatureType.LANE_SURFACE_STREET)] = 1.0
    road_mask = rng.random((B, R, P)) < valid_fraction
    roads *= road_mask[..., None]
    return roads, road_mask


def _centre_world(speed: np.ndarray) -> np.ndarray:
    """The centre agents' world state ``[B, WORLD.dim]``: nominal box, speed along +x, valid."""
    center_world = np.zeros((speed.shape[0], WORLD.dim), np.float32)
    center_world[:, WORLD.size] = [4.5, 2.0, 1.6]
    center_world[:, WORLD.vx] = speed[:, 0, 0]
    center_world[:, WORLD.valid] = 1.0
    return center_world


def mask_to_centre_agent_only(batch: dict) -> dict:
    """In place: no map, no neighbours, and the centre agent (row 0) observed at its last step
    only — the near-empty scene every conformance check must survive. Returns ``batch``."""
    d = batch["input_dict"]
    d["map_polylines_mask"][:] = False
    d["map_polylines"][:] = 0.0
    d["obj_trajs_mask"][:, 1:] = False
    d["obj_trajs"][:, 1:] = 0.0
    d["obj_trajs_mask"][:, 0, :-1] = False
    d["obj_trajs"][:, 0, :-1] = 0.0
    return batch
