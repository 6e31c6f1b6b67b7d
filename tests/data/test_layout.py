"""The batch layout module: named columns, geometry, spec and accessors (apekit.data.layout)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from apekit.data.batch import validate_batch
from apekit.data.config import builder_config
from apekit.data.geometry import BATCH_SPEC, BatchGeometry, apply_geometry, expert_past_len
from apekit.data.layout import (
    AGENT_STATIC_DIM,
    DEFAULT_DT_S,
    FUTURE,
    MAP,
    WORLD,
    XY,
    AgentColumns,
    agent_columns,
    agent_columns_of,
    agent_feature_dim,
    centre_state,
    dt_s,
    ground_truth,
    past_len_from_agent_feature_dim,
)
from apekit.data.schema import NUM_MAP_FEATURE_TYPES, MapFeatureType
from apekit.errors import InvalidValueError, MissingFieldError
from apekit.testing.batches import random_batch


def _covered(slices_and_ints, dim):
    hit = np.zeros(dim, int)
    for s in slices_and_ints:
        hit[s] += 1
    return hit


@pytest.mark.parametrize("T", [1, 11, 21])
def test_agent_columns_follow_the_spec(T):
    c = agent_columns(T)
    assert c.dim == agent_feature_dim(T) == 18 + T and past_len_from_agent_feature_dim(c.dim) == T
    assert (c.position, c.size, c.type_onehot) == (slice(0, 3), slice(3, 6), slice(6, 9))
    assert (c.vehicle, c.pedestrian, c.cyclist, c.is_centre, c.is_sdc) == (6, 7, 8, 9, 10)
    assert c.time_onehot == slice(11, 11 + T) and c.timestamp == 11 + T
    assert (c.heading_sin, c.heading_cos, c.heading_sincos) == (12 + T, 13 + T, slice(12 + T, 14 + T))
    assert (c.velocity, c.vx, c.vy) == (slice(14 + T, 16 + T), 14 + T, 15 + T)
    assert (c.acceleration, c.ax, c.ay) == (slice(16 + T, 18 + T), 16 + T, 17 + T)
    # every column named exactly once; the static part is the 18 columns around the time one-hot
    parts = [c.position, c.size, c.type_onehot, c.is_centre, c.is_sdc, c.time_onehot, c.timestamp,
             c.heading_sincos, c.velocity, c.acceleration]
    assert (_covered(parts, c.dim) == 1).all()
    static = [i for s in c.static for i in range(c.dim)[s]]
    assert len(static) == AGENT_STATIC_DIM and not set(static) & set(range(c.dim)[c.time_onehot])
    assert agent_columns(T) is agent_columns(T)  # cached


def test_agent_columns_of_checks_the_width():
    assert agent_columns_of(torch.zeros(2, 3, 11, 29)) == AgentColumns(11)
    with pytest.raises(InvalidValueError, match="18 \\+ T") as err:
        agent_columns_of(torch.zeros(2, 3, 11, 39))
    assert err.value.field == "obj_trajs"
    with pytest.raises(ValueError):
        AgentColumns(0)


def test_fixed_layouts():
    assert MAP.dim == 9 + NUM_MAP_FEATURE_TYPES == 29
    parts = [MAP.position, MAP.direction, MAP.prev_position, MAP.type_onehot]
    assert (_covered(parts, MAP.dim) == 1).all()
    assert MAP.type_column(MapFeatureType.LANE_SURFACE_STREET) == 11 and MAP.type_column(0) == MAP.type_offset == 9
    assert (WORLD.dim, WORLD.heading, WORLD.velocity, WORLD.valid) == (10, 6, slice(7, 9), 9)
    assert (_covered([WORLD.position, WORLD.size, WORLD.heading, WORLD.velocity, WORLD.valid], 10) == 1).all()
    assert (FUTURE.dim, FUTURE.xy, FUTURE.velocity) == (4, slice(0, 2), slice(2, 4)) and XY == slice(0, 2)


def test_geometry_from_builder_and_from_batch_agree():
    cfg = builder_config("small")
    g = BatchGeometry.from_builder(cfg)
    assert (g.past_len, g.future_len, g.max_num_agents, g.max_num_roads, g.num_points_per_polyline, g.dt_s) == (
        11, 80, 32, 128, 20, 0.1)
    assert g.agent_feature_dim == 29 and g.map_feature_dim == 29 and g.agent_columns == agent_columns(11)
    b = random_batch(3, geometry=g)
    assert BatchGeometry.from_batch(b) == g  # dt 0.1 read back from float32 exactly
    assert BatchGeometry.from_batch(b["input_dict"]) == g
    validate_batch(b, g)
    validate_batch(b, cfg)
    d = json.loads(json.dumps(g.to_dict()))
    assert BatchGeometry(**d) == BatchGeometry.coerce(d) == BatchGeometry.coerce(cfg) == g
    assert BatchGeometry.coerce(None) is None and BatchGeometry.coerce(g) is g
    for key, (_, _) in BATCH_SPEC.items():
        v = b["input_dict"][key]
        want = g.shape(key, 3)
        assert (len(v),) == want if isinstance(v, list) else tuple(v.shape) == want, key
    del b["input_dict"]["dt_s"]
    assert BatchGeometry.from_batch(b).dt_s == DEFAULT_DT_S


def test_geometry_validation():
    with pytest.raises(ValueError, match="past_len"):
        BatchGeometry(0, 80, 32, 128, 20)
    with pytest.raises(ValueError, match="dt_s"):
        BatchGeometry(11, 80, 32, 128, 20, dt_s=0.0)
    with pytest.raises(ValueError, match="unknown"):
        BatchGeometry.coerce({"past_len": 11, "bogus": 1})
    b = random_batch(2)
    b["input_dict"]["dt_s"] = torch.tensor([0.1, 0.2])
    with pytest.raises(InvalidValueError, match="dt_s"):
        BatchGeometry.from_batch(b)
    b = random_batch(2)
    b["input_dict"]["obj_trajs"] = b["input_dict"]["obj_trajs"][..., :-1]
    with pytest.raises(InvalidValueError):
        BatchGeometry.from_batch(b)


def test_ground_truth_is_a_view_with_a_bool_mask():
    b = random_batch(2, future_len=7)
    d = b["input_dict"]
    d["center_gt_trajs_mask"] = d["center_gt_trajs_mask"].float()
    xy, valid = ground_truth(b)
    assert xy.shape == (2, 7, 2) and valid.dtype == torch.bool and valid.shape == (2, 7)
    assert xy.data_ptr() == d["center_gt_trajs"].data_ptr() and torch.equal(xy, d["center_gt_trajs"][..., :2])
    with pytest.raises(MissingFieldError, match="center_gt_trajs"):
        ground_truth({"input_dict": {}})


def test_dt_s_key_default_and_strict():
    b = random_batch(3)
    b["input_dict"]["dt_s"] = torch.tensor([0.2, 0.2, 0.2])
    assert torch.equal(dt_s(b), torch.full((3,), 0.2))
    assert dt_s(b, dtype=torch.float64).dtype == torch.float64
    del b["input_dict"]["dt_s"]
    assert torch.equal(dt_s(b), torch.full((3,), DEFAULT_DT_S))
    assert torch.equal(dt_s(b, default=0.5), torch.full((3,), 0.5))
    with pytest.raises(MissingFieldError) as err:
        dt_s(b, default=None)
    assert err.value.field == "input_dict.dt_s"
    b["input_dict"]["dt_s"] = 0.05  # a plain number is broadcast
    assert torch.allclose(dt_s(b), torch.full((3,), 0.05))


def test_centre_state_last_valid_current_and_empty():
    T = 6
    b = random_batch(3, past_len=T, seed=0)
    d = b["input_dict"]
    c = agent_columns(T)
    obj, mask = d["obj_trajs"], d["obj_trajs_mask"]
    d["track_index_to_predict"] = torch.tensor([0, 2, 1])
    mask[1, 2, :] = True
    mask[1, 2, -2:] = False  # sample 1: last valid step is T-3
    obj[1, 2, T - 3, c.xy] = torch.tensor([3.0, 4.0])
    obj[1, 2, T - 3, c.velocity] = torch.tensor([1.0, -1.0])
    obj[1, 2, T - 3, c.acceleration] = torch.tensor([0.5, 0.25])
    obj[1, 2, T - 3, c.heading_sincos] = torch.tensor([1.0, 0.0])
    mask[2, 1, :] = False  # sample 2: no valid step at all
    obj[2, 1] = 7.0  # garbage where invalid must not leak
    mask[0, 0, :] = True
    st = centre_state(b)
    assert st.step.tolist() == [T - 1, T - 3, 0] and st.valid.tolist() == [True, True, False]
    assert st.gap.tolist() == [0, 2, 0] and st.index.tolist() == [0, 2, 1]
    assert torch.equal(st.position[1], torch.tensor([3.0, 4.0]))
    assert torch.equal(st.velocity[1], torch.tensor([1.0, -1.0]))
    assert torch.equal(st.acceleration[1], torch.tensor([0.5, 0.25]))
    assert st.heading[1].item() == pytest.approx(np.pi / 2)
    for v in (st.position[2], st.velocity[2], st.acceleration[2], st.heading[2]):
        assert torch.all(v == 0)
    assert st.position.shape == (3, 2) and st.heading.shape == (3,) and st.step_valid.shape == (3, T)
    assert st.features.shape == (3, c.dim) and torch.equal(st.features[0], obj[0, 0, T - 1])
    now = centre_state(b, at="current")
    assert now.step.tolist() == [T - 1] * 3 and now.valid.tolist() == [True, False, False]
    assert torch.all(now.position[1] == 0) and torch.equal(now.position[0], obj[0, 0, T - 1, c.xy])
    with pytest.raises(ValueError, match="at"):
        centre_state(b, at="first")


def test_apply_geometry_and_expert_past_len():
    assert apply_geometry({"a": 1}, {"a": 1, "b": 2}, owner="X") == {"a": 1, "b": 2}
    with pytest.raises(ValueError, match="X: a=3 contradicts the geometry"):
        apply_geometry({"a": 3}, {"a": 1}, owner="X")
    g = BatchGeometry(7, 10, 4, 5, 6)
    assert expert_past_len({"geometry": g.to_dict(), "past_len": 99}) == 7
    assert expert_past_len({"past_len": 9}) == 9
    assert expert_past_len({"num_input_attr_agent": 39}) == 21
    assert expert_past_len({}) is None


def test_built_batch_is_written_through_the_layout(tmp_path):
    from apekit.data.dataset import load_dataset

    cfg = builder_config("small")
    ds = load_dataset("synthetic:urban?n=2&seed=0", cfg, cache_dir=tmp_path, workers=1, progress=False)
    b = ds.batch(list(range(min(4, len(ds)))))
    B = b["batch_size"]
    g = BatchGeometry.from_batch(b)
    assert g == BatchGeometry.from_builder(cfg)
    validate_batch(b, g)
    d = b["input_dict"]
    c = g.agent_columns
    obj = d["obj_trajs"]
    valid = d["obj_trajs_mask"]
    centre_now = obj[:, 0, -1]
    assert torch.all(centre_now[:, c.xy].abs() < 1e-4) and torch.allclose(centre_now[:, c.heading_cos], torch.ones(B))
    assert torch.all(centre_now[:, c.is_centre] == 1) and torch.all(obj[:, 1:, :, c.is_centre] == 0)
    onehot = obj[..., c.time_onehot]
    assert torch.equal(onehot[valid], torch.eye(g.past_len).expand(B, g.max_num_agents, -1, -1)[valid])
    ts = torch.arange(g.past_len, dtype=torch.float32) * cfg.dt_s
    assert torch.allclose(obj[..., c.timestamp][valid], ts.expand(B, g.max_num_agents, -1)[valid])
    assert torch.all(obj[~valid] == 0)
    st = centre_state(b)
    speed = d["center_objects_world"][:, WORLD.velocity].norm(dim=-1)
    assert torch.allclose(st.velocity.norm(dim=-1), speed, atol=1e-4)  # rotation keeps the speed
    mp, mmask = d["map_polylines"], d["map_polylines_mask"]
    assert torch.all(mp[..., MAP.type_onehot][mmask].sum(-1) == 1)
    dirs = mp[..., MAP.direction][mmask].norm(dim=-1)
    assert torch.all(((dirs - 1).abs() < 1e-4) | (dirs == 0))
    xy, gt_valid = ground_truth(b)
    assert torch.equal(xy, d["obj_trajs_future_state"][:, 0, :, FUTURE.xy]) and gt_valid.any()
    assert torch.allclose(dt_s(b), torch.full((B,), cfg.dt_s))
