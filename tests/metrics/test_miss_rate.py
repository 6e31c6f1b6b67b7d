"""Waymo's speed-scaled miss box (edges, rotation, speed scale, steps) and AV2's 2 m miss."""

from __future__ import annotations

import numpy as np
import pytest

from apekit.errors import InvalidValueError
from apekit.metrics import av2_miss_rate, missrate, speed_scale, waymo_miss_rate


@pytest.mark.parametrize(
    "speed, scale",
    [(0.0, 0.5), (1.0, 0.5), (1.4, 0.5), (6.2, 0.75), (11.0, 1.0), (11.0001, 1.0), (30.0, 1.0)],
)
def test_speed_scale(speed, scale):
    assert speed_scale([speed])[0] == pytest.approx(scale, abs=1e-12)


def test_speed_scale_edges_are_exact():
    assert speed_scale([1.4, 11.0]).tolist() == [0.5, 1.0]


def _one(err_xy, *, F=30, heading=0.0, velocity=(20.0, 0.0), at=None, modes=None, conf=None):
    """One sample, ground truth at the origin (so errors are exact), prediction = err."""
    gt = np.zeros((1, F, 2))
    errs = [err_xy] if modes is None else modes
    pred = np.repeat(gt[:, None], len(errs), axis=1).copy()
    for m, e in enumerate(errs):
        pred[0, m] += np.asarray(e, float)
    if at is not None:  # a different error at one 10 Hz index
        pred[0, 0, at[0]] = gt[0, at[0]] + np.asarray(at[1], float)
    conf = np.full((1, len(errs)), 1.0 / len(errs)) if conf is None else np.asarray([conf], float)
    return pred, conf, gt, np.full((1, F), heading), np.asarray([velocity], float)


@pytest.mark.parametrize(
    "err, heading, velocity, missed",
    [
        # scale 1.0 (20 m/s): box at 3 s is |lat| <= 1.0, |lon| <= 2.0, equality a hit
        ((2.0, 1.0), 0.0, (20.0, 0.0), 0.0),
        ((-2.0, -1.0), 0.0, (20.0, 0.0), 0.0),
        ((np.nextafter(2.0, 3), 0.0), 0.0, (20.0, 0.0), 1.0),
        ((0.0, np.nextafter(1.0, 2)), 0.0, (20.0, 0.0), 1.0),
        ((1.5, 1.5), 0.0, (20.0, 0.0), 1.0),
        # rotation: heading pi/2 puts lon along +y and lat along -x
        ((1.0, 2.0), np.pi / 2, (0.0, 20.0), 0.0),
        ((2.0, 1.0), np.pi / 2, (0.0, 20.0), 1.0),
        ((1.0, 2.1), np.pi / 2, (0.0, 20.0), 1.0),
        ((-2.0, 0.0), np.pi, (-20.0, 0.0), 0.0),
        # speed scale: 1.4 m/s -> 0.5 (box 0.5 x 1.0); 11 m/s -> 1.0; 6.2 m/s -> 0.75
        ((1.0, 0.5), 0.0, (1.4, 0.0), 0.0),
        ((1.0, np.nextafter(0.5, 1)), 0.0, (1.4, 0.0), 1.0),
        ((np.nextafter(1.0, 2), 0.0), 0.0, (1.4, 0.0), 1.0),
        ((1.0, 0.5), 0.0, (0.0, 1.4), 0.0),  # speed is |v|, direction does not matter
        ((2.0, 1.0), 0.0, (11.0, 0.0), 0.0),
        ((2.0, 1.0), 0.0, (10.9, 0.0), 1.0),
        ((1.5, 0.75), 0.0, (6.2, 0.0), 0.0),
        ((1.5, 0.8), 0.0, (6.2, 0.0), 1.0),
    ],
)
def test_waymo_box(err, heading, velocity, missed):
    pred, conf, gt, h, v = _one(err, heading=heading, velocity=velocity)
    r = waymo_miss_rate(pred, conf, gt, None, h, v)
    assert r.per_sample.tolist() == [[missed]]
    assert r.value == missed and r.convention == "waymo"


@pytest.mark.parametrize(
    "seconds, lat, lon",
    [(3.0, 1.0, 2.0), (5.0, 1.8, 3.6), (8.0, 3.0, 6.0)],
)
def test_waymo_thresholds_per_step(seconds, lat, lon):
    idx = int(round(seconds * 10)) - 1  # τ(s): 29, 49, 79
    col = {3.0: 0, 5.0: 1, 8.0: 2}[seconds]
    # Large error everywhere except exactly the box edge at τ(s): only that step hits.
    pred, conf, gt, h, v = _one((50.0, 50.0), F=80, at=(idx, (lon, lat)))
    r = waymo_miss_rate(pred, conf, gt, None, h, v)
    expected = [1.0, 1.0, 1.0]
    expected[col] = 0.0
    assert r.per_sample[0].tolist() == expected
    pred, conf, gt, h, v = _one((50.0, 50.0), F=80, at=(idx, (lon * 1.001, lat)))
    assert waymo_miss_rate(pred, conf, gt, None, h, v).per_sample[0].tolist() == [1.0, 1.0, 1.0]


def test_waymo_invalid_step_skipped():
    pred, conf, gt, h, v = _one((0.0, 0.0), F=80)
    valid = np.ones((1, 80), bool)
    valid[0, 49] = False  # τ(5 s)
    h[0, 49] = np.nan  # an invalid step's heading may be anything
    gt[0, 49] = np.nan
    r = waymo_miss_rate(pred, conf, gt, valid, h, v)
    assert np.isnan(r.per_sample[0, 1])
    assert r.per_sample[0, [0, 2]].tolist() == [0.0, 0.0]
    assert r.count == 2
    assert set(r.breakdown) == {"VEHICLE@3s", "VEHICLE@8s"}


def test_waymo_fewer_modes_and_top_k_by_confidence():
    modes = [(9.0, 0.0)] * 6 + [(0.0, 0.0)]
    # The only hitting mode is submitted last but is the most confident: kept under k=6.
    pred, conf, gt, h, v = _one(None, modes=modes, conf=[.1] * 6 + [.4])
    assert waymo_miss_rate(pred, conf, gt, None, h, v).value == 0.0
    # Least confident: dropped by the top-6 selection, kept with k=7.
    pred, conf, gt, h, v = _one(None, modes=modes, conf=[.15] * 6 + [.1])
    assert waymo_miss_rate(pred, conf, gt, None, h, v).value == 1.0
    assert waymo_miss_rate(pred, conf, gt, None, h, v, k=7).value == 0.0
    # Two modes only: used as they are.
    pred, conf, gt, h, v = _one(None, modes=[(9.0, 0.0), (1.0, 0.5)])
    assert waymo_miss_rate(pred, conf, gt, None, h, v).value == 0.0


def test_waymo_short_future_says_so():
    pred, conf, gt, h, v = _one((0.0, 0.0), F=60)
    r = waymo_miss_rate(pred, conf, gt, None, h, v)
    assert r.measurement_times_s == (3.0, 5.0)
    assert any("8 s" in n for n in r.notes)


@pytest.mark.parametrize(
    "fde, missed", [(2.0, 0.0), (np.nextafter(2.0, 3), 1.0), (0.0, 0.0), (5.0, 1.0)]
)
def test_av2_miss(fde, missed):
    pred, conf, gt, _, _ = _one((0.0, 0.0), F=60, modes=[(fde, 0.0), (fde + 3.0, 0.0)], conf=[.3, .7])
    r = av2_miss_rate(pred, conf, gt)
    assert r.per_sample.tolist() == [missed] and r.convention == "av2"
    assert missrate(pred, conf, gt, convention="av2").value == missed


def test_av2_miss_invalid_final_step_skipped():
    pred, conf, gt, _, _ = _one((0.0, 0.0), F=60)
    valid = np.ones((1, 60), bool)
    valid[0, -1] = False
    r = av2_miss_rate(pred, conf, gt, valid)
    assert r.value is None and r.count == 0 and np.isnan(r.per_sample[0])
    assert any("skipped" in n for n in r.notes)


@pytest.mark.parametrize(
    "change, field",
    [
        ({"h": None}, "gt_heading"),
        ({"v": None}, "current_velocity"),
        ({"h": np.zeros((1, 29))}, "gt_heading"),
        ({"v": np.zeros((1, 1))}, "current_velocity"),
        ({"v": np.array([[np.nan, 0.0]])}, "current_velocity"),
        ({"h": np.full((1, 30), np.inf)}, "gt_heading"),
    ],
)
def test_waymo_miss_rejects(change, field):
    pred, conf, gt, h, v = _one((0.0, 0.0))
    h = change.get("h", h) if "h" in change else h
    v = change.get("v", v) if "v" in change else v
    with pytest.raises(InvalidValueError) as e:
        waymo_miss_rate(pred, conf, gt, None, h, v)
    assert e.value.field == field
