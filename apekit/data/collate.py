"""Load-time assembly of UniTraj-format batches from a :class:`~apekit.data.store.SampleStore`.

One call gathers every sample of a batch with fancy indexing over the flat store and applies
the agent-centric transform to all of them at once: no Python loop over samples, agents, time
steps or points (only the string fields are built with list comprehensions).

The keys, dtypes and shapes are those of ``../shared/specs/unitraj-batch.md`` (listed in
:data:`apekit.data.batch.BATCH_SPEC`), with these documented choices:

- ``center_gt_trajs_mask`` is bool (UniTraj: float32); ``center_gt_final_valid_idx`` is float32
  as in UniTraj, ``-1`` when no future step is valid.
- The timestamp column (:attr:`~apekit.data.layout.AgentColumns.timestamp`) is seconds since the
  first history step of the window.

- ``dt_s`` ``[B]`` float32 is an apekit addition: the step length of the sample.
- ``center_objects_type`` is a numpy int64 array, as in UniTraj's batches, when
  ``BuilderConfig.center_objects_type_numpy`` (the ``unitraj-*`` presets), else a torch tensor.
- With ``BuilderConfig.map_encoding = "type_index"`` (opt-in) ``map_polylines`` is ``[B, R, P, 9]``
  and ``map_polylines_type`` ``[B, R, P]`` int8 holds each point's type code
  (:mod:`apekit.data.map_encoding`; :func:`~apekit.data.map_encoding.with_dense_map` gives the
  29-column layout back, bit-identical).

Map polylines: each segment is a run of the scene's map-point table (:func:`segment_point_index`
thins a run longer than P as UniTraj does). ``map_selection="pieces"`` takes the previous point
of a piece's first point from the table and the direction as the unit step from the previous
point; the unitraj rules use the first point as its own previous point and the direction stored
per point, along the feature's own polyline (UniTraj's ``get_polyline_dir``). ``map_z`` zeroes
z after the previous points are taken (``"zero"``: columns 2 and 8, ``"unitraj"``: column 2).

Every column is written through the named layout of :mod:`apekit.data.layout`.

A store none of whose scenes has a map segment gives all-invalid map polylines. With
``APEKIT_CHECK_BATCHES=1`` every assembled float array is checked finite
(:func:`apekit.data.batch.check_batch_finite`).
"""

from __future__ import annotations

from typing import Any, Dict, Sequence

import numpy as np
import torch

from apekit.data.batch import batch_checks_enabled, check_batch_finite
from apekit.data.config import BuilderConfig
from apekit.data.layout import FUTURE, MAP, WORLD, agent_columns
from apekit.data.map_encoding import COMPACT_MAP_DIM, MAP_TYPE_KEY
from apekit.data.memory import reuse_freed_memory
from apekit.data.preprocess import segment_point_index
from apekit.data.schema import ObjectType
from apekit.data.store import SampleStore


def _rotate(x: np.ndarray, y: np.ndarray, cos: np.ndarray, sin: np.ndarray):
    return cos * x + sin * y, -sin * x + cos * y


def assemble_numpy(store: SampleStore, ids: Sequence[int], cfg: BuilderConfig) -> Dict[str, Any]:
    """The ``input_dict`` of a batch as numpy arrays (and lists of strings)."""
    reuse_freed_memory()
    a = store.arrays
    ids = np.asarray(ids, dtype=np.int64)
    B = ids.shape[0]
    T, F = cfg.past_len, cfg.future_len
    scn = a["sample_scene"][ids].astype(np.int64)
    cur = a["sample_current_step"][ids].astype(np.int64)
    rows = np.asarray(a["sample_agent_rows"][ids], dtype=np.int64)  # [B, N]
    N = rows.shape[1]
    n_steps = a["scene_num_steps"][scn]  # [B]
    rel = np.arange(-T + 1, F + 1)
    t_idx = cur[:, None] + rel[None, :]  # [B, T+F]
    in_t = (t_idx >= 0) & (t_idx < n_steps[:, None])
    t_cl = np.clip(t_idx, 0, n_steps[:, None] - 1)
    agent_ok = rows >= 0
    rows_cl = np.where(agent_ok, rows, 0)
    flat = (a["scene_state_offset"][scn][:, None, None] + rows_cl[:, :, None] * n_steps[:, None, None]
            + t_cl[:, None, :])
    # np.take, not fancy indexing: the same rows, faster on the (memory-mapped) table
    win = np.take(a["track_states"], flat.reshape(-1), axis=0).reshape(B, N, T + F, WORLD.dim)
    valid = (win[..., WORLD.valid] > 0.5) & agent_ok[:, :, None] & in_t[:, None, :]

    center_world = win[:, 0, T - 1].copy()  # [B, 10] the centre agent at the current step
    cx, cy, cz, ch = (center_world[:, i][:, None, None] for i in (WORLD.x, WORLD.y, WORLD.z, WORLD.heading))
    cos, sin = np.cos(ch), np.sin(ch)
    lx, ly = _rotate(win[..., WORLD.x] - cx, win[..., WORLD.y] - cy, cos, sin)
    lvx, lvy = _rotate(win[..., WORLD.vx], win[..., WORLD.vy], cos, sin)
    lz = win[..., WORLD.z] - cz
    lh = win[..., WORLD.heading] - ch
    vmask = valid.astype(np.float32)

    # ---- past features [B, N, T, 18 + T]
    c = agent_columns(T)
    pv = vmask[:, :, :T]
    obj = np.zeros((B, N, T, c.dim), np.float32)
    obj[..., c.x] = lx[:, :, :T]
    obj[..., c.y] = ly[:, :, :T]
    if not cfg.zero_masked_attributes:
        obj[..., c.z] = lz[:, :, :T]
        obj[..., c.size] = win[:, :, :T, WORLD.size]
    otype = a["track_object_type"][a["scene_track_offset"][scn][:, None] + rows_cl]  # [B, N]
    for col, code in ((c.vehicle, ObjectType.VEHICLE), (c.pedestrian, ObjectType.PEDESTRIAN),
                      (c.cyclist, ObjectType.CYCLIST)):
        obj[..., col] = (otype == int(code))[:, :, None]
    obj[:, 0, :, c.is_centre] = 1.0
    obj[..., c.is_sdc] = (rows == a["scene_sdc_row"][scn][:, None])[:, :, None]
    obj[..., c.time_onehot] = np.eye(T, dtype=np.float32)
    obj[..., c.timestamp] = np.arange(T, dtype=np.float32) * cfg.dt_s
    obj[..., c.heading_sin] = np.sin(lh[:, :, :T])
    obj[..., c.heading_cos] = np.cos(lh[:, :, :T])
    obj[..., c.vx] = lvx[:, :, :T]
    obj[..., c.vy] = lvy[:, :, :T]
    acc_x = np.diff(lvx[:, :, :T], axis=2, prepend=lvx[:, :, :1]) / cfg.dt_s
    acc_y = np.diff(lvy[:, :, :T], axis=2, prepend=lvy[:, :, :1]) / cfg.dt_s
    # Acceleration Δv/dt only where this and the previous step are valid (else 0).
    both = pv * np.concatenate([pv[:, :, :1] * 0, pv[:, :, :-1]], axis=2)
    obj[..., c.ax] = acc_x * both
    obj[..., c.ay] = acc_y * both
    obj *= pv[..., None]
    past_mask = valid[:, :, :T]
    pos = np.stack([lx[:, :, :T], ly[:, :, :T], lz[:, :, :T]], axis=-1) * pv[..., None]  # x, y, z
    has_past = past_mask.any(axis=2)
    last_t = T - 1 - np.argmax(past_mask[:, :, ::-1], axis=2)
    last_pos = np.take_along_axis(pos, last_t[:, :, None, None], axis=2)[:, :, 0] * has_past[..., None]

    # ---- futures
    fv = vmask[:, :, T:]
    fut = np.empty((B, N, F, FUTURE.dim), np.float32)
    fut[..., FUTURE.x], fut[..., FUTURE.y] = lx[:, :, T:], ly[:, :, T:]
    fut[..., FUTURE.vx], fut[..., FUTURE.vy] = lvx[:, :, T:], lvy[:, :, T:]
    fut *= fv[..., None]
    fut_mask = valid[:, :, T:]
    gt_mask = fut_mask[:, 0]
    any_gt = gt_mask.any(axis=1)
    final_idx = np.where(any_gt, F - 1 - np.argmax(gt_mask[:, ::-1], axis=1), -1).astype(np.float32)
    src = win[:, 0].copy()
    src[~valid[:, 0]] = 0.0

    # ---- map [B, R, P, 29]
    mp, pmask, mcenter, mtype = _map_polylines(a, scn, np.asarray(a["sample_road_rows"][ids], dtype=np.int64),
                                               center_world, cfg)

    track_ids = store.track_ids
    center_rows = a["sample_center_row"][ids]
    return {
        "obj_trajs": obj,
        "obj_trajs_mask": past_mask,
        "obj_trajs_pos": pos.astype(np.float32),
        "obj_trajs_last_pos": last_pos.astype(np.float32),
        "track_index_to_predict": np.zeros(B, np.int64),
        "center_objects_world": center_world.astype(np.float32),
        "center_objects_id": [track_ids[s][r] for s, r in zip(scn.tolist(), center_rows.tolist())],
        "center_objects_type": otype[:, 0].astype(np.int64),  # stays numpy in assemble_batch if configured
        "map_center": np.asarray(a["scene_map_center"][scn], np.float32),
        "obj_trajs_future_state": fut.astype(np.float32),
        "obj_trajs_future_mask": fut_mask,
        "center_gt_trajs": fut[:, 0].astype(np.float32),
        "center_gt_trajs_mask": gt_mask,
        "center_gt_final_valid_idx": final_idx,
        "center_gt_trajs_src": src.astype(np.float32),
        "map_polylines": mp,
        "map_polylines_mask": pmask,
        "map_polylines_center": mcenter.astype(np.float32),
        **({} if mtype is None else {MAP_TYPE_KEY: mtype}),
        "scenario_id": [store.scenario_ids[s] for s in scn.tolist()],
        "dataset_name": [store.dataset_names[s] for s in scn.tolist()],
        "kalman_difficulty": np.asarray(a["sample_kalman_difficulty"][ids], np.float32),
        "trajectory_type": np.asarray(a["sample_trajectory_type"][ids], np.int64),
        "dt_s": np.full(B, cfg.dt_s, np.float32),
    }


# the planes of _map_polylines are written as one block: position, direction, previous position
assert (MAP.position, MAP.direction, MAP.prev_position) == (slice(0, 3), slice(3, 6), slice(6, 9))


def _map_polylines(a: Dict[str, np.ndarray], scn: np.ndarray, road: np.ndarray, center_world: np.ndarray,
                   cfg: BuilderConfig):
    """``(map_polylines [B, R, P, 29], map_polylines_mask [B, R, P], map_polylines_center [B, R, 3],
    None)`` of the samples whose scenes are ``scn`` ``[B]`` and road rows ``road`` ``[B, R]`` (−1:
    none); with ``cfg.map_encoding == "type_index"`` ``map_polylines`` is ``[B, R, P, 9]`` and the
    last item the ``[B, R, P]`` int8 type codes (−1: no point), :mod:`apekit.data.map_encoding`.

    The runs of the point table become ``[B, R, P]`` point indices; the points are gathered and
    rotated component-major (``[B, 9, R·P]``: position, direction, previous position, each a
    long contiguous plane, so every elementwise pass runs over long rows), then written into the
    29-column layout in one strided copy, and the type one-hot set by one flat scatter. The
    rotation is the same batched ``matmul`` (transposed) as a row-vector rotation by −heading.
    """
    B, R = road.shape
    P = cfg.num_points_per_polyline
    road_ok = road >= 0
    seg = np.where(road_ok, a["scene_segment_offset"][scn][:, None] + road, 0)
    m = _map_arrays(a)
    point0 = a["scene_point_offset"][scn][:, None]  # [B, 1]
    count = np.where(road_ok, m["segment_count"][seg], 0)
    pidx, pmask = segment_point_index(point0 + m["segment_start"][seg], count, P)  # [B, R, P]
    RP = R * P
    rot = np.zeros((B, 3, 3), np.float32)  # row-vector rotation by -heading
    ch0, sh0 = np.cos(center_world[:, WORLD.heading]), np.sin(center_world[:, WORLD.heading])
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = ch0, -sh0, sh0, ch0, 1.0
    rot_t = np.ascontiguousarray(rot.transpose(0, 2, 1))  # column-vector form, for [B, 3, RP] planes
    origin = center_world[:, None, WORLD.position]  # [B, 1, 3]
    flat = pidx.reshape(-1)
    planes = np.empty((B, 9, R, P), np.float32)  # position, direction, previous position
    flat_planes = planes.reshape(B, 9, RP)
    # gathered point-major, made component-major by one contiguous transpose, then shifted in
    # place (a broadcast subtract that reads the transposed view directly costs ~2x)
    rel = np.ascontiguousarray(np.take(m["map_point_xyz"], flat, axis=0).T).reshape(3, B, RP)
    rel -= origin.transpose(2, 0, 1)
    np.matmul(rot_t, rel.transpose(1, 0, 2), out=flat_planes[:, 0:3])
    valid = pmask[:, None].astype(np.float32)  # [B, 1, R, P]
    local, direction, prev = planes[:, 0:3], planes[:, 3:6], planes[:, 6:9]
    local *= valid
    prev[..., 1:] = local[..., :-1]
    if cfg.map_selection == "pieces":
        # apekit's pieces: the previous point is the real one before a piece, the direction
        # the unit step from it.
        prev_idx = np.where(road_ok, point0 + m["segment_prev"][seg], 0)
        first = np.matmul(np.asarray(m["map_point_xyz"][prev_idx.reshape(-1)]).reshape(B, R, 3) - origin, rot)
        prev[..., 0] = first.transpose(0, 2, 1)
        prev *= valid
        np.subtract(local, prev, out=direction)
        dx, dy, dz = direction[:, 0], direction[:, 1], direction[:, 2]
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)[:, None]
        direction /= np.where(norm > 1e-6, norm, np.inf)
    else:
        # UniTraj: a piece's first point is its own previous point; the direction is the one
        # along the feature's own polyline, before any cut or thinning.
        prev[..., 0] = local[..., 0]
        prev *= valid
        dirs = np.take(m["map_point_dir"], flat, axis=0).T.reshape(3, B, RP).transpose(1, 0, 2)
        np.matmul(rot_t, dirs, out=flat_planes[:, 3:6])
        direction *= valid
    if cfg.map_z != "keep":  # UniTraj's masked_attributes z_axis (after the previous points)
        local[:, 2] = 0.0
        if cfg.map_z == "zero":
            prev[:, 2] = 0.0
    # Mean of the (kept) points = the stored world-frame segment centre, rotated.
    mcenter = np.matmul(np.asarray(m["segment_center"][seg]).reshape(B, R, 3) - origin, rot) * road_ok[..., None]
    if cfg.map_encoding == "type_index":  # every element written: no zero-fill, no one-hot
        mp = np.empty((B, R, P, COMPACT_MAP_DIM), np.float32)
        mp[...] = planes.transpose(0, 2, 3, 1)
        codes = np.take(m["map_point_type"], flat).reshape(B, R, P)
        return mp, pmask, mcenter, np.where(pmask, codes, -1).astype(np.int8)
    mp = np.zeros((B, R, P, MAP.dim), np.float32)
    mp[..., MAP.position.start:MAP.prev_position.stop] = planes.transpose(0, 2, 3, 1)
    ptype = np.asarray(m["map_point_type"][flat]).astype(np.int64)
    flat_valid = np.flatnonzero(pmask)
    mp.reshape(-1)[flat_valid * MAP.dim + MAP.type_offset + ptype[flat_valid]] = 1.0
    return mp, pmask, mcenter, None


_SEGMENT_ARRAYS = ("segment_start", "segment_count", "segment_prev", "segment_center")
_POINT_ARRAYS = ("map_point_xyz", "map_point_dir", "map_point_type")


def _map_arrays(a: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """The store's segment and map-point arrays; one empty segment and one zero point when the
    store has none, so that the gather of padded rows (index 0, masked out) never indexes an
    empty array."""
    out = {}
    for names in (_SEGMENT_ARRAYS, _POINT_ARRAYS):
        empty = a[names[0]].shape[0] == 0
        for k in names:
            out[k] = np.zeros((1,) + a[k].shape[1:], a[k].dtype) if empty else a[k]
    return out


#: Keys a collated batch may keep as numpy arrays (UniTraj's ``collate_fn`` turns
#: ``center_objects_type`` back into numpy; ``BuilderConfig.center_objects_type_numpy``).
NUMPY_KEYS = ("center_objects_type",)


def to_torch(input_dict: Dict[str, Any], keep_numpy: Sequence[str] = ()) -> Dict[str, Any]:
    """Numpy arrays → torch tensors (zero-copy), but the keys in ``keep_numpy``; lists stay lists."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) and k not in keep_numpy else v
            for k, v in input_dict.items()}


def assemble_batch(store: SampleStore, ids: Sequence[int], cfg: BuilderConfig) -> Dict[str, Any]:
    """A collated batch ``{"batch_size": B, "input_dict": {...}}`` of torch tensors."""
    d = assemble_numpy(store, ids, cfg)
    if batch_checks_enabled():
        check_batch_finite(d)
    keep = NUMPY_KEYS if cfg.center_objects_type_numpy else ()
    return {"batch_size": len(d["scenario_id"]), "input_dict": to_torch(d, keep)}


def collate(items) -> Dict[str, Any]:
    """DataLoader ``collate_fn``.

    Accepts either a batch already assembled by :meth:`SampleDataset.__getitems__` (returned
    unchanged) or a list of single samples from ``SampleDataset[i]`` (stacked; a numpy
    ``center_objects_type`` stays numpy).
    """
    if isinstance(items, dict) and "input_dict" in items:
        return items
    items = list(items)
    if not items:
        raise ValueError("collate got an empty list of samples")
    keys = items[0].keys()
    out: Dict[str, Any] = {}
    for k in keys:
        vals = [it[k] for it in items]
        if isinstance(vals[0], torch.Tensor):
            out[k] = torch.stack(vals, dim=0)
        elif isinstance(vals[0], (np.ndarray, np.generic)):
            stacked = np.stack(vals, axis=0)
            out[k] = stacked if k in NUMPY_KEYS else torch.from_numpy(stacked)
        else:
            out[k] = list(vals)
    return {"batch_size": len(items), "input_dict": out}
