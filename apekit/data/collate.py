"""Load-time assembly of UniTraj-format batches from a :class:`~apekit.data.store.SampleStore`.

One call assembles every sample of a batch from the flat store: the agent keys in one compiled
pass over the track windows (:func:`apekit.data.agent_frame.agent_tensors`), the map from the
segments' point runs (:mod:`apekit.data.point_runs`) and the agent-frame planes of
:func:`~apekit.data.map_points.local_map_planes`; no Python loop over samples, agents, time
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
  29-column layout back, bit-identical). With ``"point_index"`` (opt-in) the batch holds the
  world-frame point table and indices of :mod:`apekit.data.map_points` instead of
  ``map_polylines``, gathered into the agent frame on the model's device.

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

from apekit.data.agent_frame import agent_tensors
from apekit.data.batch import batch_checks_enabled, check_batch_finite
from apekit.data.config import BuilderConfig
from apekit.data.layout import MAP, WORLD
from apekit.data.map_encoding import COMPACT_MAP_DIM, MAP_TYPE_KEY
from apekit.data.map_points import (MAP_POINT_INDEX_KEY, MAP_POINTS_KEY, MAP_POINTS_TYPE_KEY, MAP_PREV_KEY,
                                    MAP_RULES_KEY, MAP_TO_LOCAL_KEY, Z_CODES, local_map_planes,
                                    map_rules)
from apekit.data.memory import reuse_freed_memory
from apekit.data.point_runs import copy_runs
from apekit.data.preprocess import segment_point_index
from apekit.data.store import SampleStore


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
    n_steps = a["scene_num_steps"][scn].astype(np.int64)  # [B]
    t_idx = cur[:, None] + np.arange(-T + 1, F + 1)[None, :]  # [B, T+F] scene step of each window step
    agent_ok = rows >= 0
    rows_cl = np.where(agent_ok, rows, 0)
    otype = a["track_object_type"][a["scene_track_offset"][scn][:, None] + rows_cl]  # [B, N]
    agents = agent_tensors(a["track_states"], a["scene_state_offset"][scn][:, None] + rows_cl * n_steps[:, None],
                           t_idx, n_steps, agent_ok, rows == a["scene_sdc_row"][scn][:, None], otype, T, cfg.dt_s,
                           cfg.zero_masked_attributes)
    center_world = agents["center_objects_world"]  # [B, 10] the centre agent at the current step
    gt_mask = agents["obj_trajs_future_mask"][:, 0]
    any_gt = gt_mask.any(axis=1)
    final_idx = np.where(any_gt, F - 1 - np.argmax(gt_mask[:, ::-1], axis=1), -1).astype(np.float32)

    # ---- map [B, R, P, 29] (or its other encodings)
    map_keys = _map_polylines(a, scn, np.asarray(a["sample_road_rows"][ids], dtype=np.int64), center_world, cfg)

    track_ids = store.track_ids
    center_rows = a["sample_center_row"][ids]
    return {
        **{k: agents[k] for k in ("obj_trajs", "obj_trajs_mask", "obj_trajs_pos", "obj_trajs_last_pos")},
        "track_index_to_predict": np.zeros(B, np.int64),
        "center_objects_world": center_world,
        "center_objects_id": [track_ids[s][r] for s, r in zip(scn.tolist(), center_rows.tolist())],
        "center_objects_type": otype[:, 0].astype(np.int64),  # stays numpy in assemble_batch if configured
        "map_center": np.asarray(a["scene_map_center"][scn], np.float32),
        "obj_trajs_future_state": agents["obj_trajs_future_state"],
        "obj_trajs_future_mask": agents["obj_trajs_future_mask"],
        "center_gt_trajs": agents["obj_trajs_future_state"][:, 0].copy(),
        "center_gt_trajs_mask": gt_mask,
        "center_gt_final_valid_idx": final_idx,
        "center_gt_trajs_src": agents["center_gt_trajs_src"],
        **map_keys,
        "scenario_id": [store.scenario_ids[s] for s in scn.tolist()],
        "dataset_name": [store.dataset_names[s] for s in scn.tolist()],
        "kalman_difficulty": np.asarray(a["sample_kalman_difficulty"][ids], np.float32),
        "trajectory_type": np.asarray(a["sample_trajectory_type"][ids], np.int64),
        "dt_s": np.full(B, cfg.dt_s, np.float32),
    }


# the planes of local_map_planes are the first 9 columns: position, direction, previous position
assert (MAP.position, MAP.direction, MAP.prev_position) == (slice(0, 3), slice(3, 6), slice(6, 9))


def _map_polylines(a: Dict[str, np.ndarray], scn: np.ndarray, road: np.ndarray, center_world: np.ndarray,
                   cfg: BuilderConfig) -> Dict[str, np.ndarray]:
    """The map keys of the samples whose scenes are ``scn`` ``[B]`` and road rows ``road``
    ``[B, R]`` (−1: none), in ``cfg.map_encoding``: ``map_polylines`` ``[B, R, P, 29]`` (one-hot)
    or ``[B, R, P, 9]`` with ``map_polylines_type`` ``[B, R, P]`` int8 (``type_index``,
    :mod:`apekit.data.map_encoding`), or the point table and indices of ``point_index``
    (:mod:`apekit.data.map_points`); always ``map_polylines_mask`` ``[B, R, P]`` and
    ``map_polylines_center`` ``[B, R, 3]``.

    The runs of the point table become ``[B, R, P]`` point indices
    (:func:`~apekit.data.preprocess.segment_point_index`); the agent-frame planes come from
    :func:`~apekit.data.map_points.local_map_planes` (torch, on the CPU here; on the model's
    device for ``point_index``), written into the 29-column layout in one strided copy with the
    type one-hot set by one flat scatter.
    """
    B, R = road.shape
    P = cfg.num_points_per_polyline
    road_ok = road >= 0
    seg = np.where(road_ok, a["scene_segment_offset"][scn][:, None] + road, 0)
    m = _map_arrays(a)
    point0 = a["scene_point_offset"][scn][:, None]  # [B, 1]
    count = np.where(road_ok, m["segment_count"][seg], 0)
    start = point0 + m["segment_start"][seg]  # [B, R] first point of each run
    rot = np.zeros((B, 3, 3), np.float32)  # row-vector rotation by -heading
    ch0, sh0 = np.cos(center_world[:, WORLD.heading]), np.sin(center_world[:, WORLD.heading])
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = ch0, -sh0, sh0, ch0, 1.0
    rot_t = np.ascontiguousarray(rot.transpose(0, 2, 1))  # column-vector form
    origin = center_world[:, None, WORLD.position]  # [B, 1, 3]
    pieces = cfg.map_selection == "pieces"
    if pieces:  # the real point before each piece (the unitraj rules do not read it)
        prev_idx = np.where(road_ok, point0 + m["segment_prev"][seg], 0)
        prev_xyz = np.take(m["map_point_xyz"], prev_idx.reshape(-1), axis=0).reshape(B, R, 3)
    else:
        prev_xyz = np.zeros((B, R, 3), np.float32)
    # Mean of the (kept) points = the stored world-frame segment centre, rotated.
    mcenter = np.matmul(np.take(m["segment_center"], seg.reshape(-1), axis=0).reshape(B, R, 3) - origin,
                        rot) * road_ok[..., None]  # float32 (every operand is)
    if cfg.map_encoding == "point_index":
        table_start, table = _point_table(m, seg, start, count, road_ok)
        # [B, R, P] rows of the table (int32: a batch's table is far below 2^31 points)
        index, pmask = segment_point_index(table_start, count, P, index_dtype=np.int32)
        return {"map_polylines_mask": pmask, "map_polylines_center": mcenter, **table,
                MAP_POINT_INDEX_KEY: index, MAP_TO_LOCAL_KEY: rot_t, MAP_PREV_KEY: prev_xyz,
                MAP_RULES_KEY: map_rules(cfg.map_selection, cfg.map_z).numpy()}
    pidx, pmask = segment_point_index(start, count, P)  # [B, R, P] points of the store
    out = {"map_polylines_mask": pmask, "map_polylines_center": mcenter}
    flat = pidx.reshape(-1)
    # gathered point-major, made component-major by one contiguous transpose (numpy's is fast)
    world_xyz = torch.from_numpy(np.ascontiguousarray(np.take(m["map_point_xyz"], flat, axis=0).T))
    world_dir = None if pieces else torch.from_numpy(np.ascontiguousarray(np.take(m["map_point_dir"], flat, axis=0).T))
    planes = local_map_planes(world_xyz, world_dir, torch.from_numpy(pmask), torch.from_numpy(rot_t),
                              torch.from_numpy(np.ascontiguousarray(origin[:, 0])),
                              torch.from_numpy(prev_xyz) if pieces else None,
                              pieces=pieces, map_z=Z_CODES[cfg.map_z]).numpy()
    if cfg.map_encoding == "type_index":  # every element written: no zero-fill, no one-hot
        mp = np.empty((B, R, P, COMPACT_MAP_DIM), np.float32)
        mp[...] = planes.transpose(0, 2, 3, 1)
        codes = np.take(m["map_point_type"], flat).reshape(B, R, P)
        return {**out, "map_polylines": mp, MAP_TYPE_KEY: np.where(pmask, codes, -1).astype(np.int8)}
    mp = np.zeros((B, R, P, MAP.dim), np.float32)
    mp[..., MAP.position.start:MAP.prev_position.stop] = planes.transpose(0, 2, 3, 1)
    ptype = np.take(m["map_point_type"], flat).astype(np.int64)
    flat_valid = np.flatnonzero(pmask)
    mp.reshape(-1)[flat_valid * MAP.dim + MAP.type_offset + ptype[flat_valid]] = 1.0
    return {**out, "map_polylines": mp}


#: A batch's distinct segments are found by marking the store's segments when it has at most this
#: many per polyline slot of the batch, else by a sort (the same table either way).
MARK_LIMIT = 16


def _point_table(m: Dict[str, np.ndarray], seg: np.ndarray, start: np.ndarray, count: np.ndarray,
                 road_ok: np.ndarray):
    """The ``point_index`` table (:mod:`apekit.data.map_points`) of the polylines whose store
    segments are ``seg`` ``[B, R]`` (runs ``start`` / ``count``, rows where ``road_ok``): the
    store's point 0 first (what every padded slot indexes, as in the other encodings), then the
    run of every distinct segment the batch uses, once. Returns ``([B, R]`` each polyline's first
    table row, ``{map_points, map_points_type})``; the table rows of its points are then
    :func:`~apekit.data.preprocess.segment_point_index` of those starts, as the store's are of
    ``start``."""
    rows = np.flatnonzero(road_ok.reshape(-1))
    used = seg.reshape(-1)[rows]
    n_segments = m["segment_count"].shape[0]
    if n_segments <= MARK_LIMIT * seg.size:  # a mark per store segment costs less than a sort
        marked = np.zeros(n_segments, bool)
        marked[used] = True
        useg = np.flatnonzero(marked)
        which = (np.cumsum(marked) - 1)[used]
    else:
        useg, which = np.unique(used, return_inverse=True)
    first = np.zeros(useg.shape[0], np.int64)
    first[which.reshape(-1)] = rows  # a row of each distinct segment (any: they share the run)
    ustart, ucount = start.reshape(-1)[first], count.reshape(-1)[first]
    uoff = 1 + np.cumsum(ucount) - ucount  # table row of each distinct run's first point
    table_start = np.zeros(seg.size, np.int64)
    table_start[rows] = uoff[which.reshape(-1)]
    table, types = copy_runs(m["map_point_xyz"], m["map_point_dir"], m["map_point_type"], ustart, ucount, uoff,
                             1 + int(ucount.sum()))
    return table_start.reshape(seg.shape), {MAP_POINTS_KEY: table, MAP_POINTS_TYPE_KEY: types}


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
