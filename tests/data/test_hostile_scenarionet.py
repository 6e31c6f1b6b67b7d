"""Hostile ScenarioNet scenario dicts: every failure is a typed DataError naming file, record and
field, before anything is allocated from a number in the file. Regression tests for issue 9,
root causes 2-4 (reader side); each reproducer is generated here."""

from __future__ import annotations

import pickle
import time
from pathlib import Path

import numpy as np
import pytest

from apekit.data import bounds
from apekit.data.readers.scenarionet import ScenarioNetSource, load_scenarionet_scenario, scenario_from_dict
from apekit.data.readers.scenarionet import convert
from apekit.data.readers.scenarionet.reader import MAPPING_FILE, SUMMARY_FILE
from apekit.data.sources import iter_scenarios
from apekit.errors import DataError, InvalidValueError, LimitExceededError

T = 30


def scenario_dict(num_steps: int = T) -> dict:
    """A small valid ScenarioNet scenario: two vehicles, one lane, one signal, 10 Hz."""
    t = np.arange(num_steps)

    def track(y: float) -> dict:
        pos = np.stack([2.0 * t * 0.1, np.full(num_steps, y), np.zeros(num_steps)], axis=1)
        return {"type": "VEHICLE", "state": {
            "position": pos, "heading": np.zeros(num_steps), "velocity": np.tile([2.0, 0.0], (num_steps, 1)),
            "valid": np.ones(num_steps, bool), "length": np.full((num_steps, 1), 4.5),
            "width": np.full((num_steps, 1), 2.0), "height": np.full((num_steps, 1), 1.5)}}

    return {
        "id": "hostile", "length": num_steps,
        "metadata": {"scenario_id": "hostile", "dataset": "test", "ts": t * 0.1, "sdc_id": "a",
                     "current_time_index": 5},
        "tracks": {"a": track(0.0), "b": track(3.5)},
        "map_features": {"lane": {"type": "LANE_SURFACE_STREET", "polyline": np.array([[0.0, -1, 0], [50, -1, 0]])}},
        "dynamic_map_states": {"lane": {"lane": "lane", "stop_point": [10.0, -1.0, 0.0],
                                        "state": {"object_state": ["LANE_STATE_GO"] * num_steps}}},
    }


def _write(tmp_path: Path, raw, name: str = "sd_hostile.pkl") -> Path:
    path = tmp_path / name
    path.write_bytes(pickle.dumps(raw, protocol=4))
    return path


def _refused(tmp_path, raw, field: str, error=InvalidValueError, words=()) -> DataError:
    path = _write(tmp_path, raw)
    t0 = time.perf_counter()
    with pytest.raises(error) as exc:
        load_scenarionet_scenario(path)
    assert time.perf_counter() - t0 < 5, "refusal took too long"
    err = exc.value
    assert err.file == str(path), err
    assert err.record == "hostile", err
    assert err.field is not None and field in err.field, err
    for w in words:
        assert w in str(err), f"{w!r} not in {err}"
    return err


def _set(raw, *keys_and_value):
    *keys, value = keys_and_value
    target = raw
    for k in keys[:-1]:
        target = target[k]
    target[keys[-1]] = value
    return raw


def test_the_generated_scenario_is_valid(tmp_path):
    sc = load_scenarionet_scenario(_write(tmp_path, scenario_dict()))
    assert sc.tracks.num_tracks == 2 and sc.num_steps == T and sc.current_index == 5


# ----------------------------------------------------------------------------- integers (OverflowError)


@pytest.mark.parametrize(
    "keys, value, field",
    [
        (("metadata", "current_time_index"), float("inf"), "metadata.current_time_index"),
        (("metadata", "current_time_index"), float("nan"), "metadata.current_time_index"),
        (("metadata", "current_time_index"), 2.5, "metadata.current_time_index"),
        (("metadata", "current_time_index"), np.array([1, 2]), "metadata.current_time_index"),
        (("length",), float("inf"), "length"),
        (("length",), 1e30, "length"),
        (("length",), -1, "length"),
        (("length",), "thirty", "length"),
        (("length",), [T], "length"),
    ],
)
def test_non_integer_counts_are_typed(tmp_path, keys, value, field):
    _refused(tmp_path, _set(scenario_dict(), *keys, value), field)


def test_a_huge_length_allocates_nothing(tmp_path):
    raw = scenario_dict()
    raw["tracks"] = {}
    raw["dynamic_map_states"] = {}
    raw["metadata"].pop("ts")
    raw["metadata"].pop("sdc_id")
    raw["length"] = 10**15  # arange(length) would need 8 PB
    _refused(tmp_path, raw, "length", LimitExceededError)
    raw["length"] = 10**8  # 800 MB from a file of a few hundred bytes
    _refused(tmp_path, raw, "length", LimitExceededError)
    raw["length"] = 1000
    assert load_scenarionet_scenario(_write(tmp_path, raw)).num_steps == 1000


# ----------------------------------------------------------------------------- time


@pytest.mark.parametrize(
    "value, field, error",
    [
        (np.arange(T)[::-1] * 0.1, "timestamps_s", InvalidValueError),  # reversed
        (np.arange(T) * 100.0, "timestamps_s", LimitExceededError),  # x1000 (ms) → 2900 s
        (np.where(np.arange(T) == 3, np.nan, np.arange(T) * 0.1), "metadata.ts", InvalidValueError),
        (np.zeros(T), "timestamps_s", InvalidValueError),  # not increasing
        (np.full(T, 1e300) * np.arange(T), "timestamps_s", InvalidValueError),
    ],
)
def test_bad_timestamps(tmp_path, value, field, error):
    _refused(tmp_path, _set(scenario_dict(), "metadata", "ts", value), field, error)


@pytest.mark.parametrize("rate", [float("nan"), float("inf"), 1e20, 0.0, -0.1, 1e-9, [0.1, 0.2], "fast"])
def test_bad_sample_rate(tmp_path, rate):
    raw = scenario_dict()
    del raw["metadata"]["ts"]
    raw["metadata"]["sample_rate"] = rate
    _refused(tmp_path, raw, "metadata.sample_rate")


# ----------------------------------------------------------------------------- finite in f64, inf in f32


@pytest.mark.parametrize(
    "keys, value, field",
    [
        (("tracks", "b", "state", "position", (4, 0)), 1e39, "tracks.b.position_m"),
        (("tracks", "b", "state", "position", (4, 1)), 1e20, "tracks.b.position_m"),
        (("tracks", "b", "state", "position", (4, 2)), -2e5, "tracks.b.position_m"),
        (("tracks", "b", "state", "velocity", (4, 0)), 1e39, "tracks.b.velocity_mps"),
        (("tracks", "b", "state", "velocity", (4, 1)), 600.0, "tracks.b.velocity_mps"),
        (("tracks", "b", "state", "heading", 4), 1e39, "tracks.b.heading_rad"),
        (("tracks", "b", "state", "length", (4, 0)), 1e39, "tracks.b.size_m"),
        (("tracks", "b", "state", "width", (4, 0)), -1.0, "tracks.b.size_m"),
        (("tracks", "b", "state", "height", (4, 0)), np.inf, "tracks.b.size_m"),
        (("map_features", "lane", "polyline", (1, 0)), 1e20, "map_features.lane.polyline"),
        (("map_features", "lane", "polyline", (1, 1)), 1e39, "map_features.lane.polyline"),
        (("map_features", "lane", "polyline", (0, 2)), np.nan, "map_features.lane.polyline"),
    ],
)
def test_values_beyond_the_physical_bounds_are_refused(tmp_path, keys, value, field):
    raw = scenario_dict()
    *path, index = keys
    target = raw
    for k in path:
        target = target[k]
    target[index] = value
    _refused(tmp_path, raw, field)


def test_out_of_range_values_at_invalid_steps_are_ignored(tmp_path):
    raw = scenario_dict()
    st = raw["tracks"]["b"]["state"]
    st["valid"][4] = False
    st["position"][4] = 1e39
    st["velocity"][4] = 1e39
    sc = load_scenarionet_scenario(_write(tmp_path, raw))
    assert not sc.tracks.position_m[1, 4].any() and not sc.tracks.valid[1, 4]


@pytest.mark.parametrize("center", [[1e39, 0.0], [np.nan, 0, 0], [0, 2e7, 0], [np.inf, 0]])
def test_map_center_is_validated(tmp_path, center):
    _refused(tmp_path, _set(scenario_dict(), "metadata", "map_center", np.array(center)), "map_center")


def test_a_large_map_center_within_the_bound_is_kept(tmp_path):
    raw = _set(scenario_dict(), "metadata", "map_center", np.array([6.6e5, 4.0e6, 10.0]))
    np.testing.assert_array_equal(load_scenarionet_scenario(_write(tmp_path, raw)).map_center_m, [6.6e5, 4.0e6, 10.0])


# ----------------------------------------------------------------------------- expansion bombs


def _dag(depth: int) -> list:
    """A list of 2**depth numbers whose sub-lists are shared: a few bytes per level pickled."""
    node: list = [1.0, 2.0]
    for _ in range(depth):
        node = [node, node]
    return node


def test_shared_sublists_cannot_expand_into_gigabytes(tmp_path):
    raw = _set(scenario_dict(), "map_features", "lane", "polyline", _dag(30))
    path = _write(tmp_path, raw)
    assert path.stat().st_size < 10_000
    _refused(tmp_path, raw, "map_features.lane.polyline", LimitExceededError)


def test_one_array_shared_by_many_tracks_is_charged_every_time(tmp_path):
    raw = scenario_dict(2000)
    shared = raw["tracks"]["a"]
    raw["tracks"] = {str(i): shared for i in range(3000)}  # 3000 references to one track
    raw["metadata"]["sdc_id"] = "0"
    _refused(tmp_path, raw, "tracks.", LimitExceededError, ["per byte of file"])


def test_names_that_are_containers_are_refused_without_formatting_them(tmp_path):
    _refused(tmp_path, _set(scenario_dict(), "tracks", "a", "type", _dag(60)), "tracks.a.type")
    _refused(tmp_path, _set(scenario_dict(), "metadata", "sdc_id", _dag(60)), "metadata.sdc_id")
    raw = scenario_dict()
    raw["map_features"][(1, (2, 3))] = raw["map_features"]["lane"]
    _refused(tmp_path, raw, "map_features.<key>")
    _refused(tmp_path, _set(scenario_dict(), "dynamic_map_states", "lane", "state", "object_state",
                            [_dag(60)] * T), "dynamic_map_states.lane.state.object_state")


@pytest.mark.parametrize(
    "keys, value, field",
    [
        (("tracks", "a", "state", "position"), {"x": 1}, "tracks.a.state.position"),
        (("tracks", "a", "state", "position"), [[10**400, 0, 0]] * T, "tracks.a.state.position"),
        (("tracks", "a", "state", "heading"), "north", "tracks.a.state.heading"),
        (("map_features", "lane", "polyline"), {1, 2}, "map_features.lane.polyline"),
        (("metadata", "dataset"), ["waymo"], "metadata.dataset"),
        (("metadata", "tracks_to_predict"), 5, "metadata.tracks_to_predict"),
        (("metadata", "ts"), 5, "metadata.ts"),
        (("dynamic_map_states", "lane", "state", "object_state"), np.full(T, 2.5), "dynamic_map_states.lane"),
    ],
)
def test_wrong_kinds_of_values_are_typed(tmp_path, keys, value, field):
    _refused(tmp_path, _set(scenario_dict(), *keys, value), field)


# ----------------------------------------------------------------------------- the reader's boundary


def test_untyped_errors_inside_the_reader_are_mapped_once(tmp_path, monkeypatch):
    """Anything numpy / Python raises that the checks above do not foresee comes out of the
    reader's one boundary as a typed error naming file, scenario and the last field entered."""
    def broken(raw_map, loc):
        loc.field = "map_features.lane.polyline"
        raise IndexError("index 7 is out of bounds")

    monkeypatch.setattr(convert, "_read_map", broken)
    err = _refused(tmp_path, scenario_dict(), "map_features.lane.polyline", words=["IndexError"])
    assert isinstance(err.__cause__, IndexError)
    for exc in (OverflowError("x"), MemoryError(), SystemError("y"), ZeroDivisionError()):
        def raising(raw_map, loc, exc=exc):
            raise exc
        monkeypatch.setattr(convert, "_read_map", raising)
        with pytest.raises(DataError) as info:
            scenario_from_dict(scenario_dict(), source="mem.pkl")
        assert info.value.file == "mem.pkl" and info.value.record == "hostile"
    assert isinstance(info.value, InvalidValueError)


def test_memory_error_becomes_a_limit_error():
    err = bounds.untyped_to_data_error(MemoryError(), "x", file="f")
    assert isinstance(err, LimitExceededError) and err.file == "f"


def test_iter_scenarios_yields_only_typed_errors(tmp_path):
    raw = _set(scenario_dict(), "metadata", "current_time_index", float("inf"))
    path = _write(tmp_path, raw)
    with pytest.raises(InvalidValueError) as exc:
        list(iter_scenarios(str(path)))
    assert exc.value.file == str(path) and exc.value.field == "metadata.current_time_index"


# ----------------------------------------------------------------------------- index files


@pytest.mark.parametrize(
    "summary, mapping, field",
    [
        ({("a", "b"): {}}, None, "<key>"),
        ({"sd_hostile.pkl": {}}, {"sd_hostile.pkl": np.array([1, 2])}, "sd_hostile.pkl"),
        ({"sd_hostile.pkl": {}}, {"sd_hostile.pkl": ["sub"]}, "sd_hostile.pkl"),
    ],
)
def test_index_files_with_non_string_names(tmp_path, summary, mapping, field):
    (tmp_path / SUMMARY_FILE).write_bytes(pickle.dumps(summary))
    if mapping is not None:
        (tmp_path / MAPPING_FILE).write_bytes(pickle.dumps(mapping))
    with pytest.raises(InvalidValueError) as exc:
        ScenarioNetSource.list_items(str(tmp_path))
    assert exc.value.file.endswith(".pkl") and exc.value.field == field


def test_summary_naming_a_path_with_a_nul_byte(tmp_path):
    (tmp_path / SUMMARY_FILE).write_bytes(pickle.dumps({"bad\0name.pkl": {}}))
    with pytest.raises(DataError) as exc:
        list(iter_scenarios(str(tmp_path)))
    assert "bad" in str(exc.value)


@pytest.mark.parametrize("name", ["/etc/passwd.pkl", "../outside.pkl", "sub/inner.pkl", "notes.txt", ".."])
def test_summary_names_must_be_bare_pkl_file_names(tmp_path, name):
    (tmp_path / SUMMARY_FILE).write_bytes(pickle.dumps({name: {}}))
    with pytest.raises(InvalidValueError) as exc:
        ScenarioNetSource.list_items(str(tmp_path))
    assert exc.value.file == str(tmp_path / SUMMARY_FILE) and "bare .pkl file name" in str(exc.value)


def test_mapping_directories_are_relative_and_may_name_sibling_datasets(tmp_path):
    (tmp_path / SUMMARY_FILE).write_bytes(pickle.dumps({"sd_a.pkl": {}, "sd_b.pkl": {}}))
    # ScenarioNet's combine_dataset writes sibling datasets as ../<dir>: allowed
    (tmp_path / MAPPING_FILE).write_bytes(pickle.dumps({"sd_a.pkl": "../waymo_0", "sd_b.pkl": ""}))
    items = ScenarioNetSource.list_items(str(tmp_path))
    assert items == [str(tmp_path / "../waymo_0" / "sd_a.pkl"), str(tmp_path / "sd_b.pkl")]
    for absolute in ("/data/elsewhere", "C:\\data"):
        (tmp_path / MAPPING_FILE).write_bytes(pickle.dumps({"sd_a.pkl": absolute, "sd_b.pkl": ""}))
        with pytest.raises(InvalidValueError) as exc:
            ScenarioNetSource.list_items(str(tmp_path))
        assert exc.value.field == "sd_a.pkl" and "relative directory" in str(exc.value)
