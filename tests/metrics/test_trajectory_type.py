"""Trajectory-type buckets and threshold edges under the current and the legacy rules."""

from __future__ import annotations

import numpy as np
import pytest

from apekit.errors import InvalidValueError
from apekit.metrics import TrajectoryType as TT
from apekit.metrics import classify_from_deltas, classify_trajectory, map_bucket
from apekit.data.trajectory_type import wrap_angle

PI6 = np.pi / 6
FAST = 10.0  # m/s, never stationary

# (dx, dy, heading_diff, start_speed, end_speed, current code, legacy code)
CASES = [
    # stationary: v_max < 2 and D < 3 (current) / 5 (legacy)
    (1.0, 0.0, 0.0, 1.0, 1.0, TT.STATIONARY, TT.STATIONARY),
    (2.9, 0.0, 0.0, 1.9, 1.9, TT.STATIONARY, TT.STATIONARY),
    (3.0, 0.0, 0.0, 1.0, 1.0, TT.STRAIGHT, TT.STATIONARY),  # D == 3.0 is not < 3.0
    (4.9, 0.0, 0.0, 1.0, 1.0, TT.STRAIGHT, TT.STATIONARY),
    (5.0, 0.0, 0.0, 1.0, 1.0, TT.STRAIGHT, TT.STRAIGHT),  # D == 5.0 is not < 5.0
    (1.0, 0.0, 0.0, 2.0, 1.0, TT.STRAIGHT, TT.STRAIGHT),  # v_max == 2.0 is not < 2.0
    (1.0, 0.0, 0.0, 1.0, 2.0, TT.STRAIGHT, TT.STRAIGHT),  # the end speed counts too
    # straight / straight-left / straight-right: |dy| < 2.5 (current) / 5.0 (legacy)
    (20.0, 2.4, 0.1, FAST, FAST, TT.STRAIGHT, TT.STRAIGHT),
    (20.0, 2.5, 0.1, FAST, FAST, TT.STRAIGHT_LEFT, TT.STRAIGHT),
    (20.0, -2.5, -0.1, FAST, FAST, TT.STRAIGHT_RIGHT, TT.STRAIGHT),
    (20.0, 4.9, 0.1, FAST, FAST, TT.STRAIGHT_LEFT, TT.STRAIGHT),
    (20.0, 5.0, 0.1, FAST, FAST, TT.STRAIGHT_LEFT, TT.STRAIGHT_LEFT),
    (20.0, -5.0, -0.1, FAST, FAST, TT.STRAIGHT_RIGHT, TT.STRAIGHT_RIGHT),
    # heading threshold: |dh| < pi/6 is straight-ish, pi/6 itself is a turn
    (20.0, 1.0, np.nextafter(PI6, 0), FAST, FAST, TT.STRAIGHT, TT.STRAIGHT),
    (20.0, 1.0, PI6, FAST, FAST, TT.LEFT_TURN, TT.LEFT_TURN),
    (20.0, -1.0, -PI6, FAST, FAST, TT.RIGHT_TURN, TT.LEFT_TURN),  # legacy needs dh < -pi/6
    (20.0, -1.0, np.nextafter(-PI6, -1), FAST, FAST, TT.RIGHT_TURN, TT.RIGHT_TURN),
    # turns and U-turns: dx < 0 (current) / < -5 (legacy)
    (10.0, -10.0, -np.pi / 2, FAST, FAST, TT.RIGHT_TURN, TT.RIGHT_TURN),
    (0.0, -10.0, -np.pi / 2, FAST, FAST, TT.RIGHT_TURN, TT.RIGHT_TURN),  # dx == 0 not < 0
    (-0.1, -10.0, -3.0, FAST, FAST, TT.RIGHT_U_TURN, TT.RIGHT_TURN),
    (-5.0, -10.0, -3.0, FAST, FAST, TT.RIGHT_U_TURN, TT.RIGHT_TURN),  # -5 not < -5
    (-5.1, -10.0, -3.0, FAST, FAST, TT.RIGHT_U_TURN, TT.RIGHT_U_TURN),
    (10.0, 10.0, np.pi / 2, FAST, FAST, TT.LEFT_TURN, TT.LEFT_TURN),
    (0.0, 10.0, np.pi / 2, FAST, FAST, TT.LEFT_TURN, TT.LEFT_TURN),
    (-0.1, 10.0, 3.0, FAST, FAST, TT.LEFT_U_TURN, TT.LEFT_TURN),
    (-5.0, 10.0, 3.0, FAST, FAST, TT.LEFT_U_TURN, TT.LEFT_TURN),
    (-5.1, 10.0, 3.0, FAST, FAST, TT.LEFT_U_TURN, TT.LEFT_U_TURN),
    # heading turned left but the end lies to the right: current rule 3 only looks at dy
    (10.0, -10.0, np.pi / 2, FAST, FAST, TT.RIGHT_TURN, TT.LEFT_TURN),
    (-6.0, -10.0, np.pi / 2, FAST, FAST, TT.RIGHT_U_TURN, TT.LEFT_U_TURN),
    # heading wrap: 2*pi - 0.1 is -0.1 after wrapping (current) but a big turn unwrapped (legacy)
    (20.0, 0.5, 2 * np.pi - 0.1, FAST, FAST, TT.STRAIGHT, TT.LEFT_TURN),
    (20.0, -0.5, -2 * np.pi + 0.1, FAST, FAST, TT.STRAIGHT, TT.RIGHT_TURN),
]


@pytest.mark.parametrize("dx, dy, dh, v0, v1, current, legacy", CASES)
def test_rules_table(dx, dy, dh, v0, v1, current, legacy):
    got_c = classify_from_deltas([dx], [dy], [dh], [v0], [v1], rules="current")
    got_l = classify_from_deltas([dx], [dy], [dh], [v0], [v1], rules="legacy")
    assert (TT(int(got_c[0])), TT(int(got_l[0]))) == (current, legacy)


def test_rules_table_vectorised():
    cols = list(zip(*CASES))
    got = classify_from_deltas(*cols[:5], rules="current")
    assert got.tolist() == [int(c) for c in cols[5]]
    got = classify_from_deltas(*cols[:5], rules="legacy")
    assert got.tolist() == [int(c) for c in cols[6]]


@pytest.mark.parametrize(
    "a, expected",
    [(PI6, PI6), (-np.pi, -np.pi), (np.pi, -np.pi), (3 * np.pi / 2, -np.pi / 2), (-3.5, 2 * np.pi - 3.5)],
)
def test_wrap_angle(a, expected):
    assert wrap_angle(a) == pytest.approx(expected, abs=1e-15)
    if -np.pi <= a < np.pi:
        assert wrap_angle(a) == a  # in-range values unchanged, bit for bit


def test_map_bucket_bins_right_u_turns():
    assert map_bucket([-1, 0, 1, 2, 3, 4, 5, 6, 7]).tolist() == [-1, 0, 1, 2, 3, 5, 5, 6, 7]


def _arc(radius, sweep, speed=10.0, F=80, dt=0.1):
    """A circular arc from the origin heading +x (left if sweep > 0); positions and headings."""
    s = speed * dt * np.arange(1, F + 1)
    if radius is None:
        return np.stack([s, np.zeros(F)], -1), np.zeros(F)
    ang = s / radius * np.sign(sweep)
    xy = np.stack([radius * np.sin(np.abs(ang)), np.sign(sweep) * radius * (1 - np.cos(ang))], -1)
    return xy, ang


@pytest.mark.parametrize(
    "radius, sweep, expected",
    [
        # 80 m of travel at 10 m/s; on radius r the heading turns 80 / r rad
        (None, 0, TT.STRAIGHT),
        (5000.0, 1, TT.STRAIGHT),  # 0.016 rad, 0.64 m to the left
        (1000.0, 1, TT.STRAIGHT_LEFT),  # 0.08 rad, 3.2 m to the left
        (1000.0, -1, TT.STRAIGHT_RIGHT),
        (60.0, 1, TT.LEFT_TURN),  # 1.33 rad, end ahead (dx = 58 m)
        (60.0, -1, TT.RIGHT_TURN),
        (30.0, 1, TT.LEFT_TURN),  # 2.67 rad, end still ahead (dx = 13.6 m)
        (22.0, 1, TT.LEFT_U_TURN),  # 3.64 rad, end behind the start (dx = -10.5 m)
        (22.0, -1, TT.RIGHT_U_TURN),
    ],
)
def test_classify_trajectory_end_to_end(radius, sweep, expected):
    xy, h = _arc(radius, sweep)
    got = classify_trajectory(xy[None], None, h[None], [[10.0, 0.0]])
    assert TT(int(got[0])) == expected


def test_classify_world_frame_matches_agent_frame():
    xy, h = _arc(60.0, -1)
    theta, origin = 0.7, np.array([100.0, -50.0])
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    world = xy @ rot.T + origin
    vel = rot @ np.array([10.0, 0.0])
    got = classify_trajectory(
        world[None], None, (h + theta)[None], vel[None], current_xy=origin[None],
        current_heading=[theta],
    )
    assert TT(int(got[0])) == TT.RIGHT_TURN


def test_classify_uses_last_valid_step_and_flags_unclassifiable():
    xy, h = _arc(None, 0)
    gt = np.stack([xy, xy, xy])
    hd = np.stack([h, h, h])
    valid = np.ones((3, 80), bool)
    valid[0, 2:] = False  # last valid step 1: 2 m travelled
    valid[1, :] = False  # no valid future step
    gt[1] = np.nan  # ... and its (invalid) values may be anything
    hd[1] = np.nan
    vel = np.array([[1.0, 0.0], [10.0, 0.0], [10.0, 0.0]])
    got = classify_trajectory(gt, valid, hd, vel, gt_velocity=np.full((3, 80, 2), 1.0),
                              current_valid=[True, True, False])
    # sample 0: D = 2 m, speeds |(1, 0)| and |(1, 1)| = 1.41 -> stationary
    assert got.tolist() == [TT.STATIONARY, -1, -1]


def test_end_speed_estimated_from_positions():
    # Slow start, 2 m in the last 0.1 s step: estimated end speed 20 m/s -> not stationary.
    gt = np.zeros((1, 10, 2))
    gt[0, -1, 0] = 2.0
    got = classify_trajectory(gt, None, np.zeros((1, 10)), [[0.0, 0.0]])
    assert TT(int(got[0])) == TT.STRAIGHT
    # Same end point reached slowly (gap of 10 steps since the current state): 2 m/s -> straight
    valid = np.zeros((1, 10), bool)
    valid[0, -1] = True
    gt2 = np.full((1, 10, 2), np.nan)
    gt2[0, -1] = [2.0, 0.0]
    got = classify_trajectory(gt2, valid, np.zeros((1, 10)), [[0.0, 0.0]])
    assert TT(int(got[0])) == TT.STRAIGHT  # 2.0 m/s is not < 2.0
    gt2[0, -1] = [1.9, 0.0]
    got = classify_trajectory(gt2, valid, np.zeros((1, 10)), [[0.0, 0.0]])
    assert TT(int(got[0])) == TT.STATIONARY


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"gt_heading": np.zeros((1, 5))}, "gt_heading"),
        ({"current_velocity": np.zeros((2, 2))}, "current_velocity"),
        ({"current_xy": np.zeros((1, 3))}, "current_xy"),
        ({"gt_velocity": np.zeros((1, 10, 1))}, "gt_velocity"),
        ({"gt_heading": np.full((1, 10), np.nan)}, "gt_heading"),
        ({"rules": "2019"}, "rules"),
    ],
)
def test_classify_rejects(kwargs, field):
    args = {"gt": np.zeros((1, 10, 2)), "gt_valid": None, "gt_heading": np.zeros((1, 10)),
            "current_velocity": np.zeros((1, 2))}
    args.update(kwargs)
    with pytest.raises(InvalidValueError) as e:
        classify_trajectory(**args)
    assert e.value.field == field
