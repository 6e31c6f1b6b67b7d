"""Tests of the development presets (``arterial``, ``stopgo``, ``junction``, ``noisy``, ``rural``): each
yields valid scenarios, is deterministic per seed, builds batches, and shifts the statistic it
is meant to shift relative to ``urban`` (measured here)."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from apekit.data.dataset import load_dataset
from apekit.data.readers.synthetic import SyntheticSource, parse_spec
from apekit.data.schema import ObjectType
from apekit.data.sources import iter_scenarios
from apekit.data.synthetic import generate_scenario, get_preset, list_presets
from apekit.data.synthetic.roads import TurnKind
from apekit.data.synthetic.traffic import vehicle_poses

from synthetic_helpers import generated, scenario_digest

DEV = ["arterial", "stopgo", "junction", "noisy", "rural"]
N_STAT = 6  # scenarios per preset for the statistics




def _vehicle_speeds(preset: str) -> np.ndarray:
    out = []
    for i in range(N_STAT):
        tr = generated(preset, i).scenario.tracks
        veh = (tr.object_type == ObjectType.VEHICLE)[:, None] & tr.valid
        out.append(np.linalg.norm(tr.velocity_mps, axis=-1)[veh])
    return np.concatenate(out)


# --------------------------------------------------------------------------------------------
# registry, validity, determinism
# --------------------------------------------------------------------------------------------


def test_dev_presets_are_registered_and_described():
    names = list_presets()
    assert names[:3] == ["urban", "highway", "urban_lht"]
    assert set(DEV) <= set(names)
    for name in DEV:
        text = get_preset(name).describe()
        assert text.startswith(name) and "speed_mean_mps" in text and "sensor_range_m" in text
        assert parse_spec(f"synthetic:{name}?n=3&seed=2").preset == name
        assert SyntheticSource.list_items(f"synthetic:{name}?n=2")[1] == \
            f"synthetic:{name}?seed=0&index=1&steps=91"
    assert "at least 70% of the window" in get_preset("noisy").describe()


@pytest.mark.parametrize("preset", DEV)
def test_dev_scenarios_are_valid(preset):
    p = get_preset(preset)
    for i in range(2):
        sc = generated(preset, i).scenario
        assert sc.validate() is sc
        assert sc.scenario_id == f"{preset}-{i:06d}" and sc.dataset_name == f"synthetic-{preset}"
        assert sc.num_steps == 91 and sc.current_index == 10
        tr = sc.tracks
        assert np.isfinite(tr.position_m).all() and np.isfinite(tr.velocity_mps).all()
        assert len(set(tr.track_id)) == tr.num_tracks
        assert tr.valid[sc.sdc_index].all() and tr.object_type[sc.sdc_index] == ObjectType.VEHICLE
        assert not tr.position_m[~tr.valid].any() and not tr.velocity_mps[~tr.valid].any()
        ttp = sc.tracks_to_predict
        assert ttp.size <= p.max_tracks_to_predict and sc.sdc_index not in ttp
        assert np.all(tr.object_type[ttp] == ObjectType.VEHICLE) and tr.valid[ttp, 10].all()
        assert np.all(tr.valid[ttp].mean(axis=1) >= p.predict_min_valid_fraction)
        types = set(sc.map_features.counts_by_type())
        if preset == "rural":  # open road: no junctions, signals or crosswalks
            assert {"LANE_FREEWAY", "ROAD_EDGE_BOUNDARY", "ROAD_LINE_SOLID_SINGLE_YELLOW"} <= types
            assert "CROSSWALK" not in types and len(sc.dynamic_map_states.lane_id) == 0
        else:
            assert {"LANE_SURFACE_STREET", "ROAD_EDGE_BOUNDARY", "CROSSWALK"} <= types
            assert len(sc.dynamic_map_states.lane_id) > 0


@pytest.mark.parametrize("preset", DEV)
def test_dev_presets_are_deterministic_per_seed(preset):
    a = generate_scenario(preset, 2, 3)
    generate_scenario(preset, 2, 4)
    assert scenario_digest(generate_scenario(preset, 2, 3)) == scenario_digest(a)
    assert scenario_digest(generate_scenario(preset, 5, 3)) != scenario_digest(a)
    assert scenario_digest(generated(preset, 0).scenario) != scenario_digest(generated("urban", 0).scenario)


def test_dev_presets_read_through_iter_scenarios():
    for name in DEV:
        ids = [s.scenario_id for s in iter_scenarios(f"synthetic:{name}?n=2&seed=1&steps=20")]
        assert ids == [f"{name}-s1-000000", f"{name}-s1-000001"]


@pytest.mark.parametrize("preset", DEV)
def test_dev_presets_build_batches_without_nan(preset, tmp_path):
    ds = load_dataset(f"synthetic:{preset}?n=3&seed=0", "small", cache_dir=tmp_path, workers=1,
                      progress=False)
    assert len(ds) > 0 and set(ds.store.dataset_names) == {f"synthetic-{preset}"}
    batch = ds.batch(list(range(min(len(ds), 8))))["input_dict"]
    floats = [v for v in batch.values() if isinstance(v, torch.Tensor) and v.is_floating_point()]
    assert floats and all(torch.isfinite(v).all() for v in floats)


@pytest.mark.parametrize("preset", ["arterial", "junction", "stopgo", "rural"])
def test_dev_lane_graph_is_connected_and_vehicles_do_not_collide(preset):
    g = generated(preset, 0)
    net, trace = g.network, g.trace
    lanes = net.lanes
    rows, cols = np.nonzero(net.successors >= 0)
    succ = net.successors[rows, cols]
    np.testing.assert_allclose(lanes.points_m[lanes.offsets[1:] - 1][rows],
                               lanes.points_m[lanes.offsets[:-1]][succ], atol=1e-6)
    src = np.flatnonzero(net.left_neighbor >= 0)
    s = 0.5 * lanes.length_m[src]
    gap = lanes.locate(net.left_neighbor[src], lanes.transfer(s, src, net.left_neighbor[src]),
                       heading=False) - lanes.locate(src, s, heading=False)
    np.testing.assert_allclose(np.linalg.norm(gap, axis=1), net.lane_width_m[src], atol=0.05)
    worst = np.inf
    for k in range(0, trace.active.shape[1], 5):
        on = np.flatnonzero(trace.active[:, k])
        order = np.lexsort((trace.s_m[on, k], trace.lane[on, k]))
        on = on[order]
        same = trace.lane[on[1:], k] == trace.lane[on[:-1], k]
        gaps = (trace.s_m[on[1:], k] - trace.s_m[on[:-1], k]
                - 0.5 * (trace.size_m[on[1:], 0] + trace.size_m[on[:-1], 0]))
        if same.any():
            worst = min(worst, float(gaps[same].min()))
    assert worst > -0.05, worst


# --------------------------------------------------------------------------------------------
# the statistic each preset shifts
# --------------------------------------------------------------------------------------------


def test_arterial_is_faster_than_urban_and_slower_than_highway():
    u, a, h = (_vehicle_speeds(p) for p in ("urban", "arterial", "highway"))
    moving = [x[x > 1.0].mean() for x in (u, a, h)]
    p90 = [np.quantile(x, 0.9) for x in (u, a, h)]
    assert a.mean() > 1.8 * u.mean() and a.mean() < 0.5 * h.mean(), (u.mean(), a.mean(), h.mean())
    assert moving[0] * 1.5 < moving[1] < moving[2], moving
    assert p90[0] * 1.4 < p90[1] < p90[2], p90
    lanes_per_dir = [(generated("arterial", i).network.left_neighbor >= 0).sum() for i in range(2)]
    assert min(lanes_per_dir) > 0
    assert (get_preset("arterial").traffic.speed_mean_mps - get_preset("urban").traffic.speed_mean_mps) >= 4


def _hard_braking_share(preset: str) -> float:
    """Share of moving-vehicle time (true states) decelerating harder than 3 m/s^2 (over 0.5 s)."""
    hard = total = 0
    for i in range(N_STAT):
        t = generated(preset, i).trace
        v, act = t.speed_mps, t.active
        ok = act[:, 5:] & act[:, :-5] & (v[:, :-5] > 0.5)
        acc = (v[:, 5:] - v[:, :-5]) / 0.5
        hard += int((acc[ok] < -3.0).sum())
        total += int(ok.sum())
    return hard / total


def _restarts_per_vehicle_minute(preset: str) -> float:
    """Standstill (< 0.5 m/s) to moving (> 2 m/s within 3 s) transitions per vehicle-minute."""
    starts = minutes = 0
    for i in range(N_STAT):
        t = generated(preset, i).trace
        stopped = (t.speed_mps < 0.5) & t.active
        go = stopped[:, :-30] & ~stopped[:, 1:-29] & (t.speed_mps[:, 30:] > 2.0) & t.active[:, 30:]
        starts += int(go.sum())
        minutes += t.active.sum() * 0.1 / 60.0
    return starts / minutes


def test_stopgo_brakes_hard_and_restarts_more_often_than_urban():
    u, s = _hard_braking_share("urban"), _hard_braking_share("stopgo")
    assert s > 3.0 * u, (u, s)
    ru, rs = _restarts_per_vehicle_minute("urban"), _restarts_per_vehicle_minute("stopgo")
    assert rs > 1.2 * ru, (ru, rs)


def _junction_geometry(preset: str):
    """Share of junction connectors whose heading change is oblique (20-70 or 110-160 degrees),
    and the largest number of approaches of any junction."""
    oblique, arms = [], []
    for i in range(N_STAT):
        net = generated(preset, i).network
        lanes, j = net.lanes, np.flatnonzero(net.is_junction)
        dh = np.degrees(np.abs(np.angle(np.exp(1j * (lanes.heading_rad[lanes.offsets[j + 1] - 1]
                                                     - lanes.heading_rad[lanes.offsets[j]])))))
        oblique.append(((dh > 20) & (dh < 70)) | ((dh > 110) & (dh < 160)))
        plan = net.signals
        # Approaches of a junction: its controlled lanes' distinct predecessor streets, counted
        # by the end points of their kerb-side edges (one cluster per street).
        for x in np.unique(plan.junction):
            end = lanes.points_m[lanes.offsets[plan.lane[plan.junction == x] + 1] - 1]
            h = np.arctan2(*(end - end.mean(axis=0)).T[::-1])
            arms.append(len(_clusters(np.sort(h), 0.35)))
    return float(np.concatenate(oblique).mean()), max(arms)


def _clusters(sorted_angles: np.ndarray, tol: float) -> list:
    gaps = np.diff(np.concatenate([sorted_angles, [sorted_angles[0] + 2 * np.pi]]))
    return list(np.flatnonzero(gaps > tol))


def test_junction_has_oblique_and_many_armed_junctions():
    (ou, au), (oj, aj) = _junction_geometry("urban"), _junction_geometry("junction")
    assert ou < 0.05 and oj > 0.25, (ou, oj)
    assert au == 4 and aj >= 5, (au, aj)
    turns = [np.isin(generated("junction", i).network.turn, [TurnKind.LEFT, TurnKind.RIGHT]).sum()
             for i in range(2)]
    assert min(turns) > 0


def _sensor_stats(preset: str):
    """Std of the observed heading's second difference (vehicles, 3 valid steps in a row),
    position error std against the true poses, and the share of steps missing inside each
    track's observed span."""
    d2, err, miss = [], [], []
    for i in range(N_STAT):
        g = generated(preset, i)
        tr = g.scenario.tracks
        veh = tr.object_type == ObjectType.VEHICLE
        v3 = tr.valid[:, 2:] & tr.valid[:, 1:-1] & tr.valid[:, :-2] & veh[:, None]
        h = tr.heading_rad
        d2.append(np.angle(np.exp(1j * (h[:, 2:] - 2 * h[:, 1:-1] + h[:, :-2])))[v3])
        n = len(g.vehicle_rows)
        pos, _, _ = vehicle_poses(g.network, g.trace, g.vehicle_rows)
        m = tr.valid[:n].copy()
        m[g.scenario.sdc_index] = False
        err.append((tr.position_m[:n, :, :2] - pos)[m].ravel())
        first = np.argmax(tr.valid, axis=1)
        last = tr.num_steps - 1 - np.argmax(tr.valid[:, ::-1], axis=1)
        miss.append(1.0 - tr.valid.sum(axis=1) / (last - first + 1))
    return (float(np.concatenate(d2).std()), float(np.concatenate(err).std()),
            float(np.concatenate(miss).mean()))


def test_noisy_has_heavier_noise_and_more_dropouts_than_urban():
    (hu, eu, mu), (hn, en, mn) = _sensor_stats("urban"), _sensor_stats("noisy")
    assert hn > 4.0 * hu, (hu, hn)
    assert 0.35 < en < 0.65 and eu < 0.15, (eu, en)
    assert mn > 0.15 and mu < 0.05, (mu, mn)
    assert sum(generated("noisy", i).scenario.tracks_to_predict.size for i in range(N_STAT)) > 0


def test_rural_is_an_open_road_with_one_lane_per_direction_tight_curves_and_no_junctions():
    """``rural`` is a development *source* of the highway kind that is not the highway: one
    lane per direction (no lane changes, no neighbours), no forks or junctions, tighter curves
    than the highway, speeds between ``arterial`` and ``highway``, enough vehicles to predict."""
    curv = {}
    for preset in ("rural", "highway"):
        ks = []
        for i in range(2):
            net = generated(preset, i).network
            if preset == "rural":
                assert (net.left_neighbor < 0).all() and (net.right_neighbor < 0).all()
                assert (net.successors >= 0).sum(axis=1).max() <= 1 and not net.is_junction.any()
            lanes = net.lanes
            for a in range(lanes.offsets.size - 1):
                p = lanes.points_m[lanes.offsets[a]:lanes.offsets[a + 1], :2]
                h = np.unwrap(np.arctan2(*np.diff(p, axis=0).T[::-1]))
                ks.append(np.abs(np.diff(h)).mean() / 0.5)  # mean curvature, 1/m
        curv[preset] = float(np.mean(ks))
    assert curv["rural"] > 2.0 * curv["highway"], curv  # measured: ~3.9x
    r, a, h = (_vehicle_speeds(p) for p in ("rural", "arterial", "highway"))
    assert a.mean() < r.mean() < h.mean(), (a.mean(), r.mean(), h.mean())
    n_predict = [generated("rural", i).scenario.tracks_to_predict.size for i in range(N_STAT)]
    assert np.mean(n_predict) >= 2.0, n_predict
