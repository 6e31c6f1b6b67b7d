"""ScenarioNet reader and the allow-listed unpickler.

Expected values below were read from the raw shared pickles with plain ``pickle`` in a separate
scratch script, not through apekit.
"""

from __future__ import annotations

import copy
import os
import pickle
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from apekit.data.readers.scenarionet import (
    MAPPING_FILE,
    SUMMARY_FILE,
    ScenarioNetSource,
    load_scenarionet_scenario,
)
from apekit.data.safe_pickle import load_pickle_safely, loads_pickle_safely
from apekit.data.schema import MapFeatureType, ObjectType
from apekit.errors import (
    CorruptFileError,
    EmptyTrackError,
    InvalidValueError,
    MissingFieldError,
    UnknownMapFeatureError,
    UnsafePickleError,
)

WAYMO = "scenarionet/waymo/sd_waymo_v1.2_eb4b91b10ca94ff2.pkl"
BOSTON_0103 = "scenarionet/nuscenes-boston/sd_nuscenes_v1.0-mini_scene-0103.pkl"

_LINES_NU = (
    "LANE_SURFACE_STREET",
    "ROAD_LINE_BROKEN_SINGLE_WHITE",
    "ROAD_LINE_SOLID_SINGLE_WHITE",
    "ROAD_LINE_SOLID_SINGLE_YELLOW",
)

# file → (scenario id, dataset, tracks, steps, sdc row, (track id, step, xyz), map counts, map points)
EXPECTED = {
    BOSTON_0103: ("scene-0103", "nuscenes", 122, 196, 33,
                  ("dc762bf1bc694d3e8141bf592f9b1456", 5, (660.0, 1613.648, -0.172)),
                  dict(zip(_LINES_NU, (358, 106, 6, 43))), 13620),
    "scenarionet/nuscenes-boston/sd_nuscenes_v1.0-mini_scene-0553.pkl": (
        "scene-0553", "nuscenes", 57, 201, 12,
        ("7c6e078abfa74db5a5439711383a8f5b", 35, (1246.427, 1017.517, -0.131)),
        dict(zip(_LINES_NU, (421, 113, 17, 26))), 17063),
    "scenarionet/nuscenes-boston/sd_nuscenes_v1.0-mini_scene-0655.pkl": (
        "scene-0655", "nuscenes", 141, 201, 38,
        ("f6313eb572c348aebd87eec264a8c3b0", 25, (1811.335, 847.294, 0.839)),
        dict(zip(_LINES_NU, (320, 74, 15, 51))), 11891),
    "scenarionet/nuscenes-boston/sd_nuscenes_v1.0-mini_scene-0757.pkl": (
        "scene-0757", "nuscenes", 30, 201, 9,
        ("fa6a5ac33235480f835203a30a9c2455", 0, (348.147, 646.209, 1.444)),
        dict(zip(_LINES_NU, (151, 18, 1, 22))), 4846),
    "scenarionet/nuscenes-singapore/sd_nuscenes_v1.0-mini_scene-0061.pkl": (
        "scene-0061", "nuscenes", 226, 191, 62,
        ("d3d09f96441941fa801bf0d546a10efd", 80, (352.538, 1128.041, 0.982)),
        dict(zip(_LINES_NU, (460, 72, 29, 25))), 17030),
    "scenarionet/nuscenes-singapore/sd_nuscenes_v1.0-mini_scene-0796.pkl": (
        "scene-0796", "nuscenes", 52, 196, 13,
        ("3c988d7c752a49b385f2eea8322652d1", 50, (1811.829, 2571.673, 0.345)),
        dict(zip(_LINES_NU, (276, 64, 98, 7))), 18659),
    "scenarionet/nuscenes-singapore/sd_nuscenes_v1.0-mini_scene-0916.pkl": (
        "scene-0916", "nuscenes", 95, 201, 31,
        ("6f6934f00f014284856716428eefd90e", 0, (723.074, 1814.214, 1.19)),
        dict(zip(_LINES_NU, (201, 9, 94, 26))), 15512),
    WAYMO: ("eb4b91b10ca94ff2", "waymo", 45, 199, 44,
            ("2", 0, (8311.8447265625, 8885.0302734375, -23.593795776367188)),
            {"LANE_SURFACE_STREET": 83, "ROAD_EDGE_BOUNDARY": 30, "ROAD_LINE_SOLID_SINGLE_WHITE": 25,
             "LANE_FREEWAY": 24, "ROAD_LINE_BROKEN_SINGLE_WHITE": 20, "DRIVEWAY": 9,
             "ROAD_LINE_SOLID_SINGLE_YELLOW": 5, "CROSSWALK": 5, "ROAD_EDGE_MEDIAN": 3,
             "ROAD_LINE_PASSING_DOUBLE_YELLOW": 2, "ROAD_LINE_SOLID_DOUBLE_YELLOW": 1,
             "SPEED_BUMP": 1, "STOP_SIGN": 1}, 27613),
}


def _write(path: Path, obj, protocol: int = pickle.DEFAULT_PROTOCOL) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


@pytest.fixture(scope="module")
def waymo_raw(shared_data):
    return load_pickle_safely(shared_data / WAYMO)


@pytest.fixture
def waymo_copy(waymo_raw):
    return copy.deepcopy(waymo_raw)


# ----------------------------------------------------------------------------- real files


def test_expected_table_covers_every_shared_file(shared_data):
    found = {str(p.relative_to(shared_data)) for p in (shared_data / "scenarionet").glob("*/*.pkl")}
    assert found == set(EXPECTED)


@pytest.mark.parametrize("rel", sorted(EXPECTED))
def test_reads_shared_file(shared_data, rel):
    sid, dataset, n_tracks, n_steps, sdc, (tid, step, xyz), counts, n_points = EXPECTED[rel]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy.core deprecation warning either
        sc = load_scenarionet_scenario(shared_data / rel)
    assert sc.scenario_id == sid
    assert sc.dataset_name == dataset
    assert sc.source == str(shared_data / rel)
    assert sc.tracks.num_tracks == n_tracks
    assert sc.num_steps == n_steps
    assert sc.sdc_index == sdc
    assert sc.tracks.track_id[sdc] == ("51" if dataset == "waymo" else "ego")
    row = sc.tracks.index_of(tid)
    assert sc.tracks.valid[row, step]
    np.testing.assert_allclose(sc.tracks.position_m[row, step], xyz, rtol=0, atol=1e-9)
    assert sc.map_features.counts_by_type() == counts
    assert sc.map_features.points_m.shape == (n_points, 3)
    assert sc.map_features.offsets[-1] == n_points
    assert sc.current_index == 0
    assert sc.tracks_to_predict.shape == (0,)
    assert sc.timestamps_s[0] == 0.0
    assert np.all(np.diff(sc.timestamps_s) > 0)
    np.testing.assert_array_equal(sc.map_center_m, np.zeros(3))
    # every track has a valid step, and invalid steps are zeroed
    assert sc.tracks.valid.any(axis=1).all()
    assert not sc.tracks.position_m[~sc.tracks.valid].any()
    assert not sc.tracks.velocity_mps[~sc.tracks.valid].any()


def test_nuscenes_details(shared_data):
    sc = load_scenarionet_scenario(shared_data / BOSTON_0103)
    tr = sc.tracks
    # 61 vehicles, 46 pedestrians, 7 cyclists, 8 traffic cones (→ OTHER)
    codes, counts = np.unique(tr.object_type, return_counts=True)
    assert dict(zip(codes.tolist(), counts.tolist())) == {
        ObjectType.VEHICLE: 61, ObjectType.PEDESTRIAN: 46, ObjectType.CYCLIST: 7, ObjectType.OTHER: 8
    }
    row = tr.index_of("dc762bf1bc694d3e8141bf592f9b1456")
    assert tr.size_m[row, 5, 0] == pytest.approx(5.03)
    assert tr.heading_rad[row, 5] == pytest.approx(-1.9767424575286425)
    ego = tr.index_of("ego")
    assert tr.valid[ego].sum() == 196
    np.testing.assert_allclose(tr.position_m[ego, 0], (600.2021418537386, 1647.4452401729745, 0.0))
    np.testing.assert_allclose(sc.timestamps_s[[0, 1, -1]], (0.0, 0.1, 19.5))
    assert sc.dynamic_map_states.state.shape == (0, 196)
    assert tr.category is not None and (tr.category == -1).all()


def test_list_polylines_are_read(shared_data):
    raw = load_pickle_safely(shared_data / BOSTON_0103)
    line_id, lane_id = "01b16519-6765-407b-983c-588475dfa4fe", "086f2165-d55e-420b-848f-6dada7302c97"
    assert isinstance(raw["map_features"][line_id]["polyline"], list)  # the case under test
    assert isinstance(raw["map_features"][lane_id]["polyline"], list)
    mf = load_scenarionet_scenario(shared_data / BOSTON_0103).map_features
    line = mf.polyline(mf.feature_id.index(line_id))
    assert line.shape == (2, 3)
    np.testing.assert_allclose(line[0], (372.7099801505215, 1835.3884325049155, 0.0))
    assert mf.feature_type[mf.feature_id.index(line_id)] == MapFeatureType.ROAD_LINE_BROKEN_SINGLE_WHITE
    # a nuScenes lane has both a 5-point centre line and a 6-point polygon: the centre line wins
    lane = mf.polyline(mf.feature_id.index(lane_id))
    assert lane.shape == (5, 3)
    np.testing.assert_allclose(lane[0], (809.3712295015802, 1856.0594070122713, -0.5086557153001658))


def test_waymo_details(shared_data, waymo_raw):
    assert waymo_raw["metadata"]["tracks_to_predict"] == {}
    sc = load_scenarionet_scenario(shared_data / WAYMO)
    assert sc.tracks_to_predict.size == 0
    assert (sc.tracks.object_type == ObjectType.VEHICLE).all()
    # Waymo sizes are [T] (not [T, 1]); the SDC is 5.286 m long
    assert sc.tracks.size_m[44, 0, 0] == pytest.approx(5.286, abs=1e-5)
    np.testing.assert_allclose(sc.tracks.velocity_mps[44, 100], (-0.003987934906035662, -0.00589020736515522))
    np.testing.assert_allclose(sc.timestamps_s[[0, 1]], (0.0, 0.10001802), atol=1e-7)
    # track "3" has 165 invalid steps, step 34 the first; the raw file has a non-zero z there
    row = sc.tracks.index_of("3")
    assert (~sc.tracks.valid[row]).sum() == 165
    assert not sc.tracks.valid[row, 34] and not sc.tracks.position_m[row, 34].any()
    assert waymo_raw["tracks"]["3"]["state"]["position"][34, 2] != 0
    mf = sc.map_features
    stop = mf.polyline(mf.feature_id.index("331"))
    np.testing.assert_allclose(stop, [[8302.571, 9001.979, -23.31889]], atol=1e-3)
    crosswalk = mf.polyline(mf.feature_id.index("325"))  # a 4-corner polygon, closed
    assert crosswalk.shape == (5, 3)
    np.testing.assert_array_equal(crosswalk[0], crosswalk[-1])
    np.testing.assert_allclose(crosswalk[1], (8345.34375, 8861.12109375, -24.205251693725586))
    dms = sc.dynamic_map_states
    assert dms.state.shape == (14, 199) and len(dms.lane_id) == 14
    go_stop = dms.state[dms.lane_id.index("184")]
    assert np.bincount(go_stop, minlength=9).tolist() == [0, 0, 0, 0, 69, 0, 130, 0, 0]
    arrow = dms.state[dms.lane_id.index("204")]
    assert np.bincount(arrow, minlength=9).tolist() == [139, 60, 0, 0, 0, 0, 0, 0, 0]
    assert (dms.state[dms.lane_id.index("191")] == 0).all()  # None and LANE_STATE_UNKNOWN
    np.testing.assert_allclose(dms.stop_point_m[0], (8314.825, 8861.31, -24.095253), atol=1e-3)


def test_safe_load_matches_plain_pickle(shared_data):
    path = shared_data / WAYMO
    ours = load_pickle_safely(path)
    with open(path, "rb") as fh:
        plain = pickle.load(fh)  # trusted shared test file
    assert ours.keys() == plain.keys()
    for tid in plain["tracks"]:
        np.testing.assert_array_equal(
            ours["tracks"][tid]["state"]["position"], plain["tracks"][tid]["state"]["position"]
        )
    summary = ours["metadata"]["number_summary"]["num_moving_objects_each_type"]
    assert isinstance(summary, defaultdict) and summary.default_factory is int and summary["VEHICLE"] == 40


# ----------------------------------------------------------------------------- variations


def test_optional_and_alternative_fields(tmp_path, waymo_copy):
    raw = waymo_copy
    md = raw["metadata"]
    md["tracks_to_predict"] = {
        "17": {"track_index": 17, "track_id": "17", "difficulty": 0, "object_type": "VEHICLE"},
        "11": {"track_index": 11, "track_id": "11", "difficulty": 1, "object_type": "VEHICLE"},
    }
    md["current_time_index"] = 10
    md["map_center"] = np.array([10.0, -5.0])
    del md["ts"]
    md["sample_rate"] = 0.5
    md["dataset"] = "WAYMO"
    raw["tracks"]["0"]["state"]["position"] = raw["tracks"]["0"]["state"]["position"][:, :2]
    raw["tracks"]["0"]["state"]["length"] = raw["tracks"]["0"]["state"]["length"][:, None]
    del raw["tracks"]["1"]["state"]["height"]
    raw["map_features"]["lone"] = {"type": "SPEED_BUMP", "polygon": [[0, 0], [1, 0], [1, 1]]}
    raw["map_features"]["empty"] = {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": np.zeros((0, 3))}
    raw["dynamic_map_states"]["184"]["state"]["object_state"] = np.full(199, 5)
    raw["dynamic_map_states"]["185"]["state"]["object_state"] = ["TRAFFIC_LIGHT_GREEN"] * 199
    sc = load_scenarionet_scenario(_write(tmp_path / "v.pkl", raw, protocol=2))
    assert sc.tracks_to_predict.tolist() == [17, 11]
    assert sc.current_index == 10
    np.testing.assert_array_equal(sc.map_center_m, (10.0, -5.0, 0.0))
    np.testing.assert_allclose(sc.timestamps_s[[0, 1, -1]], (0.0, 0.5, 99.0))
    assert sc.dataset_name == "waymo"
    assert not sc.tracks.position_m[0, :, 2].any() and sc.tracks.position_m[0, :, :2].any()
    length0 = float(waymo_copy["tracks"]["0"]["state"]["length"][0, 0])
    assert sc.tracks.size_m[0, 0, 0] == pytest.approx(length0)
    assert not sc.tracks.size_m[1, :, 2].any() and sc.tracks.size_m[1, :, 0].any()
    mf = sc.map_features
    assert "empty" not in mf.feature_id  # point-less features are left out
    np.testing.assert_array_equal(
        mf.polyline(mf.feature_id.index("lone")), [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0]]
    )
    assert (sc.dynamic_map_states.state[0] == 5).all() and (sc.dynamic_map_states.state[1] == 6).all()


# ----------------------------------------------------------------------------- bad input


def _assert_names(err: Exception, *parts: str) -> None:
    msg = str(err)
    for part in parts:
        assert part in msg, f"{part!r} not in {msg!r}"


def test_truncated_pickle(tmp_path, shared_data):
    data = (shared_data / WAYMO).read_bytes()
    bad = tmp_path / "truncated.pkl"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptFileError) as exc:
        load_scenarionet_scenario(bad)
    _assert_names(exc.value, str(bad))
    assert exc.value.file == str(bad)


def test_missing_file_and_garbage(tmp_path):
    with pytest.raises(CorruptFileError) as exc:
        load_scenarionet_scenario(tmp_path / "nope.pkl")
    _assert_names(exc.value, "nope.pkl")
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"this is not a pickle at all")
    with pytest.raises(CorruptFileError) as exc:
        load_scenarionet_scenario(garbage)
    _assert_names(exc.value, str(garbage))


class _RunsShell:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _CallsEval:
    def __reduce__(self):
        return (eval, ("1 + 1",))


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_forbidden_global_is_refused_and_not_executed(tmp_path, protocol):
    marker = tmp_path / "executed"
    bad = _write(tmp_path / "evil.pkl", {"id": "x", "tracks": _RunsShell(marker)}, protocol=protocol)
    with pytest.raises(UnsafePickleError) as exc:
        load_scenarionet_scenario(bad)
    _assert_names(exc.value, str(bad), f"{os.system.__module__}.system")
    assert not marker.exists()
    with pytest.raises(UnsafePickleError) as exc:
        loads_pickle_safely(pickle.dumps(_CallsEval(), protocol=protocol), source="mem")
    _assert_names(exc.value, ("__builtin__" if protocol < 3 else "builtins") + ".eval", "mem")


def test_forbidden_global_in_summary(tmp_path):
    marker = tmp_path / "executed"
    _write(tmp_path / SUMMARY_FILE, {"a.pkl": _RunsShell(marker)})
    with pytest.raises(UnsafePickleError) as exc:
        ScenarioNetSource.list_items(str(tmp_path))
    _assert_names(exc.value, SUMMARY_FILE)
    assert not marker.exists()


def _bad(tmp_path, raw, name="bad.pkl"):
    path = _write(tmp_path / name, raw)
    return path, str(path)


def test_missing_tracks(tmp_path, waymo_copy):
    del waymo_copy["tracks"]
    path, name = _bad(tmp_path, waymo_copy)
    with pytest.raises(MissingFieldError) as exc:
        load_scenarionet_scenario(path)
    _assert_names(exc.value, name, "eb4b91b10ca94ff2", "field tracks")
    assert exc.value.field == "tracks"


def test_missing_metadata(tmp_path, waymo_copy):
    del waymo_copy["metadata"]
    path, name = _bad(tmp_path, waymo_copy)
    with pytest.raises(MissingFieldError) as exc:
        load_scenarionet_scenario(path)
    _assert_names(exc.value, name, "eb4b91b10ca94ff2", "field metadata")


def test_missing_track_position(tmp_path, waymo_copy):
    del waymo_copy["tracks"]["2"]["state"]["position"]
    path, name = _bad(tmp_path, waymo_copy)
    with pytest.raises(MissingFieldError) as exc:
        load_scenarionet_scenario(path)
    _assert_names(exc.value, name, "eb4b91b10ca94ff2", "tracks.2.state.position")
    assert exc.value.field == "tracks.2.state.position"


def test_missing_track_state(tmp_path, waymo_copy):
    del waymo_copy["tracks"]["7"]["state"]
    path, name = _bad(tmp_path, waymo_copy)
    with pytest.raises(MissingFieldError) as exc:
        load_scenarionet_scenario(path)
    _assert_names(exc.value, name, "tracks.7.state")


def test_nan_in_valid_position(tmp_path, waymo_copy):
    st = waymo_copy["tracks"]["2"]["state"]
    assert st["valid"][0]
    st["position"][0, 0] = np.nan
    path, name = _bad(tmp_path, waymo_copy)
    with pytest.raises(InvalidValueError) as exc:
        load_scenarionet_scenario(path)
    _assert_names(exc.value, name, "eb4b91b10ca94ff2", "tracks.2.position")


def test_nan_at_invalid_step_is_ignored(tmp_path, waymo_copy):
    st = waymo_copy["tracks"]["3"]["state"]
    st["position"][34] = np.nan  # step 34 of track 3 is invalid
    sc = load_scenarionet_scenario(_bad(tmp_path, waymo_copy)[0])
    assert not sc.tracks.position_m[sc.tracks.index_of("3"), 34].any()


def test_track_without_valid_step(tmp_path, waymo_copy):
    waymo_copy["tracks"]["5"]["state"]["valid"][:] = False
    path, name = _bad(tmp_path, waymo_copy)
    with pytest.raises(EmptyTrackError) as exc:
        load_scenarionet_scenario(path)
    _assert_names(exc.value, name, "eb4b91b10ca94ff2", "tracks.5.valid")


def test_unknown_map_feature_type(tmp_path, waymo_copy):
    waymo_copy["map_features"]["325"]["type"] = "HOVERBOARD_LANE"
    path, name = _bad(tmp_path, waymo_copy)
    with pytest.raises(UnknownMapFeatureError) as exc:
        load_scenarionet_scenario(path)
    _assert_names(exc.value, name, "eb4b91b10ca94ff2", "map_features.325.type", "HOVERBOARD_LANE")


def _set(*keys_and_value):
    """An edit that sets ``raw[k1][k2]...[kn] = value``."""
    *keys, value = keys_and_value

    def edit(raw):
        target = raw
        for key in keys[:-1]:
            target = target[key]
        target[keys[-1]] = value

    return edit


@pytest.mark.parametrize(
    "edit, field",
    [
        (_set("tracks", "2", "state", "position", np.zeros((199, 4))), "tracks.2.state.position"),
        (_set("tracks", "2", "state", "heading", np.zeros(198)), "tracks.2.state.heading"),
        (_set("map_features", "1", "polyline", np.zeros((3, 5))), "map_features.1.polyline"),
        (_set("metadata", "ts", np.zeros(5)), "metadata.ts"),
        (_set("metadata", "sdc_id", "nobody"), "metadata.sdc_id"),
        (_set("metadata", "tracks_to_predict", {"999": {}}), "metadata.tracks_to_predict.999"),
        (_set("dynamic_map_states", "184", "state", "object_state", ["BLUE"] * 199),
         "dynamic_map_states.184.state.object_state"),
        (_set("metadata", "current_time_index", 500), "current_index"),
    ],
)
def test_wrong_values(tmp_path, waymo_copy, edit, field):
    edit(waymo_copy)
    path, name = _bad(tmp_path, waymo_copy)
    with pytest.raises(InvalidValueError) as exc:
        load_scenarionet_scenario(path)
    _assert_names(exc.value, name, "eb4b91b10ca94ff2", field)


def test_not_a_scenario_dict(tmp_path):
    path, name = _bad(tmp_path, [1, 2, 3])
    with pytest.raises(InvalidValueError) as exc:
        load_scenarionet_scenario(path)
    _assert_names(exc.value, name)


# ----------------------------------------------------------------------------- safe_pickle


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_safe_loads_round_trips_scenarionet_values(protocol):
    counts = defaultdict(int, {"VEHICLE": 3})
    obj = {
        "a": np.arange(12, dtype=np.float32).reshape(3, 4),
        "b": np.array([True, False]),
        "o": np.array(["LANE_STATE_GO", None], dtype=object),
        "s": np.float64(2.5),
        "n": counts,
        "set": {"x", "y"},
        "t": (1, 2.0, "z", None, b"\xff\x00"),
    }
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = loads_pickle_safely(pickle.dumps(obj, protocol=protocol))
    np.testing.assert_array_equal(out["a"], obj["a"])
    assert out["a"].dtype == np.float32
    np.testing.assert_array_equal(out["b"], obj["b"])
    assert out["o"].tolist() == ["LANE_STATE_GO", None]
    assert out["s"] == 2.5 and isinstance(out["s"], np.float64)
    assert out["n"] == counts and out["n"].default_factory is int
    assert out["set"] == {"x", "y"} and out["t"] == obj["t"]


def test_numpy1_and_numpy2_module_paths_both_load():
    data = pickle.dumps(np.arange(3.0), protocol=2)
    new, old = b"numpy._core.multiarray\n_reconstruct", b"numpy.core.multiarray\n_reconstruct"
    if new not in data:  # pickled under numpy 1: build the numpy 2 variant instead
        new, old = old, new
    for variant in (data, data.replace(new, old)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            np.testing.assert_array_equal(loads_pickle_safely(variant), [0.0, 1.0, 2.0])


# ----------------------------------------------------------------------------- directories


def test_directory_without_summary(tmp_path, shared_data):
    for rel, dest in ((WAYMO, "b.pkl"), (BOSTON_0103, "sub/a.pkl")):
        _write(tmp_path / dest, load_pickle_safely(shared_data / rel))
    (tmp_path / "notes.txt").write_text("not a scenario")
    assert ScenarioNetSource.can_read(str(tmp_path))
    items = ScenarioNetSource.list_items(str(tmp_path))
    assert items == [str(tmp_path / "b.pkl"), str(tmp_path / "sub" / "a.pkl")]
    ids = [s.scenario_id for item in items for s in ScenarioNetSource.read_item(item)]
    assert ids == ["eb4b91b10ca94ff2", "scene-0103"]


def test_directory_with_summary(tmp_path, shared_data):
    root = tmp_path / "dataset"
    waymo_name, nu_name = Path(WAYMO).name, Path(BOSTON_0103).name
    _write(root / "part_1" / waymo_name, load_pickle_safely(shared_data / WAYMO))
    _write(root / "part_0" / nu_name, load_pickle_safely(shared_data / BOSTON_0103))
    _write(root / "stray.pkl", load_pickle_safely(shared_data / WAYMO))  # not in the summary: not listed
    # summary order (Waymo first) is kept; summary values are ScenarioNet metadata dicts
    _write(root / SUMMARY_FILE, {waymo_name: {"id": "eb4b91b10ca94ff2"}, nu_name: {"id": "scene-0103"}})
    _write(root / MAPPING_FILE, {waymo_name: "part_1", nu_name: "part_0"})
    assert ScenarioNetSource.can_read(str(root))
    items = ScenarioNetSource.list_items(str(root))
    assert items == [str(root / "part_1" / waymo_name), str(root / "part_0" / nu_name)]
    assert ScenarioNetSource.list_items(str(root / SUMMARY_FILE)) == items
    assert [next(ScenarioNetSource.read_item(i)).tracks.num_tracks for i in items] == [45, 122]
    # without a mapping file the scenarios are expected next to the summary
    (root / MAPPING_FILE).unlink()
    assert ScenarioNetSource.list_items(str(root)) == [str(root / waymo_name), str(root / nu_name)]


def test_can_read(tmp_path, shared_data):
    assert ScenarioNetSource.can_read(str(shared_data / WAYMO))
    assert ScenarioNetSource.can_read(str(shared_data / "scenarionet"))  # one level down
    assert ScenarioNetSource.can_read(str(shared_data / "scenarionet" / "nuscenes-boston"))
    assert not ScenarioNetSource.can_read(str(tmp_path))
    (tmp_path / "x.txt").write_text("")
    assert not ScenarioNetSource.can_read(str(tmp_path))
    assert not ScenarioNetSource.can_read(str(tmp_path / "missing.pkl"))
    assert not ScenarioNetSource.can_read(str(shared_data / "womd" / "motion_data_one_scenario.tfrecord"))
    assert not ScenarioNetSource.can_read(str(shared_data / "av2"))
    assert ScenarioNetSource.list_items(str(shared_data / WAYMO)) == [str(shared_data / WAYMO)]
    assert len(ScenarioNetSource.list_items(str(shared_data / "scenarionet"))) == 8


def test_registered_under_its_name():
    from apekit.data import sources

    assert ScenarioNetSource.name == "scenarionet"
    assert sources._SOURCES["scenarionet"] is ScenarioNetSource


def test_registry_resolves_scenarionet_directories(shared_data):
    import apekit.data.readers.av2  # noqa: F401 - register every reader: resolution must still pick scenarionet
    import apekit.data.readers.synthetic  # noqa: F401
    import apekit.data.readers.womd  # noqa: F401
    from apekit.data.sources import get_source, iter_scenarios, resolve_source

    assert get_source("scenarionet") is ScenarioNetSource
    assert resolve_source(str(shared_data / "scenarionet" / "nuscenes-singapore")) is ScenarioNetSource
    assert resolve_source(str(shared_data / WAYMO)) is ScenarioNetSource
    ids = [s.scenario_id for s in iter_scenarios(str(shared_data / "scenarionet" / "nuscenes-singapore"))]
    assert ids == ["scene-0061", "scene-0796", "scene-0916"]
