"""Constant-velocity family: closed forms, gaps, modes, equivariance, speed."""

from __future__ import annotations

import json
import math

import pytest
import torch

import apekit
from apekit.data.layout import agent_columns
from apekit.data.geometry import BatchGeometry
from apekit.testing import random_batch

C = agent_columns(11)  # the obj_trajs columns of these tests' T = 11


def _straight_batch(speed=10.0, heading=0.0, B=2, T=11, F=30):
    b = random_batch(B, past_len=T, future_len=F, seed=0)
    d = b["input_dict"]
    obj = d["obj_trajs"]
    c = agent_columns(T)
    vx, vy = speed * math.cos(heading), speed * math.sin(heading)
    obj[:, 0, :, c.vx] = vx
    obj[:, 0, :, c.vy] = vy
    obj[:, 0, :, c.heading_sin] = math.sin(heading)
    obj[:, 0, :, c.heading_cos] = math.cos(heading)
    obj[:, 0, :, c.acceleration] = 0.0
    obj[:, 0, -1, c.xy] = torch.tensor([1.0, 2.0])
    d["obj_trajs_mask"][:, 0] = True
    return b


def test_constvel_closed_form():
    b = _straight_batch(speed=10.0, heading=0.3)
    p = apekit.create_expert("constvel", future_len=30).predict(b)
    t = torch.arange(1, 31) * 0.1
    exp_x = 1.0 + 10 * math.cos(0.3) * t
    exp_y = 2.0 + 10 * math.sin(0.3) * t
    assert torch.allclose(p.trajectories[0, 0, :, 0], exp_x, atol=1e-4)
    assert torch.allclose(p.trajectories[0, 0, :, 1], exp_y, atol=1e-4)
    assert p.trajectories.shape == (2, 1, 30, 2)
    assert torch.allclose(p.probabilities, torch.ones(2, 1))


def test_last_valid_state_with_gap():
    b = _straight_batch(speed=5.0)
    T = 11
    d = b["input_dict"]
    d["obj_trajs_mask"][:, 0, -2:] = False  # current and previous step missing
    d["obj_trajs"][:, 0, -3, C.xy] = torch.tensor([0.0, 0.0])
    p = apekit.create_expert("constvel", future_len=10).predict(b)
    # Last valid state is 2 steps before "now": first output is 3 steps later.
    assert torch.allclose(p.trajectories[0, 0, 0], torch.tensor([5.0 * 0.3, 0.0]), atol=1e-4)
    del T


def test_replicated_modes_put_mass_on_first():
    p = apekit.create_expert("constvel", future_len=5, num_modes=6).predict(_straight_batch())
    assert p.trajectories.shape == (2, 6, 5, 2)
    assert torch.equal(p.trajectories[:, 0], p.trajectories[:, 5])
    assert torch.allclose(p.probabilities[:, 0], torch.ones(2))


def test_speed_yaw_hypotheses_differ_and_normalise():
    p = apekit.create_expert("constvel", future_len=20, num_modes=6, hypotheses="speed_yaw").predict(_straight_batch())
    assert torch.allclose(p.probabilities.sum(1), torch.ones(2))
    ends = p.trajectories[0, :, -1]
    assert torch.cdist(ends, ends).triu(1)[torch.triu(torch.ones(6, 6), 1) > 0].min() > 0.1
    with pytest.raises(ValueError, match="hypotheses"):
        apekit.create_expert("constvel", hypotheses="bogus")


def test_constacc_stops_instead_of_reversing():
    b = _straight_batch(speed=4.0)
    b["input_dict"]["obj_trajs"][:, 0, :, C.ax] = -2.0  # braking at 2 m/s²: stops after 2 s, 4 m
    p = apekit.create_expert("constacc", future_len=50).predict(b)
    x = p.trajectories[0, 0, :, 0]
    assert torch.all(x[1:] >= x[:-1] - 1e-5)
    assert abs(float(x[-1]) - (1.0 + 4.0)) < 1e-3


def test_constturn_follows_circle():
    b = _straight_batch(speed=10.0)
    T = 11
    obj = b["input_dict"]["obj_trajs"]
    w = 0.2  # rad/s: heading grows 0.02 per step
    h = (torch.arange(T) - (T - 1)) * 0.1 * w
    obj[:, 0, :, C.heading_sin] = torch.sin(h)
    obj[:, 0, :, C.heading_cos] = torch.cos(h)
    p = apekit.create_expert("constturn", future_len=60).predict(b)
    r = 10.0 / w
    centre = torch.tensor([1.0, 2.0 + r])
    dist = (p.trajectories[0, 0] - centre).norm(dim=-1)
    assert torch.allclose(dist, torch.full_like(dist, r), atol=1e-2)


@pytest.mark.parametrize("name", ["constacc", "constturn"])
def test_rotation_equivariance(name):
    """Rotating the observed state rotates the prediction by the same angle."""
    b = _straight_batch(speed=8.0, heading=0.1)
    expert = apekit.create_expert(name, future_len=20)
    p0 = expert.predict(b).trajectories
    a = 0.9
    R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    obj = b["input_dict"]["obj_trajs"]
    for cols in ((C.x, C.y), (C.vx, C.vy), (C.ax, C.ay)):
        xy = obj[..., list(cols)] @ R.T
        obj[..., cols[0]], obj[..., cols[1]] = xy[..., 0], xy[..., 1]
    hd = torch.atan2(obj[..., C.heading_sin], obj[..., C.heading_cos]) + a
    obj[..., C.heading_sin], obj[..., C.heading_cos] = torch.sin(hd), torch.cos(hd)
    p1 = expert.predict(b).trajectories
    assert torch.allclose(p0 @ R.T, p1, atol=1e-3)


def test_step_length_comes_from_the_batch():
    b = _straight_batch(speed=10.0, F=5)
    b["input_dict"]["dt_s"] = torch.full((2,), 0.2)
    k = torch.arange(1, 6, dtype=torch.float32)
    p = apekit.create_expert("constvel", future_len=5).predict(b)
    assert torch.allclose(p.trajectories[0, 0, :, 0], 1.0 + 10.0 * 0.2 * k, atol=1e-4)
    del b["input_dict"]["dt_s"]  # a batch from UniTraj's own pipeline: the expert's dt_s
    p = apekit.create_expert("constvel", future_len=5, dt_s=0.5).predict(b)
    assert torch.allclose(p.trajectories[0, 0, :, 0], 1.0 + 10.0 * 0.5 * k, atol=1e-4)
    p = apekit.create_expert("constvel", future_len=5).predict(b)
    assert torch.allclose(p.trajectories[0, 0, :, 0], 1.0 + 10.0 * 0.1 * k, atol=1e-4)


@pytest.mark.parametrize("name", ["constacc", "constturn"])
def test_geometry_sets_horizon_and_step_and_round_trips(name):
    g = BatchGeometry(past_len=11, future_len=7, max_num_agents=8, max_num_roads=16, num_points_per_polyline=20,
                      dt_s=0.2)
    e = apekit.create_expert(name, geometry=g)
    assert (e.future_len, e.dt_s, e.geometry) == (7, 0.2, g)
    cfg = json.loads(json.dumps(e.get_config()))
    assert cfg["geometry"] == g.to_dict()
    assert apekit.create_expert(name, **cfg).get_config() == e.get_config()
    assert apekit.create_expert(name, geometry=g, future_len=7, dt_s=0.2).get_config() == e.get_config()
    with pytest.raises(ValueError, match="future_len"):
        apekit.create_expert(name, geometry=g, future_len=8)
    assert apekit.create_expert(name).get_config()["geometry"] is None
    p = e.predict(random_batch(2, geometry=g))
    assert p.trajectories.shape == (2, 1, 7, 2)


def test_constturn_circle_for_a_velocity_not_along_x():
    """The turn starts along the velocity's direction th0 (here 0.7 rad, not the frame's +x):
    every point lies on the circle of radius v/w around the centre to the velocity's left."""
    th0, w, v = 0.7, 0.25, 8.0
    b = _straight_batch(speed=v, heading=th0)
    T = 11
    obj = b["input_dict"]["obj_trajs"]
    h = th0 + (torch.arange(T) - (T - 1)) * 0.1 * w
    obj[:, 0, :, C.heading_sin] = torch.sin(h)
    obj[:, 0, :, C.heading_cos] = torch.cos(h)
    p = apekit.create_expert("constturn", future_len=60).predict(b)
    r = v / w
    centre = torch.tensor([1.0, 2.0]) + r * torch.tensor([-math.sin(th0), math.cos(th0)])
    dist = (p.trajectories[0, 0] - centre).norm(dim=-1)
    assert torch.allclose(dist, torch.full_like(dist, r), atol=1e-2)
    first = p.trajectories[0, 0, 0] - torch.tensor([1.0, 2.0])  # 0.1 s along th0
    assert torch.allclose(first, v * 0.1 * torch.tensor([math.cos(th0), math.sin(th0)]), atol=2e-2)


def test_yaw_rate_reads_only_the_last_window_of_the_history():
    """A turn early in the history, straight for the last YAW_RATE_WINDOW_STEPS steps: the turn
    rate that constturn holds is 0, so it predicts what constvel predicts."""
    from apekit_plugins.constvel import YAW_RATE_WINDOW_STEPS

    b = _straight_batch(speed=10.0)
    T = 11
    obj = b["input_dict"]["obj_trajs"]
    h = torch.zeros(T)
    h[: T - 1 - YAW_RATE_WINDOW_STEPS] = -0.5  # turned before the window, straight within it
    obj[:, 0, :, C.heading_sin] = torch.sin(h)
    obj[:, 0, :, C.heading_cos] = torch.cos(h)
    turn = apekit.create_expert("constturn", future_len=30).predict(b)
    straight = apekit.create_expert("constvel", future_len=30).predict(b)
    assert torch.allclose(turn.trajectories[:, 0], straight.trajectories[:, 0], atol=1e-4)


def test_speed_yaw_hypotheses_are_the_documented_six():
    """Speed factor × added yaw rate × prior: (1, 0, .40), (1, +.15, .15), (1, −.15, .15),
    (.7, 0, .12), (1.25, 0, .10), (0, 0, .08) — the straight ones stay on the heading line at
    their speed, the turning ones leave it to the left and to the right."""
    b = _straight_batch(speed=10.0)  # heading 0, at (1, 2), no yaw rate
    p = apekit.create_expert("constvel", future_len=30, num_modes=6, hypotheses="speed_yaw").predict(b)
    assert torch.allclose(p.probabilities[0], torch.tensor([0.40, 0.15, 0.15, 0.12, 0.10, 0.08]))
    end = p.trajectories[0, :, -1]  # [6, 2] at 3 s
    for mode, factor in ((0, 1.0), (3, 0.7), (4, 1.25), (5, 0.0)):
        assert torch.allclose(p.trajectories[0, mode, :, 1], torch.full((30,), 2.0), atol=1e-5), mode
        assert end[mode, 0] == pytest.approx(1.0 + factor * 10.0 * 3.0, abs=1e-4), mode
    assert end[1, 1] > 2.5 and end[2, 1] < 1.5  # +0.15 rad/s turns left, −0.15 right


def test_yaw_rate_is_measured_over_five_steps():
    """The heading jumps by 0.4 rad four steps before the last one: over a 5-step window the
    rate is 0.4 rad / 5 steps; a 4-step window would not see the jump."""
    from apekit_plugins.constvel import last_valid_state

    b = _straight_batch(speed=10.0)
    h = torch.zeros(11)
    h[6:] = 0.4
    obj = b["input_dict"]["obj_trajs"]
    obj[:, 0, :, C.heading_sin], obj[:, 0, :, C.heading_cos] = torch.sin(h), torch.cos(h)
    dt = float(b["input_dict"]["dt_s"][0])
    assert torch.allclose(last_valid_state(b)["yaw_rate"], torch.full((2,), 0.4 / (5 * dt)), rtol=1e-5)


# --------------------------------------------------------------------------- fused fast path
# A plain restatement of the rule experts' previous implementation (apekit.data.layout.centre_state,
# advanced indexing, a [B, F] time tensor and torch.baddbmm): the fused gather and write must
# reproduce it bit for bit.


def _reference_state(batch, dt_default=0.1):
    from apekit.data.layout import agent_columns_of, centre_state, dt_s
    from apekit_plugins.constvel import YAW_RATE_WINDOW_STEPS

    st = centre_state(batch)
    obj = batch["input_dict"]["obj_trajs"]
    cols = agent_columns_of(obj)
    B, T = st.step_valid.shape
    dt = dt_s(batch, default=dt_default, dtype=obj.dtype, device=obj.device)
    steps = torch.arange(T)
    last = st.step
    recent = (st.step_valid & (steps[None, :] >= (last - YAW_RATE_WINDOW_STEPS)[:, None])
              & (steps[None, :] <= last[:, None]))
    first_recent = torch.where(recent, steps, T).min(dim=1).values.clamp(max=T - 1)
    row0 = obj[torch.arange(B), st.index, first_recent]
    heading0 = torch.atan2(row0[:, cols.heading_sin], row0[:, cols.heading_cos])
    dsteps = (last - first_recent).clamp(min=0).to(obj.dtype)
    dh = torch.remainder(st.heading - heading0 + torch.pi, 2 * torch.pi) - torch.pi
    yaw_rate = torch.where(dsteps > 0, dh / (dsteps * dt).clamp(min=1e-6), torch.zeros_like(dh))
    return {"pos": st.position, "vel": st.velocity, "acc": st.acceleration, "heading": st.heading,
            "gap": st.gap.to(obj.dtype), "yaw_rate": yaw_rate.masked_fill(~st.valid, 0.0), "dt": dt}


def _reference_constvel(batch, F, K=1):
    st = _reference_state(batch)
    k = torch.arange(1, F + 1, dtype=st["dt"].dtype)
    t = torch.addcmul((st["gap"] * st["dt"])[:, None], k[None, :], st["dt"][:, None])
    traj = torch.baddbmm(st["pos"][:, None, :], t[..., None], st["vel"][:, None, :])
    return traj[:, None].expand(-1, K, F, 2).contiguous().float()


def _awkward_batch(B=37, N=5, T=11, seed=3, gaps=True, dtype=torch.float32):
    """Centre agents at varied rows (one negative index), some missing the current step, one
    with no valid step at all, per-sample step lengths."""
    b = random_batch(B, num_agents=N, past_len=T, future_len=20, seed=seed)
    d = b["input_dict"]
    g = torch.Generator().manual_seed(seed)
    d["obj_trajs"] = (d["obj_trajs"] + torch.randn(d["obj_trajs"].shape, generator=g) * 5).to(dtype)
    idx = torch.randint(0, N, (B,), generator=g)
    idx[1] = -1
    d["track_index_to_predict"] = idx
    if gaps:
        m = d["obj_trajs_mask"]
        m[torch.arange(B), idx, T - 1] = torch.rand(B, generator=g) > 0.4
        m[2, idx[2] % N] = False
        m[3, idx[3], -4:] = False
    d["dt_s"] = 0.05 + 0.1 * torch.rand(B, generator=g)
    return b


@pytest.mark.parametrize("F", [7, 60, 80])
@pytest.mark.parametrize("K", [1, 6])
@pytest.mark.parametrize("case", ["gaps", "uniform", "uniform_gap", "float64", "batch1", "empty"])
def test_constvel_matches_the_plain_reference_bit_for_bit(F, K, case):
    if case in ("batch1", "empty"):
        b = random_batch(1, num_agents=4, past_len=11, future_len=F, seed=2)
        if case == "empty":
            b = {"batch_size": 0, "input_dict": {k: v[:0] for k, v in b["input_dict"].items()
                                                 if isinstance(v, torch.Tensor)}}
    elif case == "gaps":
        b = _awkward_batch()
    elif case == "float64":
        b = _awkward_batch(dtype=torch.float64)
    else:  # the fast path: one shared time row
        b = random_batch(50, num_agents=3, past_len=11, future_len=F, seed=1)
        if case == "uniform_gap":  # every centre agent misses its last 3 steps
            b["input_dict"]["obj_trajs_mask"][:, 0, -3:] = False
    p = apekit.create_expert("constvel", future_len=F, num_modes=K).predict(b)
    ref = _reference_constvel(b, F, K)
    assert p.trajectories.dtype == torch.float32 and p.trajectories.is_contiguous()
    assert torch.equal(p.trajectories, ref)
    assert torch.equal(p.probabilities, torch.eye(1, K).expand(len(ref), K))


def test_last_valid_state_matches_centre_state():
    from apekit_plugins.constvel import last_valid_state

    for b in (_awkward_batch(), _awkward_batch(gaps=False), _awkward_batch(dtype=torch.float64),
              random_batch(4, seed=0)):
        new, ref = last_valid_state(b), _reference_state(b)
        assert new.keys() == ref.keys()
        for key in ref:
            assert new[key].dtype == ref[key].dtype and torch.equal(new[key], ref[key]), key


@pytest.mark.parametrize("name", ["constacc", "constturn"])
@pytest.mark.parametrize("hypotheses", ["replicate", "speed_yaw"])
def test_other_rule_experts_match_the_reference_rollout(name, hypotheses):
    """constacc / constturn (and constvel's speed_yaw modes) on the new state gather give what
    the same closed forms give on the reference state."""
    from apekit_plugins import constvel as cv

    b = _awkward_batch()
    e = apekit.create_expert(name, future_len=30, num_modes=6, hypotheses=hypotheses)
    st = _reference_state(b)
    t = e._times(st)
    if hypotheses == "replicate":
        ref = e._rollout(st, t)[:, None].expand(-1, 6, 30, 2)
    else:
        modes = []
        for speed_factor, yaw, _ in torch.tensor(cv.SPEED_YAW_HYPOTHESES[:6]).tolist():
            st_m = dict(st, vel=st["vel"] * speed_factor, acc=st["acc"] * speed_factor,
                        yaw_rate=st["yaw_rate"] + yaw)
            modes.append(cv._ctrv(st_m, t) if yaw != 0.0 else e._rollout(st_m, t))
        ref = torch.stack(modes, dim=1)
    assert torch.equal(e.predict(b).trajectories, ref.float())
    if hypotheses == "speed_yaw":
        v = apekit.create_expert("constvel", future_len=30, num_modes=6, hypotheses=hypotheses)
        modes = []
        for speed_factor, yaw, _ in torch.tensor(cv.SPEED_YAW_HYPOTHESES[:6]).tolist():
            st_m = dict(st, vel=st["vel"] * speed_factor, yaw_rate=st["yaw_rate"] + yaw)
            modes.append(cv._ctrv(st_m, t) if yaw != 0.0 else torch.baddbmm(
                st_m["pos"][:, None, :], t[..., None], st_m["vel"][:, None, :]))
        assert torch.equal(v.predict(b).trajectories, torch.stack(modes, dim=1).float())


def test_centre_index_out_of_range_raises():
    b = _awkward_batch(N=5)
    b["input_dict"]["track_index_to_predict"][0] = 5  # would silently read sample 1's agent 0
    with pytest.raises(IndexError):
        apekit.create_expert("constvel", future_len=5).predict(b)
    one = {"batch_size": 1, "input_dict": {k: v[:1] for k, v in b["input_dict"].items() if torch.is_tensor(v)}}
    for bad in (5, -6):
        one["input_dict"]["track_index_to_predict"][0] = bad
        with pytest.raises(IndexError):
            apekit.create_expert("constvel", future_len=5).predict(one)


@pytest.mark.parametrize("sample", [0, 1, 2, 3, 4])
def test_batch_one_fast_path_matches_the_reference(sample):
    """Batch 1 takes a view-based path: each awkward sample alone (valid now or not, a negative
    centre index, no valid step at all, a gap) gives the reference bit for bit."""
    from apekit_plugins.constvel import last_valid_state

    full = _awkward_batch(B=6, seed=4)
    d = full["input_dict"]
    d["track_index_to_predict"][4] = -2
    d["obj_trajs_mask"][4, 3, -1] = True  # sample 4: valid now, negative index
    b = {"batch_size": 1, "input_dict": {k: v[sample:sample + 1] for k, v in d.items() if torch.is_tensor(v)}}
    for K in (1, 6):
        p = apekit.create_expert("constvel", future_len=30, num_modes=K).predict(b)
        assert torch.equal(p.trajectories, _reference_constvel(b, 30, K))
    new, ref = last_valid_state(b), _reference_state(b)
    assert all(torch.equal(new[k], ref[k]) for k in ref)
