"""Tests of the synthetic traffic domains (``apekit.data.synthetic``) and their reader."""

from __future__ import annotations

import os
import subprocess
import sys
from contextlib import nullcontext

import numpy as np
import pytest
from scipy.spatial import cKDTree

from apekit.data.readers.synthetic import SyntheticSource, parse_spec
from apekit.data.schema import MapFeatureType, ObjectType
from apekit.data.synthetic import (
    generate_scenario,
    get_preset,
    list_presets,
)
from apekit.data.synthetic.roads import SignalState, TurnKind
from apekit.errors import UnknownSourceError

from synthetic_helpers import generated, scenario_digest

N_STAT = 6  # scenarios per preset for the statistics tests




# --------------------------------------------------------------------------------------------
# presets
# --------------------------------------------------------------------------------------------


def test_presets_listed_described_and_unknown_rejected():
    names = list_presets()
    assert {"urban", "highway"} <= set(names)
    for name in names:
        text = get_preset(name).describe()
        assert text.startswith(name) and "speed_mean_mps" in text and "sensor_range_m" in text
    assert "speed_mean_mps: 12" in get_preset("urban").describe()
    with pytest.raises(ValueError, match="known presets: urban, highway"):
        get_preset("motorway")


# --------------------------------------------------------------------------------------------
# determinism
# --------------------------------------------------------------------------------------------


def test_same_seed_and_index_give_identical_scenarios():
    a = generate_scenario("urban", 0, 4)
    _ = generate_scenario("urban", 0, 5)  # generating others in between changes nothing
    b = generate_scenario("urban", 0, 4)
    assert scenario_digest(a) == scenario_digest(b)
    np.testing.assert_array_equal(a.tracks.position_m, b.tracks.position_m)
    np.testing.assert_array_equal(a.map_features.points_m, b.map_features.points_m)


def test_different_index_seed_or_preset_differ():
    base = scenario_digest(generated("highway", 0).scenario)
    assert scenario_digest(generated("highway", 1).scenario) != base
    assert scenario_digest(generated("highway", 0, seed=1).scenario) != base
    assert generated("highway", 0, seed=1).scenario.scenario_id == "highway-s1-000000"
    assert scenario_digest(generated("urban", 0).scenario) != scenario_digest(generated("urban_lht", 0).scenario)


def test_scenario_is_the_same_in_another_process(tmp_path):
    out = tmp_path / "other.npz"
    code = (
        "import sys, numpy as np; from apekit.data.synthetic import generate_scenario;"
        "sc = generate_scenario('urban', 3, 7); t = sc.tracks;"
        "np.savez(sys.argv[1], pos=t.position_m, vel=t.velocity_mps, valid=t.valid,"
        " ids=np.array(t.track_id), map=sc.map_features.points_m, ttp=sc.tracks_to_predict)"
    )
    env = dict(os.environ, PYTHONHASHSEED="123", OMP_NUM_THREADS="1")
    subprocess.run([sys.executable, "-c", code, str(out)], env=env, timeout=120, check=True)
    other = np.load(out)
    sc = generate_scenario("urban", 3, 7)
    np.testing.assert_array_equal(other["pos"], sc.tracks.position_m)
    np.testing.assert_array_equal(other["vel"], sc.tracks.velocity_mps)
    np.testing.assert_array_equal(other["valid"], sc.tracks.valid)
    assert tuple(other["ids"]) == sc.tracks.track_id
    np.testing.assert_array_equal(other["map"], sc.map_features.points_m)
    np.testing.assert_array_equal(other["ttp"], sc.tracks_to_predict)


# --------------------------------------------------------------------------------------------
# schema
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["urban", "highway", "urban_lht"])
def test_scenarios_follow_the_schema(preset):
    p = get_preset(preset)
    for i in range(2):
        sc = generated(preset, i).scenario
        assert sc.validate() is sc
        assert sc.scenario_id == f"{preset}-{i:06d}"
        assert sc.dataset_name == f"synthetic-{preset}"
        assert sc.num_steps == 91 and sc.current_index == 10
        assert sc.dt_s == pytest.approx(0.1)
        assert sc.source == f"synthetic:{preset}?seed=0&index={i}&steps=91"
        tr = sc.tracks
        assert len(set(tr.track_id)) == tr.num_tracks
        assert tr.object_type[sc.sdc_index] == ObjectType.VEHICLE
        assert tr.valid[sc.sdc_index].all()
        # Values at invalid steps are zero.
        assert not tr.position_m[~tr.valid].any() and not tr.velocity_mps[~tr.valid].any()
        # Tracks to predict: vehicles other than the ego, valid throughout, near the ego.
        ttp = sc.tracks_to_predict
        assert ttp.size <= p.max_tracks_to_predict and sc.sdc_index not in ttp
        assert np.all(tr.object_type[ttp] == ObjectType.VEHICLE) and tr.valid[ttp].all()
        ego = tr.position_m[sc.sdc_index, 10, :2]
        assert np.all(np.linalg.norm(tr.position_m[ttp, 10, :2] - ego, axis=1) <= p.predict_radius_m + 1)
        # Vehicle sizes around typical values.
        veh = tr.size_m[(tr.object_type == ObjectType.VEHICLE)[:, None] & tr.valid]
        assert 3.5 <= veh[:, 0].min() and veh[:, 0].max() <= 16.5
        assert 1.5 <= veh[:, 1].min() and veh[:, 1].max() <= 2.7
        # Map: typed features, lanes sampled about every 0.5-1 m.
        mf = sc.map_features
        types = set(mf.counts_by_type())
        lane_type = "LANE_FREEWAY" if preset == "highway" else "LANE_SURFACE_STREET"
        assert {lane_type, "ROAD_LINE_BROKEN_SINGLE_WHITE", "ROAD_EDGE_BOUNDARY"} <= types
        if preset != "highway":
            assert {"ROAD_LINE_SOLID_DOUBLE_YELLOW", "CROSSWALK", "LANE_BIKE_LANE"} <= types
        lane0 = mf.polyline(int(np.flatnonzero(mf.feature_type <= 3)[0]))
        step = np.linalg.norm(np.diff(lane0[:, :2], axis=0), axis=1)
        assert step.max() <= 1.0 and step.mean() >= 0.3
        # Signal states refer to map lanes and use Waymo's lane-state codes.
        dyn = sc.dynamic_map_states
        assert set(dyn.lane_id) <= set(mf.feature_id)
        assert dyn.state.shape == (len(dyn.lane_id), 91)
        if preset == "highway":
            assert len(dyn.lane_id) == 0
        else:
            assert len(dyn.lane_id) > 0
            assert set(np.unique(dyn.state)) <= {SignalState.STOP, SignalState.CAUTION, SignalState.GO}


def test_length_and_current_index_are_configurable():
    sc = generate_scenario("highway", 0, 2, num_steps=40, current_index=5)
    assert sc.num_steps == 40 and sc.current_index == 5 and sc.tracks.valid.shape[1] == 40
    assert sc.dynamic_map_states.state.shape[1] == 40
    with pytest.raises(ValueError, match="current_index"):
        generate_scenario("highway", 0, 2, num_steps=10, current_index=10)
    with pytest.raises(ValueError, match="seed"):
        generate_scenario("highway", -1, 2)


# --------------------------------------------------------------------------------------------
# what the presets draw
# --------------------------------------------------------------------------------------------


def _stats(preset: str):
    speeds, turned, tracked, curvy, junction = [], 0, 0, [], []
    for i in range(N_STAT):
        g = generated(preset, i)
        tr = g.scenario.tracks
        veh = tr.object_type == ObjectType.VEHICLE
        speeds.append(np.linalg.norm(tr.velocity_mps, axis=-1)[veh[:, None] & tr.valid])
        # Turns: heading change between the first and last valid step of well-observed tracks.
        ok = veh & (tr.valid.sum(axis=1) >= 60)
        first = np.argmax(tr.valid, axis=1)
        last = tr.num_steps - 1 - np.argmax(tr.valid[:, ::-1], axis=1)
        rows = np.arange(tr.num_tracks)
        dh = np.angle(np.exp(1j * (tr.heading_rad[rows, last] - tr.heading_rad[rows, first])))
        turned += int((ok & (np.abs(dh) > np.radians(45))).sum())
        tracked += int(ok.sum())
        # Lanes: share of lane length that curves tighter than a 50 m radius.
        lanes = g.network.lanes
        dh_l = np.abs(np.angle(np.exp(1j * np.diff(lanes.heading_rad))))
        ds = np.diff(lanes.arc_m)
        inner = ds > 0
        curvy.append(ds[inner & (dh_l > ds / 50.0)].sum() / ds[inner].sum())
        junction.append(g.network.is_junction.mean())
    return dict(speed=np.concatenate(speeds).mean(), turn=turned / max(tracked, 1),
                curvy=float(np.mean(curvy)), junction=float(np.mean(junction)))


def test_presets_differ_in_measured_statistics():
    u, h = _stats("urban"), _stats("highway")
    # Urban desired speeds ~N(12, 2) m/s with red lights and turns; highway ~N(28, 3) m/s.
    assert 1.0 < u["speed"] < 10.0, u
    assert 18.0 < h["speed"] < 32.0, h
    assert u["curvy"] > 0.05 > 0.01 > h["curvy"], (u, h)
    assert u["junction"] > 0.2 and h["junction"] == 0.0
    assert u["turn"] > 0.05 and h["turn"] < 0.02 and u["turn"] > 3 * h["turn"], (u, h)


def test_left_hand_traffic_keeps_left_of_the_centre_line():
    def side(preset):
        """Mean sign of (heading x offset from the nearest centre-line point): +1 = left."""
        signs = []
        for i in range(3):
            sc = generated(preset, i).scenario
            mf = sc.map_features
            centre = np.concatenate([mf.polyline(m)[:, :2] for m in range(mf.num_features)
                                     if mf.feature_type[m] == MapFeatureType.ROAD_LINE_SOLID_DOUBLE_YELLOW])
            tr = sc.tracks
            moving = tr.valid & (np.linalg.norm(tr.velocity_mps, axis=-1) > 3.0)
            moving &= (tr.object_type == ObjectType.VEHICLE)[:, None]
            pos, hd = tr.position_m[moving][:, :2], tr.heading_rad[moving]
            dist, j = cKDTree(centre).query(pos)
            near = dist < 8.0
            off = pos[near] - centre[j[near]]
            cross = np.cos(hd[near]) * off[:, 1] - np.sin(hd[near]) * off[:, 0]
            signs.append(np.sign(cross))
        return np.concatenate(signs).mean()

    assert side("urban") < -0.8
    assert side("urban_lht") > 0.8


# --------------------------------------------------------------------------------------------
# traffic behaviour
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["urban", "highway"])
def test_vehicles_stay_near_lane_centres(preset):
    far = []
    for i in range(3):
        g = generated(preset, i)
        lanes = g.network.lanes.points_m
        tr = g.scenario.tracks
        veh = np.flatnonzero(tr.object_type == ObjectType.VEHICLE)
        mask = tr.valid[veh]
        pos = tr.position_m[veh][mask][:, :2]
        changing = g.trace.changing_lane[g.vehicle_rows][mask]
        dist, _ = cKDTree(lanes).query(pos)
        # Off a lane change: within the sampling (<= 0.25 m along) and sensor noise.
        steady = dist[~changing]
        assert np.quantile(steady, 0.99) < 0.6, np.quantile(steady, 0.99)
        far.append(dist.max())
        # During a lane change: never farther than half a lane plus noise from some centre.
        if changing.any():
            assert dist[changing].max() < 2.4
    assert max(far) < 2.4


@pytest.mark.parametrize("preset", ["urban", "highway"])
def test_no_collisions_on_a_lane(preset):
    """Bumper-to-bumper gaps between consecutive vehicles on each lane stay positive."""
    worst = np.inf
    for i in range(4):
        trace = generated(preset, i).trace
        act = trace.active
        length = trace.size_m[:, 0]
        for k in range(act.shape[1]):
            rows = np.flatnonzero(act[:, k])
            lane, s = trace.lane[rows, k], trace.s_m[rows, k]
            order = np.lexsort((s, lane))
            rows, lane, s = rows[order], lane[order], s[order]
            same = lane[1:] == lane[:-1]
            gaps = s[1:] - s[:-1] - 0.5 * (length[rows[1:]] + length[rows[:-1]])
            if same.any():
                worst = min(worst, float(gaps[same].min()))
    assert worst > -0.05, worst


def test_vehicles_turn_at_junctions_and_change_lanes():
    """Urban routes use turning connectors; highway vehicles change lanes."""
    turns = 0
    for i in range(3):
        g = generated("urban", i)
        on = g.trace.lane[g.trace.active]
        turns += int(np.isin(g.network.turn[on], [TurnKind.LEFT, TurnKind.RIGHT]).sum())
    assert turns > 0
    starts = sum(int((np.diff(generated("highway", i).trace.changing_lane.astype(int), axis=1) == 1).sum())
                 for i in range(3))
    assert starts > 0


def test_pedestrians_and_cyclists_in_the_city_only():
    kinds_u = np.concatenate([generated("urban", i).scenario.tracks.object_type for i in range(3)])
    kinds_h = np.concatenate([generated("highway", i).scenario.tracks.object_type for i in range(3)])
    assert (kinds_u == ObjectType.PEDESTRIAN).any() and (kinds_u == ObjectType.CYCLIST).any()
    assert set(np.unique(kinds_h)) == {ObjectType.VEHICLE}
    tr = generated("urban", 0).scenario.tracks
    ped = tr.object_type == ObjectType.PEDESTRIAN
    speed = np.linalg.norm(tr.velocity_mps, axis=-1)[ped[:, None] & tr.valid]
    assert speed.max() < 2.5


def test_observation_noise_dropouts_and_sensor_range():
    p = get_preset("highway")
    sc = generated("highway", 1).scenario
    tr = sc.tracks
    ego = tr.position_m[sc.sdc_index, :, :2]
    dist = np.linalg.norm(tr.position_m[:, :, :2] - ego[None], axis=-1)
    assert dist[tr.valid].max() <= p.sensor.sensor_range_m + 1.0
    # Tracks enter and leave the sensor range, some observations drop out.
    partial = tr.valid.any(axis=1) & ~tr.valid.all(axis=1)
    assert partial.sum() >= 3
    gaps = tr.valid[:, :-2] & ~tr.valid[:, 1:-1] & tr.valid[:, 2:]  # a lone missing step
    assert gaps.any()
    # Finite-difference velocities are noisier than the true ones but centred on them.
    g = generated("highway", 1)
    from apekit.data.synthetic.traffic import vehicle_poses

    _, _, v_true = vehicle_poses(g.network, g.trace, g.vehicle_rows)
    n = len(g.vehicle_rows)
    m = tr.valid[:n] & g.trace.active[g.vehicle_rows]
    err = (tr.velocity_mps[:n] - v_true)[m]
    assert 0.3 < err.std() < 3.0 and abs(err.mean()) < 0.3


# --------------------------------------------------------------------------------------------
# reader
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "spec, n, expect",
    [
        ("synthetic:urban", 200, nullcontext()),
        ("synthetic:highway?n=3&seed=2&steps=50", 3, nullcontext()),
        ("synthetic:urban?n=0", 0, nullcontext()),
        ("synthetic:urban?seed=1&index=17&steps=91", 1, nullcontext()),
        ("synthetic:nowhere", 0, pytest.raises(UnknownSourceError, match="synthetic:nowhere")),
        ("synthetic:urban?n=ten", 0,
         pytest.raises(UnknownSourceError, match=r"n must be an integer.*synthetic:urban\?n=ten")),
        ("synthetic:urban?n=-2", 0, pytest.raises(UnknownSourceError, match="n must be >= 0")),
        ("synthetic:urban?colour=red", 0, pytest.raises(UnknownSourceError, match="unknown key")),
        ("synthetic:urban?n", 0, pytest.raises(UnknownSourceError, match="malformed")),
        ("synthetic:urban?steps=1", 0, pytest.raises(UnknownSourceError, match="steps")),
        ("synthetic:urban?steps=8&current=8", 0, pytest.raises(UnknownSourceError, match="current")),
    ],
)
def test_reader_spec_parsing(spec, n, expect):
    assert SyntheticSource.can_read(spec)
    with expect:
        items = SyntheticSource.list_items(spec)
        assert len(items) == n
        assert all(parse_spec(it).index is not None for it in items)
        if items:
            assert items == sorted(items, key=lambda s: parse_spec(s).index)


def test_reader_items_read_the_named_scenario():
    assert not SyntheticSource.can_read("/data/waymo")
    items = SyntheticSource.list_items("synthetic:highway?n=3&seed=0&steps=91")
    assert items[2] == "synthetic:highway?seed=0&index=2&steps=91"
    (sc,) = list(SyntheticSource.read_item(items[2]))
    assert scenario_digest(sc) == scenario_digest(generated("highway", 2).scenario)
    (short,) = list(SyntheticSource.read_item("synthetic:urban?index=1&steps=30&current=4"))
    assert short.num_steps == 30 and short.current_index == 4
    assert short.source == "synthetic:urban?seed=0&index=1&steps=30&current=4"
    two = list(SyntheticSource.read_item("synthetic:highway?n=2&steps=20"))
    assert [s.scenario_id for s in two] == ["highway-000000", "highway-000001"]


def test_reader_is_registered():
    from apekit.data.sources import iter_scenarios, resolve_source

    assert resolve_source("synthetic:urban?n=2") is SyntheticSource
    ids = [s.scenario_id for s in iter_scenarios("synthetic:urban?n=2&steps=20")]
    assert ids == ["urban-000000", "urban-000001"]
    with pytest.raises(UnknownSourceError, match="synthetic:city"):
        list(iter_scenarios("synthetic:city"))


# --------------------------------------------------------------------------------------------
# roads
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["urban", "highway"])
def test_lane_graph_is_connected_and_neighbours_are_a_lane_apart(preset):
    net = generated(preset, 0).network
    lanes = net.lanes
    ends = lanes.points_m[lanes.offsets[1:] - 1]
    starts = lanes.points_m[lanes.offsets[:-1]]
    rows, cols = np.nonzero(net.successors >= 0)
    succ = net.successors[rows, cols]
    assert rows.size > 0
    np.testing.assert_allclose(ends[rows], starts[succ], atol=1e-6)  # successors continue
    # A lane change maps a position to the same cross-section one lane width away.
    src = np.flatnonzero(net.left_neighbor >= 0)
    tgt = net.left_neighbor[src]
    s = np.random.default_rng(0).uniform(0.0, 1.0, src.size) * lanes.length_m[src]
    s_to = lanes.transfer(s, src, tgt)
    a, h = lanes.locate(src, s)
    b = lanes.locate(tgt, s_to, heading=False)
    offset = b - a
    np.testing.assert_allclose(np.linalg.norm(offset, axis=1), net.lane_width_m[src], atol=0.05)
    left = np.cos(h) * offset[:, 1] - np.sin(h) * offset[:, 0]
    assert np.all(left > 0)  # the left neighbour is on the left
    np.testing.assert_allclose(lanes.transfer(s_to, tgt, src), s, atol=1e-6)


def test_signals_never_give_two_groups_green_at_once():
    plan = generated("urban", 0).network.signals
    times = np.arange(0.0, 200.0, 0.5)
    st = plan.states(times)  # [C, T]
    for j in np.unique(plan.junction):
        g0 = (st[(plan.junction == j) & (plan.group == 0)] == SignalState.GO).any(axis=0)
        g1 = (st[(plan.junction == j) & (plan.group == 1)] == SignalState.GO).any(axis=0)
        assert not (g0 & g1).any()
        assert g0.any() and g1.any()
    # Each controlled lane cycles green -> yellow -> red.
    change = st[:, 1:] != st[:, :-1]
    pairs = {(int(a), int(b)) for a, b in zip(st[:, :-1][change], st[:, 1:][change])}
    assert pairs == {(SignalState.GO, SignalState.CAUTION), (SignalState.CAUTION, SignalState.STOP),
                     (SignalState.STOP, SignalState.GO)}
