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


@pytest.mark.parametrize("name", ["constvel", "constacc", "constturn"])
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


@pytest.mark.parametrize("name", ["constvel", "constacc", "constturn"])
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
