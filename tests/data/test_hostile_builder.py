"""Hostile scenes in the sample builder, store and loader: every size is checked before it is
allocated, every failure is a typed DataError naming file, scenario and field, no NaN reaches a
batch. Regression tests for issue 9 (root causes 2, 4 and 5, builder side); every reproducer is
generated here."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from apekit.data import bounds, cache_build, scene_record, selection
from apekit.data.batch import CHECK_BATCHES_ENV, validate_batch
from apekit.data.cache_build import build_store
from apekit.data.collate import assemble_batch
from apekit.data.config import builder_config
from apekit.data.preprocess import pack_tracks, resample_by_spacing, resample_polylines, split_polylines
from apekit.data.readers.scenarionet import scenario_from_dict
from apekit.data.scene_record import build_scene
from apekit.data.schema import MapFeatures, Scenario
from apekit.data.store import SampleStore
from apekit.errors import DataError, InvalidValueError, LimitExceededError

CFG = builder_config("unitraj-mtr", max_num_agents=8, max_num_roads=16)
T = 91


def _scenario(num_steps: int = T, rate: float = 0.1) -> Scenario:
    t = np.arange(num_steps)
    tracks = {}
    for i, y in enumerate((0.0, 3.5, -3.5)):
        pos = np.stack([20 * rate * t + i, np.full(num_steps, y), np.zeros(num_steps)], axis=1)
        tracks[f"t{i}"] = {"type": "VEHICLE", "state": {
            "position": pos, "heading": np.zeros(num_steps), "velocity": np.tile([2.0, 0.0], (num_steps, 1)),
            "valid": np.ones(num_steps, bool), "length": np.full(num_steps, 4.5), "width": np.full(num_steps, 2.0),
            "height": np.full(num_steps, 1.5)}}
    raw = {
        "id": "scene-x", "length": num_steps,
        "metadata": {"scenario_id": "scene-x", "dataset": "test", "ts": t * rate},
        "tracks": tracks,
        "map_features": {
            "lane": {"type": "LANE_SURFACE_STREET", "polyline": np.array([[-10.0, 0, 0], [60, 0, 0]])},
            "edge": {"type": "ROAD_EDGE_BOUNDARY", "polyline": np.array([[-10.0, 6, 0], [60, 6, 0], [60, 9, 0]])},
        },
    }
    return scenario_from_dict(raw, source="scene-x.pkl")


def _store(scenarios, cfg=CFG) -> SampleStore:
    recs = [build_scene(s, cfg) for s in scenarios]
    return SampleStore.from_records(recs, cfg.to_dict(), num_points=cfg.num_points_per_polyline,
                                    num_agents=cfg.max_num_agents, num_roads=cfg.max_num_roads)


def _typed(fn, error=DataError, field=None):
    t0 = time.perf_counter()
    with pytest.raises(error) as exc:
        fn()
    assert time.perf_counter() - t0 < 5, "took too long"
    if field is not None:
        assert exc.value.field is not None and field in exc.value.field, exc.value
    return exc.value


def _located(err, field):
    assert err.file == "scene-x.pkl" and err.record == "scene-x", err
    assert err.field is not None and field in err.field, err


def test_the_generated_scene_builds():
    rec = build_scene(_scenario(), CFG, require_samples=True)
    assert rec.num_samples > 0 and rec.segments.num_segments > 0


# ----------------------------------------------------------------------------- time grid


@pytest.mark.parametrize(
    "timestamps, error",
    [
        (np.arange(T) * 1e5, LimitExceededError),  # a day-long grid at 10 Hz
        (np.arange(T) * 1e300, InvalidValueError),  # span / dt overflows to inf
        (np.where(np.arange(T) == 2, np.nan, np.arange(T) * 0.5), InvalidValueError),
        (np.arange(T)[::-1] * 0.5, InvalidValueError),  # reversed: a negative step count
    ],
)
def test_time_grid_sizes_are_checked_before_allocation(timestamps, error):
    """Scenarios that skipped validation (a reader that does not call it) still cannot make the
    resampler allocate from their timestamps."""
    sc = dataclasses.replace(_scenario(), timestamps_s=timestamps.astype(np.float64))
    _located(_typed(lambda: build_scene(sc, CFG), error), "timestamps_s")


def test_upsampling_within_the_bound_still_works():
    sc = _scenario(num_steps=10, rate=0.5)  # 2 Hz → 10 Hz
    packed, _ = pack_tracks(sc, 0.1)
    assert packed.shape == (3, 46, 10) and np.isfinite(packed).all()


# ----------------------------------------------------------------------------- map resampling


def test_a_coordinate_of_1e20_cannot_size_the_resampler():
    """``np.repeat`` got a count from ``floor(1e20 / spacing)``: negative after the int cast, or
    petabytes. The total length is checked against MAX_MAP_LENGTH_M first."""
    pts = np.array([[0.0, 0.0], [1e20, 0.0]])
    _typed(lambda: resample_by_spacing(pts, np.array([0, 2]), 0.5), LimitExceededError, "map_features")
    mf = MapFeatures.from_polylines(["a"], [2], [pts])
    _typed(lambda: split_polylines(mf, 20, 0.5), LimitExceededError, "map_features")
    sc = dataclasses.replace(_scenario(), map_features=mf)
    _located(_typed(lambda: build_scene(sc, CFG), LimitExceededError), "map_features")


def test_points_per_metre_are_bounded():
    pts = np.array([[0.0, 0.0], [1000.0, 0.0]])  # 1 km: fine at 0.5 m, not at 0.1 mm
    assert len(resample_by_spacing(pts, np.array([0, 2]), 0.5)[0]) == 2001
    _typed(lambda: resample_by_spacing(pts, np.array([0, 2]), 1e-4), LimitExceededError, "map_features")
    _typed(lambda: resample_polylines(pts, np.array([0, 2]), np.array([10**9])), LimitExceededError)
    with np.errstate(all="raise"):
        one = resample_polylines(pts, np.array([0, 2]), np.array([1]))
    np.testing.assert_array_equal(one, [[0.0, 0.0]])


def test_non_finite_map_points_cannot_size_the_resampler():
    pts = np.array([[0.0, 0.0], [np.inf, 0.0]])
    _typed(lambda: resample_by_spacing(pts, np.array([0, 2]), 0.5), LimitExceededError)


# ----------------------------------------------------------------------------- samples


def test_sample_with_a_non_finite_value_is_refused_naming_the_track():
    """The builder used to pass NaN on to the trajectory classifier, whose message ("ground_truth
    has N non-finite values") named neither the scenario nor the track."""
    sc = _scenario()
    pos = sc.tracks.position_m.copy()
    pos[1, 25, 0] = np.nan  # a valid step of t1: validation skipped
    bad = dataclasses.replace(sc, tracks=dataclasses.replace(sc.tracks, position_m=pos))
    err = _typed(lambda: build_scene(bad, CFG), InvalidValueError)
    _located(err, "tracks.t1.position")
    assert "ground_truth" not in str(err) and "step 25" in str(err)
    big = pos.copy()
    big[1, 25, 0] = 1e39  # finite in float64, inf at the float32 cast
    bad = dataclasses.replace(sc, tracks=dataclasses.replace(sc.tracks, position_m=big))
    with np.errstate(over="ignore"):
        _located(_typed(lambda: build_scene(bad, CFG), InvalidValueError), "tracks.t1.position")


def test_untyped_errors_in_the_builder_are_mapped_once(monkeypatch):
    def broken(*args, **kwargs):
        raise IndexError("index 3 is out of bounds for axis 0 with size 0")

    monkeypatch.setattr(scene_record, "split_polylines", broken)
    err = _typed(lambda: build_scene(_scenario(), CFG), InvalidValueError)
    _located(err, "map_features")
    assert "IndexError" in str(err) and isinstance(err.__cause__, IndexError)
    monkeypatch.setattr(scene_record, "split_polylines", lambda *a, **k: (_ for _ in ()).throw(MemoryError()))
    _located(_typed(lambda: build_scene(_scenario(), CFG), LimitExceededError), "map_features")


def test_samples_per_scene_are_bounded(monkeypatch):
    monkeypatch.setattr(scene_record, "MAX_SAMPLES_PER_SCENE", 1)
    _located(_typed(lambda: build_scene(_scenario(), CFG.replace(window_stride=1)), LimitExceededError), "tracks")


def test_chunked_selection_equals_unchunked(monkeypatch, shared_data):
    from apekit.data.readers.scenarionet import load_scenarionet_scenario

    sc = load_scenarionet_scenario(shared_data / "scenarionet/nuscenes-boston/sd_nuscenes_v1.0-mini_scene-0103.pkl")
    cfg = builder_config("unitraj-mtr", max_num_agents=16, max_num_roads=64, window_stride=3)
    whole = build_scene(sc, cfg)
    monkeypatch.setattr(selection, "CHUNK_ELEMENTS", 997)  # chunks of a few samples
    chunked = build_scene(sc, cfg)
    assert whole.num_samples > 50
    for name in ("current_step", "center_row", "agent_rows", "road_rows"):
        np.testing.assert_array_equal(getattr(chunked.samples, name), getattr(whole.samples, name))


# ----------------------------------------------------------------------------- loader


def test_store_without_any_map_segment_assembles():
    """collate raised IndexError when no scene in the store had a map segment."""
    sc = dataclasses.replace(_scenario(), map_features=MapFeatures.empty())
    store = _store([sc])
    assert store.arrays["segment_start"].shape[0] == 0 and len(store) > 0
    batch = assemble_batch(store, np.arange(len(store)), CFG)
    validate_batch(batch, CFG)
    assert not batch["input_dict"]["map_polylines_mask"].any()


def _poisoned_store():
    store = _store([_scenario()])
    arrays = dict(store.arrays)
    states = np.array(arrays["track_states"])
    states[:, 0] = np.nan  # every x
    arrays["track_states"] = states
    return dataclasses.replace(store, arrays=arrays)


def test_batch_guard_names_key_and_sample(monkeypatch):
    store = _poisoned_store()
    monkeypatch.delenv(CHECK_BATCHES_ENV, raising=False)
    batch = assemble_batch(store, [0], CFG)  # off by default: no cost
    err = _typed(lambda: validate_batch(batch, CFG), InvalidValueError)
    assert err.record == "scene-x" and "sample 0" in str(err)
    monkeypatch.setenv(CHECK_BATCHES_ENV, "1")
    err = _typed(lambda: assemble_batch(store, [0], CFG), InvalidValueError)
    assert err.record == "scene-x" and err.field in ("obj_trajs", "center_objects_world", "obj_trajs_pos")
    assert "centre track 't" in str(err)
    clean = _store([_scenario()])
    validate_batch(assemble_batch(clean, np.arange(len(clean)), CFG), CFG)


def test_builder_maps_untyped_reader_failures(monkeypatch, shared_data):
    def broken(source, item):
        raise OverflowError("cannot convert float infinity to integer")

    monkeypatch.setattr(cache_build, "read_item_checked", broken)
    path = str(shared_data / "scenarionet/waymo/sd_waymo_v1.2_eb4b91b10ca94ff2.pkl")
    err = _typed(lambda: build_store(path, CFG, workers=0, progress=False), InvalidValueError)
    assert err.file == path and "OverflowError" in str(err)


# ----------------------------------------------------------------------------- the helpers


def test_checked_count_and_nbytes():
    assert bounds.checked_count(np.int64(5), limit=10, what="n") == 5
    assert bounds.checked_count(7.9, limit=10, what="n") == 7
    for bad, error in ((float("nan"), InvalidValueError), (float("inf"), InvalidValueError), (-1, InvalidValueError),
                       (1e300, LimitExceededError), (11, LimitExceededError), ("3", InvalidValueError)):
        with pytest.raises(error):
            bounds.checked_count(bad, limit=10, what="n", field="f")
    with pytest.raises(LimitExceededError) as exc:
        bounds.check_nbytes((2**40, 2**40, 8), np.float64, what="x", field="tracks")  # int64 would wrap
    assert exc.value.field == "tracks"
    assert bounds.checked_zeros((2, 3), np.float32, what="x").shape == (2, 3)
    assert bounds.first_outside(np.array([[0.0, 1.0], [np.nan, 0.0]]), -1, 1) == (1, 0)
    assert bounds.first_outside(np.array([[0.0, 5.0]]), -1, 1, mask=np.array([False])) is None


def test_cache_manifest_missing_keys_is_a_cache_error(tmp_path):
    import json

    from apekit.errors import CacheError

    store = _store([_scenario()])
    target = store.save(tmp_path / "cache")
    manifest = json.loads((target / "manifest.json").read_text())
    assert SampleStore.load(target).num_scenes == 1  # format unchanged: FORMAT_VERSION 1 reads
    del manifest["track_ids"]
    (target / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CacheError):
        SampleStore.load(target)
    (target / "manifest.json").write_text("[1, 2]")
    with pytest.raises(CacheError):
        SampleStore.load(target)
