"""``evaluate`` against a plain-loop reference of Waymo's definitions, both conventions, Perf Gain."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from apekit.errors import InvalidValueError
from apekit.metrics import (
    MetricResult,
    av2_miss_rate,
    brier_minfde,
    classify_trajectory,
    evaluate,
    map_bucket,
    official_min_ade,
    official_min_fde,
    perf_gain,
)

torch.set_num_threads(1)

TIMES = {3.0: (5, 1.0, 2.0), 5.0: (9, 1.8, 3.6), 8.0: (15, 3.0, 6.0)}  # 2 Hz step, lat, lon
TYPES = {1: "VEHICLE", 2: "PEDESTRIAN", 3: "CYCLIST"}


def _ap_reference(samples, n_gt):
    """Waymo's AP: sort (ties FP first), reverse sweep over the precision/recall curve."""
    if not samples:
        return 0.0
    samples = sorted(samples, key=lambda s: (-s[0], s[1]))
    prec, rec, ctp = [], [], 0
    for i, (_, tp) in enumerate(samples):
        ctp += tp
        prec.append(ctp / (i + 1))
        rec.append(ctp / n_gt)
    hp, hr, area = prec[-1], rec[-1], 0.0
    for i in range(len(samples) - 1, -1, -1):
        if prec[i] > hp:
            area += hp * (hr - rec[i])
            hp, hr = prec[i], rec[i]
    return area + hr * hp


def waymo_reference(pred, conf, gt, valid, heading, vel, otype, buckets, k=6):
    """Object-by-object loops written straight from motion-metrics.md §1-3."""
    N, K, F, _ = pred.shape
    J = F // 5
    times = [t for t, (s, _, _) in TIMES.items() if s < J]
    acc = {m: {} for m in ("minADE", "minFDE", "miss_rate")}
    pr = {}  # (type, time, bucket) -> [samples], n_gt
    soft = {}
    for n in range(N):
        name = TYPES.get(int(otype[n]))
        modes = sorted(range(K), key=lambda m: -conf[n, m])[: min(K, k)]  # stable
        v0 = math.hypot(*vel[n])
        scale = 0.5 if v0 < 1.4 else 1.0 if v0 > 11.0 else 0.5 + 0.5 * (v0 - 1.4) / 9.6
        for t in times:
            s, lat_t, lon_t = TIMES[t]
            tau = 5 * (s + 1) - 1
            ades = []
            for m in modes:
                errs = [math.dist(pred[n, m, 5 * (j + 1) - 1], gt[n, 5 * (j + 1) - 1])
                        for j in range(s + 1) if valid[n, 5 * (j + 1) - 1]]
                if errs:
                    ades.append(sum(errs) / len(errs))
            if name is None:
                continue
            if ades:
                acc["minADE"].setdefault((name, t), []).append(min(ades))
            if not valid[n, tau]:
                continue
            acc["minFDE"].setdefault((name, t), []).append(
                min(math.dist(pred[n, m, tau], gt[n, tau]) for m in modes))
            hits = []
            for m in modes:
                dx, dy = pred[n, m, tau] - gt[n, tau]
                th = heading[n, tau]
                lon = dx * math.cos(th) + dy * math.sin(th)
                lat = -dx * math.sin(th) + dy * math.cos(th)
                hits.append(abs(lat) <= scale * lat_t and abs(lon) <= scale * lon_t)
            acc["miss_rate"].setdefault((name, t), []).append(0.0 if any(hits) else 1.0)
            b = int(buckets[n])
            if b < 0:
                continue
            for store, is_soft in ((pr, False), (soft, True)):
                samples, cnt = store.get((name, t, b), ([], 0))
                found = False
                for m, h in zip(modes, hits):
                    if h and not found:
                        samples.append((conf[n, m], True))
                        found = True
                    elif h and is_soft:
                        continue
                    else:
                        samples.append((conf[n, m], False))
                store[(name, t, b)] = (samples, cnt + 1)
    out = {m: float(np.mean([np.mean(v) for v in d.values()])) if d else None for m, d in acc.items()}
    out["breakdown"] = {m: {f"{ty}@{t:g}s": float(np.mean(v)) for (ty, t), v in d.items()}
                        for m, d in acc.items()}
    present = {TYPES[int(o)] for o in otype if int(o) in TYPES}
    for key, store in (("mAP", pr), ("soft_mAP", soft)):
        per = []
        for ty in present:
            for t in times:
                aps = [_ap_reference(smp, cnt) for (a, b_t, _), (smp, cnt) in store.items()
                       if a == ty and b_t == t and smp]
                per.append(float(np.mean(aps)) if aps else 0.0)
        out[key] = float(np.mean(per)) if per else None
    return out


def _scenes(n=60, K=8, F=80, seed=0):
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0.0, 15.0, n)
    yaw = rng.normal(0, 0.3, n)
    t = np.arange(1, F + 1) * 0.1
    heading = yaw[:, None] * t[None]
    gt = np.stack([np.cumsum(speed[:, None] * np.cos(heading), 1) * 0.1,
                   np.cumsum(speed[:, None] * np.sin(heading), 1) * 0.1], -1)
    pred = gt[:, None] + rng.normal(0, 1, (n, K, 1, 2)) * t[None, None, :, None] * 0.6
    conf = np.round(rng.random((n, K)), 1)  # ties in confidence
    valid = rng.random((n, F)) > 0.05
    valid[:5, 29] = False
    valid[5:8, 60:] = False
    gt[~valid] = np.nan  # invalid steps may hold anything
    heading[~valid] = np.nan
    vel = np.stack([speed, np.zeros(n)], 1)
    vel[0] = [1.4, 0.0]
    vel[1] = [11.0, 0.0]
    otype = rng.integers(1, 5, n)  # includes 4 (OTHER), not scored
    return pred, conf, gt, valid, heading, vel, otype


@pytest.mark.parametrize("K, F", [(8, 80), (4, 80), (6, 60)])
def test_waymo_suite_matches_loop_reference(K, F):
    pred, conf, gt, valid, heading, vel, otype = _scenes(K=K, F=F, seed=K + F)
    types = np.random.default_rng(1).integers(-1, 8, len(gt))  # incl. -1 and right U-turns (4)
    r = evaluate(pred, conf, gt, valid, convention="waymo", gt_heading=heading,
                 current_velocity=vel, object_type=otype, trajectory_type=types)
    ref = waymo_reference(pred, conf, gt, valid, heading, vel, otype, map_bucket(types))
    for name in ("minADE", "minFDE", "miss_rate", "mAP", "soft_mAP"):
        assert getattr(r, name) == pytest.approx(ref[name], rel=1e-9, abs=1e-12), name
    for name in ("minADE", "minFDE", "miss_rate"):
        assert r.metrics[name].breakdown == pytest.approx(ref["breakdown"][name], rel=1e-9)
    assert r.convention == "waymo" and r.brier_minFDE is None
    assert r.measurement_times_s == ((3.0, 5.0, 8.0) if F == 80 else (3.0, 5.0))


def test_waymo_suite_classifies_trajectories_itself():
    pred, conf, gt, valid, heading, vel, otype = _scenes(seed=4)
    vel_f = np.zeros(gt.shape)  # end speed from a given velocity array
    codes = classify_trajectory(gt, valid, heading, vel, gt_velocity=vel_f, rules="legacy")
    a = evaluate(pred, conf, gt, valid, gt_heading=heading, current_velocity=vel, object_type=otype,
                 gt_velocity=vel_f, type_rules="legacy")
    b = evaluate(pred, conf, gt, valid, gt_heading=heading, current_velocity=vel, object_type=otype,
                 trajectory_type=codes)
    assert (a.mAP, a.soft_mAP) == (b.mAP, b.soft_mAP)
    assert a.mAP is not None


def test_av2_suite_matches_single_metrics():
    pred, conf, gt, valid, heading, vel, otype = _scenes(K=6, F=60, seed=9)
    conf = conf + 0.01
    conf /= conf.sum(1, keepdims=True)
    r = evaluate(pred, conf, gt, valid, convention="av2", gt_heading=heading, current_velocity=vel)
    assert r.minADE == pytest.approx(official_min_ade(pred, conf, gt, valid, convention="av2").value)
    assert r.minFDE == pytest.approx(official_min_fde(pred, conf, gt, valid, convention="av2").value)
    assert r.miss_rate == pytest.approx(av2_miss_rate(pred, conf, gt, valid).value)
    assert r.brier_minFDE == pytest.approx(brier_minfde(pred, conf, gt, valid).value)
    # mAP under av2 uses Waymo's definition at the Waymo times that fit (here 3 s and 5 s)
    w = evaluate(pred, conf, gt, valid, convention="waymo", gt_heading=heading, current_velocity=vel)
    assert r.mAP == w.mAP and r.soft_mAP == w.soft_mAP
    assert r.convention == "av2" and r.measurement_times_s == (6.0,)
    assert any("Waymo's definition" in n for n in r.notes)
    assert r.counts["minADE"] == int(valid[:, -1].sum())


def test_without_heading_the_box_metrics_are_none_and_say_why():
    pred, conf, gt, valid, *_ = _scenes(n=10, seed=2)
    r = evaluate(pred, conf, gt, valid, convention="waymo")
    assert r.minADE is not None and r.miss_rate is None and r.mAP is None and r.soft_mAP is None
    assert any("gt_heading and current_velocity" in n for n in r.notes)
    conf = conf + 0.01
    r = evaluate(pred, conf / conf.sum(1, keepdims=True), gt, valid, convention="av2")
    assert r.miss_rate is not None and r.mAP is None


def test_result_as_dict_is_json_and_names_convention():
    pred, conf, gt, valid, heading, vel, otype = _scenes(n=20, F=60, seed=5)
    r = evaluate(pred, conf, gt, valid, gt_heading=heading, current_velocity=vel, object_type=otype)
    assert isinstance(r, MetricResult)
    d = json.loads(json.dumps(r.as_dict()))
    assert d["convention"] == "waymo" and d["k"] == 6 and d["num_samples"] == 20
    assert d["measurement_times_s"] == [3.0, 5.0]
    assert any("8 s" in n for n in d["notes"])
    assert set(d["breakdown"]) == {"minADE", "minFDE", "miss_rate", "mAP", "soft_mAP"}
    for m in r.metrics.values():
        assert m.convention == "waymo"
        assert json.dumps(m.as_dict())


def test_torch_batch_inputs():
    pred, conf, gt, valid, heading, vel, otype = _scenes(n=12, K=6, seed=6)
    np_r = evaluate(pred.astype(np.float32), conf.astype(np.float32), np.nan_to_num(gt).astype(np.float32),
                    valid, gt_heading=np.nan_to_num(heading), current_velocity=vel, object_type=otype)
    t = lambda a: torch.from_numpy(np.asarray(a))  # noqa: E731
    t_r = evaluate(t(pred.astype(np.float32)), t(conf.astype(np.float32)),
                   t(np.nan_to_num(gt).astype(np.float32)), t(valid), gt_heading=t(np.nan_to_num(heading)),
                   current_velocity=t(vel), object_type=t(otype))
    assert np_r.as_dict() == t_r.as_dict()


def test_empty_input():
    r = evaluate(np.zeros((0, 6, 80, 2)), np.zeros((0, 6)), np.zeros((0, 80, 2)), convention="waymo",
                 gt_heading=np.zeros((0, 80)), current_velocity=np.zeros((0, 2)))
    assert (r.minADE, r.minFDE, r.miss_rate, r.mAP) == (None, None, None, None)


def test_suite_rejects_bad_input():
    pred, conf, gt, valid, heading, vel, _ = _scenes(n=4, seed=3)
    with pytest.raises(InvalidValueError, match="convention"):
        evaluate(pred, conf, gt, valid, convention="nuplan")
    pred[0, 0, 0, 0] = np.nan
    with pytest.raises(InvalidValueError) as e:
        evaluate(pred, conf, gt, valid)
    assert e.value.field == "predictions"


@pytest.mark.parametrize(
    "proposed, baseline, kwargs, expected",
    [
        (1.0, 2.0, {}, 50.0),
        (2.0, 2.0, {}, 0.0),
        (3.0, 2.0, {}, -50.0),
        (0.0, 4.0, {}, 100.0),
        (0.45, 0.30, {"higher_is_better": True}, 50.0),
        (0.30, 0.45, {"higher_is_better": False}, pytest.approx(33.333333333)),
    ],
)
def test_perf_gain(proposed, baseline, kwargs, expected):
    assert perf_gain(proposed, baseline, **kwargs) == pytest.approx(expected)


def test_perf_gain_arrays_and_errors():
    np.testing.assert_allclose(perf_gain([1.0, 3.0], [2.0, 2.0]), [50.0, -50.0])
    with pytest.raises(InvalidValueError):
        perf_gain(1.0, 0.0)
    with pytest.raises(InvalidValueError):
        perf_gain(np.nan, 1.0)
