"""Constant-velocity family: closed forms, gaps, modes, equivariance, speed."""

from __future__ import annotations

import math

import pytest
import torch

import apekit
from apekit.testing import random_batch


def _straight_batch(speed=10.0, heading=0.0, B=2, T=11, F=30):
    b = random_batch(B, past_len=T, future_len=F, seed=0)
    d = b["input_dict"]
    obj = d["obj_trajs"]
    vx, vy = speed * math.cos(heading), speed * math.sin(heading)
    obj[:, 0, :, 14 + T] = vx
    obj[:, 0, :, 15 + T] = vy
    obj[:, 0, :, 12 + T] = math.sin(heading)
    obj[:, 0, :, 13 + T] = math.cos(heading)
    obj[:, 0, :, 16 + T :] = 0.0
    obj[:, 0, -1, 0:2] = torch.tensor([1.0, 2.0])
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
    d["obj_trajs"][:, 0, -3, 0:2] = torch.tensor([0.0, 0.0])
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
    T = 11
    b["input_dict"]["obj_trajs"][:, 0, :, 16 + T] = -2.0  # braking at 2 m/s²: stops after 2 s, 4 m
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
    obj[:, 0, :, 12 + T] = torch.sin(h)
    obj[:, 0, :, 13 + T] = torch.cos(h)
    p = apekit.create_expert("constturn", future_len=60).predict(b)
    r = 10.0 / w
    centre = torch.tensor([1.0, 2.0 + r])
    dist = (p.trajectories[0, 0] - centre).norm(dim=-1)
    assert torch.allclose(dist, torch.full_like(dist, r), atol=1e-2)


@pytest.mark.parametrize("name", ["constvel", "constacc", "constturn"])
def test_rotation_equivariance(name):
    """Rotating the observed state rotates the prediction by the same angle."""
    b = _straight_batch(speed=8.0, heading=0.1)
    T = 11
    expert = apekit.create_expert(name, future_len=20)
    p0 = expert.predict(b).trajectories
    a = 0.9
    R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    obj = b["input_dict"]["obj_trajs"]
    for cols in ((0, 1), (14 + T, 15 + T), (16 + T, 17 + T)):
        xy = obj[..., list(cols)] @ R.T
        obj[..., cols[0]], obj[..., cols[1]] = xy[..., 0], xy[..., 1]
    hd = torch.atan2(obj[..., 12 + T], obj[..., 13 + T]) + a
    obj[..., 12 + T], obj[..., 13 + T] = torch.sin(hd), torch.cos(hd)
    p1 = expert.predict(b).trajectories
    assert torch.allclose(p0 @ R.T, p1, atol=1e-3)
