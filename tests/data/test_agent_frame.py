"""``agent_tensors``: the compiled agent-centric transform writes every agent key bit for bit as the
plain numpy formulation below (rotation, masking by multiplication so a masked negative value is
``-0.0``, acceleration only between two valid steps, the last valid past position), on random
windows that leave the scene, padded agent slots and NaN-free but negative states, and on the
shared nuScenes scenes through ``assemble_batch``."""

from __future__ import annotations

import numpy as np
import pytest

from apekit.data.agent_frame import agent_tensors
from apekit.data.layout import FUTURE, WORLD, agent_columns
from apekit.data.schema import ObjectType
from apekit.errors import InvalidValueError


def _reference(states, window_row, t_idx, n_steps, agent_ok, is_sdc, otype, T, dt, zero_masked):
    """The agent keys written out with numpy over whole planes (the formulation the kernel replaced)."""
    B, N = window_row.shape
    F = t_idx.shape[1] - T
    in_t = (t_idx >= 0) & (t_idx < n_steps[:, None])
    t_cl = np.clip(t_idx, 0, n_steps[:, None] - 1)
    win = states[window_row[:, :, None] + t_cl[:, None, :]]  # [B, N, T+F, 10]
    win = np.moveaxis(win, -1, 0)
    valid = (win[WORLD.valid] > 0.5) & agent_ok[:, :, None] & in_t[:, None, :]
    centre = win[:, :, 0, T - 1].T.copy()
    cx, cy, cz, ch = (centre[:, i][:, None, None] for i in (WORLD.x, WORLD.y, WORLD.z, WORLD.heading))
    cos, sin = np.cos(ch), np.sin(ch)
    dx, dy = win[WORLD.x] - cx, win[WORLD.y] - cy
    lx, ly = cos * dx + sin * dy, -sin * dx + cos * dy
    lvx, lvy = cos * win[WORLD.vx] + sin * win[WORLD.vy], -sin * win[WORLD.vx] + cos * win[WORLD.vy]
    lz, lh = win[WORLD.z] - cz, win[WORLD.heading] - ch
    pv = valid[:, :, :T].astype(np.float32)
    c = agent_columns(T)
    obj = np.zeros((B, N, T, c.dim), np.float32)
    obj[..., c.x], obj[..., c.y] = lx[:, :, :T], ly[:, :, :T]
    if not zero_masked:
        obj[..., c.z] = lz[:, :, :T]
        obj[..., c.size] = np.moveaxis(win[WORLD.size, :, :, :T], 0, -1)
    for col, code in ((c.vehicle, ObjectType.VEHICLE), (c.pedestrian, ObjectType.PEDESTRIAN),
                      (c.cyclist, ObjectType.CYCLIST)):
        obj[..., col] = (otype == int(code))[:, :, None]
    obj[:, 0, :, c.is_centre] = 1.0
    obj[..., c.is_sdc] = is_sdc[:, :, None]
    obj[..., c.time_onehot] = np.eye(T, dtype=np.float32)
    obj[..., c.timestamp] = np.arange(T, dtype=np.float32) * np.float32(dt)
    obj[..., c.heading_sin], obj[..., c.heading_cos] = np.sin(lh[:, :, :T]), np.cos(lh[:, :, :T])
    obj[..., c.vx], obj[..., c.vy] = lvx[:, :, :T], lvy[:, :, :T]
    both = pv * np.concatenate([pv[:, :, :1] * 0, pv[:, :, :-1]], axis=2)
    for col, v in ((c.ax, lvx), (c.ay, lvy)):
        obj[..., col] = np.diff(v[:, :, :T], axis=2, prepend=v[:, :, :1]) / np.float32(dt) * both
    obj *= pv[..., None]
    pos = np.stack([lx[:, :, :T], ly[:, :, :T], lz[:, :, :T]], axis=-1) * pv[..., None]
    past = valid[:, :, :T]
    last_t = T - 1 - np.argmax(past[:, :, ::-1], axis=2)
    last_pos = np.take_along_axis(pos, last_t[:, :, None, None], axis=2)[:, :, 0] * past.any(axis=2)[..., None]
    fv = valid[:, :, T:].astype(np.float32)
    fut = np.zeros((B, N, F, FUTURE.dim), np.float32)
    fut[..., FUTURE.x], fut[..., FUTURE.y] = lx[:, :, T:], ly[:, :, T:]
    fut[..., FUTURE.vx], fut[..., FUTURE.vy] = lvx[:, :, T:], lvy[:, :, T:]
    fut *= fv[..., None]
    src = np.moveaxis(win[:, :, 0], 0, -1).copy()
    src[~valid[:, 0]] = 0.0
    return {"obj_trajs": obj, "obj_trajs_mask": past, "obj_trajs_pos": pos, "obj_trajs_last_pos": last_pos,
            "obj_trajs_future_state": fut, "obj_trajs_future_mask": valid[:, :, T:], "center_gt_trajs_src": src,
            "center_objects_world": centre}


def _random_windows(seed: int, B=5, N=7, T=4, F=6, scenes=3):
    rng = np.random.default_rng(seed)
    n_steps = rng.integers(3, 12, scenes)
    tracks = rng.integers(1, N + 2, scenes)
    offsets = np.concatenate([[0], np.cumsum(n_steps * tracks)[:-1]])
    states = rng.normal(0, 20, (int((n_steps * tracks).sum()), WORLD.dim)).astype(np.float32)
    states[:, WORLD.valid] = rng.random(states.shape[0]) < 0.7
    scn = rng.integers(0, scenes, B)
    rows = np.stack([rng.integers(-1, tracks[s], N) for s in scn])
    rows[:, 0] = np.maximum(rows[:, 0], 0)
    agent_ok = rows >= 0
    window_row = offsets[scn][:, None] + np.where(agent_ok, rows, 0) * n_steps[scn][:, None]
    cur = rng.integers(-2, n_steps[scn] + 2)  # windows that start before and end after their scene
    t_idx = cur[:, None] + np.arange(-T + 1, F + 1)[None, :]
    otype = rng.integers(0, 5, (B, N))
    is_sdc = rng.random((B, N)) < 0.2
    return states, window_row, t_idx, n_steps[scn], agent_ok, is_sdc, otype, T


def _assert_bitwise(got, want):
    assert set(got) == set(want)
    for k in want:
        assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape, k
        assert got[k].tobytes() == want[k].tobytes(), k  # bytes: -0.0 and 0.0 differ


@pytest.mark.parametrize("zero_masked", [True, False])
@pytest.mark.parametrize("seed", range(6))
def test_kernel_matches_the_numpy_formulation_bit_for_bit(seed, zero_masked):
    args = _random_windows(seed)
    got = agent_tensors(*args, 0.1, zero_masked)
    _assert_bitwise(got, _reference(*args, 0.1, zero_masked))
    assert (np.signbit(got["obj_trajs"]) & (got["obj_trajs"] == 0)).any()  # masked negatives stay -0.0
    assert got["obj_trajs_mask"].any() and not got["obj_trajs_mask"].all()


def test_padded_slots_and_steps_outside_the_scene_are_masked():
    states, window_row, t_idx, n_steps, agent_ok, is_sdc, otype, T = _random_windows(11)
    states[:, WORLD.valid] = 1.0  # every stored step valid: only padding and the scene's ends mask
    got = agent_tensors(states, window_row, t_idx, n_steps, agent_ok, is_sdc, otype, T, 0.1, True)
    in_t = (t_idx >= 0) & (t_idx < n_steps[:, None])
    want = agent_ok[:, :, None] & in_t[:, None, :]
    assert np.array_equal(got["obj_trajs_mask"], want[:, :, :T])
    assert np.array_equal(got["obj_trajs_future_mask"], want[:, :, T:])
    assert not got["obj_trajs"][~want[:, :, :T]].any()


def test_the_centre_agent_sits_at_the_origin_heading_along_x():
    states, window_row, t_idx, n_steps, agent_ok, is_sdc, otype, T = _random_windows(3)
    t_idx = np.clip(t_idx, 0, n_steps[:, None] - 1)  # every window step inside its scene
    states[:, WORLD.valid] = 1.0
    got = agent_tensors(states, window_row, t_idx, n_steps, agent_ok, is_sdc, otype, T, 0.1, True)
    c = agent_columns(T)
    now = got["obj_trajs"][:, 0, T - 1]
    assert np.allclose(now[:, c.xy], 0, atol=1e-4)
    assert np.allclose(now[:, c.heading_sin], 0, atol=1e-6) and np.allclose(now[:, c.heading_cos], 1)
    assert np.allclose(got["obj_trajs_last_pos"][:, 0], 0, atol=1e-4)


def test_wrong_state_table_is_refused():
    states, *rest = _random_windows(0)
    with pytest.raises(InvalidValueError, match="float32") as err:
        agent_tensors(states.astype(np.float64), *rest, 0.1, True)
    assert err.value.field == "track_states"
    with pytest.raises(InvalidValueError, match=r"\[S, 10\]"):
        agent_tensors(states[:, :9], *rest, 0.1, True)


def test_windows_that_leave_the_table_are_refused_before_the_kernel_reads():
    """The kernel reads without bounds checks: a corrupt cache's rows must not reach it."""
    states, window_row, t_idx, n_steps, agent_ok, is_sdc, otype, T = _random_windows(2)
    rest = (agent_ok, is_sdc, otype, T, 0.1, True)
    past_end = window_row.copy()
    past_end[1, 2] = states.shape[0] - 1  # its window runs n_steps - 1 rows past the last one
    for bad, field in ((past_end, "track_states"), (window_row - window_row.max() - 1, "track_states")):
        with pytest.raises(InvalidValueError, match="corrupt cache") as err:
            agent_tensors(states, bad, t_idx, n_steps, *rest)
        assert err.value.field == field
    with pytest.raises(InvalidValueError, match="no step") as err:
        agent_tensors(states, window_row, t_idx, np.where(np.arange(len(n_steps)) == 0, 0, n_steps), *rest)
    assert err.value.field == "scene_num_steps"
    with pytest.raises(InvalidValueError, match="must be"):
        agent_tensors(states, window_row, t_idx[:-1], n_steps, *rest)
    with pytest.raises(InvalidValueError, match="otype"):
        agent_tensors(states, window_row, t_idx, n_steps, agent_ok, is_sdc, otype[:, :-1], T, 0.1, True)


def test_map_runs_that_leave_the_point_table_are_refused():
    from apekit.data.point_runs import copy_runs

    xyz = np.arange(30, dtype=np.float32).reshape(10, 3)
    table, types = copy_runs(xyz, -xyz, np.arange(10, dtype=np.int8), [2, 7], [3, 2], [1, 4], 6)
    assert table[0:3].T.tolist() == xyz[[0, 2, 3, 4, 7, 8]].tolist() and types.tolist() == [0, 2, 3, 4, 7, 8]
    assert table[3:6].T.tolist() == (-xyz[[0, 2, 3, 4, 7, 8]]).tolist()
    for start, count, row, total in (([8], [3], [1], 4), ([-1], [2], [1], 3), ([0], [3], [1], 3), ([0], [2], [0], 3)):
        with pytest.raises(InvalidValueError):
            copy_runs(xyz, xyz, np.zeros(10, np.int8), start, count, row, total)
    with pytest.raises(InvalidValueError, match="Q >= 1"):
        copy_runs(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, np.int8), [], [], [], 1)


@pytest.mark.parametrize("preset", ["small", "unitraj-mtr"])
def test_batches_of_the_shared_scenes_match_the_numpy_formulation(preset, shared_data):
    from apekit.data.cache_build import build_store
    from apekit.data.collate import assemble_batch
    from apekit.data.config import builder_config

    cfg = builder_config(preset)
    store = build_store(str(shared_data / "scenarionet" / "nuscenes-boston"), cfg, workers=1, progress=False)
    a = store.arrays
    ids = np.arange(0, len(store), max(1, len(store) // 24))[:24]
    d = assemble_batch(store, ids, cfg)["input_dict"]
    scn = a["sample_scene"][ids].astype(np.int64)
    rows = np.asarray(a["sample_agent_rows"][ids], np.int64)
    n_steps = a["scene_num_steps"][scn].astype(np.int64)
    T, F = cfg.past_len, cfg.future_len
    t_idx = a["sample_current_step"][ids].astype(np.int64)[:, None] + np.arange(-T + 1, F + 1)
    rows_cl = np.where(rows >= 0, rows, 0)
    want = _reference(np.asarray(a["track_states"]), a["scene_state_offset"][scn][:, None] + rows_cl * n_steps[:, None],
                      t_idx, n_steps, rows >= 0, rows == a["scene_sdc_row"][scn][:, None],
                      a["track_object_type"][a["scene_track_offset"][scn][:, None] + rows_cl], T, cfg.dt_s,
                      cfg.zero_masked_attributes)
    _assert_bitwise({k: d[k].numpy() for k in want}, want)
