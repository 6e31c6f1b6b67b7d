"""Sample builder, store, cache and dataset on the real shared files."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from apekit.data.batch import BATCH_SPEC, validate_batch
from apekit.data.cache_build import build_store, cache_key, load_or_build
from apekit.data.scene_record import build_scene
from apekit.data.collate import assemble_batch
from apekit.data.config import builder_config
from apekit.data.dataset import SampleDataset, load_dataset
from apekit.data.preprocess import pack_tracks, split_polylines
from apekit.data.readers.av2 import load_av2_scenario
from apekit.data.readers.scenarionet import load_scenarionet_scenario
from apekit.data.readers.womd import WOMDSource
from apekit.data.schema import MapFeatures, Scenario
from apekit.data.sources import SkipReport
from apekit.data.store import FORMAT_VERSION, SampleStore
from apekit.errors import CacheError, CorruptFileError, NoEligibleAgentError

SMALL = builder_config("unitraj-mtr", max_num_agents=16, max_num_roads=64)


def _store(scenarios, cfg=SMALL):
    recs = [build_scene(s, cfg) for s in scenarios]
    return SampleStore.from_records(recs, cfg.to_dict(), num_points=cfg.num_points_per_polyline,
                                    num_agents=cfg.max_num_agents, num_roads=cfg.max_num_roads)


@pytest.fixture(scope="module")
def boston(shared_data):
    return load_scenarionet_scenario(shared_data / "scenarionet/nuscenes-boston/sd_nuscenes_v1.0-mini_scene-0103.pkl")


@pytest.fixture(scope="module")
def waymo_sn(shared_data):
    return load_scenarionet_scenario(shared_data / "scenarionet/waymo/sd_waymo_v1.2_eb4b91b10ca94ff2.pkl")


@pytest.fixture(scope="module")
def womd(shared_data):
    return next(WOMDSource.read_item(str(shared_data / "womd/motion_data_one_scenario.tfrecord")))


@pytest.fixture(scope="module")
def av2(shared_data):
    return load_av2_scenario(next((shared_data / "av2").iterdir()))


def test_batch_matches_spec_key_by_key(boston):
    for preset in ("unitraj-mtr", "unitraj-wayformer", "paper"):
        cfg = builder_config(preset)
        store = _store([boston], cfg)
        b = assemble_batch(store, np.arange(min(5, len(store))), cfg)
        validate_batch(b, cfg)
        assert set(b["input_dict"]) == set(BATCH_SPEC)
        assert b["input_dict"]["obj_trajs"].shape[-1] == 18 + cfg.past_len


def test_centre_agent_at_origin_facing_x(boston):
    store = _store([boston])
    d = assemble_batch(store, np.arange(len(store)), SMALL)["input_dict"]
    T = SMALL.past_len
    now = d["obj_trajs"][:, 0, T - 1]
    assert torch.allclose(now[:, 0:2], torch.zeros_like(now[:, 0:2]), atol=1e-4)
    assert torch.allclose(now[:, 12 + T], torch.zeros(len(store)), atol=1e-5)  # sin
    assert torch.allclose(now[:, 13 + T], torch.ones(len(store)), atol=1e-5)  # cos
    assert d["obj_trajs_mask"][:, 0, T - 1].all()
    assert (d["track_index_to_predict"] == 0).all()
    assert d["obj_trajs"][:, 0, :, 9].sum() > 0 and d["obj_trajs"][:, 1:, :, 9].sum() == 0
    # Velocity along +x: the centre agent moves forward.
    assert (d["obj_trajs"][:, 0, T - 1, 14 + T] > -0.5).all()
    # Agents sorted by distance at the current step (valid ones).
    pos = d["obj_trajs"][:, :, T - 1, 0:2].norm(dim=-1)
    valid = d["obj_trajs_mask"][:, :, T - 1]
    for i in range(len(store)):
        dist = pos[i][valid[i]]
        assert torch.all(dist[1:] >= dist[:-1] - 1e-4)


def _transform_scenario(sc: Scenario, angle: float, shift) -> Scenario:
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])
    tr = sc.tracks
    pos = tr.position_m.copy()
    pos[..., :2] = pos[..., :2] @ R.T + shift
    vel = tr.velocity_mps @ R.T
    head = (tr.heading_rad + angle + np.pi) % (2 * np.pi) - np.pi
    pos[~tr.valid] = 0
    vel[~tr.valid] = 0
    head = np.where(tr.valid, head, 0)
    mf = sc.map_features
    pts = mf.points_m.copy()
    pts[:, :2] = pts[:, :2] @ R.T + shift
    return dataclasses.replace(
        sc,
        tracks=dataclasses.replace(tr, position_m=pos, velocity_mps=vel, heading_rad=head),
        map_features=dataclasses.replace(mf, points_m=pts),
    )


def test_agent_centric_features_invariant_to_world_rotation_and_translation(boston):
    moved = _transform_scenario(boston, 1.1, np.array([5000.0, -300.0]))
    a = assemble_batch(_store([boston]), np.arange(20), SMALL)["input_dict"]
    b = assemble_batch(_store([moved]), np.arange(20), SMALL)["input_dict"]
    for key in ("obj_trajs", "obj_trajs_future_state", "center_gt_trajs", "obj_trajs_last_pos"):
        assert torch.allclose(a[key], b[key], atol=2e-2), key
    for key in ("obj_trajs_mask", "obj_trajs_future_mask"):
        assert torch.equal(a[key], b[key]), key
    # Map segments: the same set per sample (near-equal distances may swap the order of two).
    ma, mb = a["map_polylines"].flatten(2), b["map_polylines"].flatten(2)  # [B, R, P*29]
    gap = (ma[:, :, None] - mb[:, None]).abs().amax(dim=-1)  # [B, R, R]
    assert (gap.amin(dim=2) < 2e-2).all() and (gap.amin(dim=1) < 2e-2).all()
    # The world-frame centre moved exactly as the world did.
    assert torch.allclose(b["center_objects_world"][:, 0], a["center_objects_world"][:, 0] * np.cos(1.1)
                          - a["center_objects_world"][:, 1] * np.sin(1.1) + 5000.0, atol=0.05)


def test_sliding_windows_on_a_long_nuscenes_scene(boston):
    r10 = build_scene(boston, SMALL)
    r5 = build_scene(boston, SMALL.replace(window_stride=5))
    steps = np.unique(r10.samples.current_step)
    assert len(steps) > 5 and np.all(np.diff(steps) % 10 == 0)
    assert r5.num_samples > 1.6 * r10.num_samples
    assert boston.tracks_to_predict.size == 0  # nuScenes: fallback agents only
    assert np.isin(boston.tracks.object_type[r10.samples.center_row], [1]).all()


def test_waymo_scenarionet_empty_tracks_to_predict_falls_back(waymo_sn):
    assert waymo_sn.tracks_to_predict.size == 0
    rec = build_scene(waymo_sn, SMALL)
    assert rec.num_samples > 0


def test_womd_uses_its_tracks_to_predict(womd):
    cfg = builder_config("paper", max_num_agents=16, max_num_roads=64)  # 11 past + 80 future = 91 steps
    rec = build_scene(womd, cfg)
    assert sorted(rec.samples.center_row.tolist()) == sorted(womd.tracks_to_predict.tolist())
    assert set(rec.samples.current_step.tolist()) == {10}
    # UniTraj's 21-step history on an 11-step WOMD history: early steps are padding (invalid).
    rec21 = build_scene(womd, SMALL)
    store = SampleStore.from_records([rec21], SMALL.to_dict(), num_points=20, num_agents=16, num_roads=64)
    d = assemble_batch(store, np.arange(len(store)), SMALL)["input_dict"]
    assert not d["obj_trajs_mask"][:, :, :10].any() and d["obj_trajs_mask"][:, 0, -1].all()


def test_av2_focal_and_scored(av2):
    cfg = builder_config("unitraj-mtr", past_len=50, future_len=60, max_num_agents=16, max_num_roads=64)
    rec = build_scene(av2, cfg)
    assert rec.num_samples == len(av2.tracks_to_predict) == 2
    assert set(rec.samples.current_step.tolist()) == {49}


def test_resampling_to_the_builder_rate(boston):
    """A 2 Hz copy of a 10 Hz scene resampled back to 10 Hz matches it at the shared steps."""
    keep = np.arange(0, boston.num_steps, 5)
    tr = boston.tracks
    slow = dataclasses.replace(
        boston,
        timestamps_s=boston.timestamps_s[keep],
        current_index=0,
        tracks=dataclasses.replace(
            tr, position_m=tr.position_m[:, keep], heading_rad=tr.heading_rad[:, keep],
            velocity_mps=tr.velocity_mps[:, keep], size_m=tr.size_m[:, keep], valid=tr.valid[:, keep]),
    )
    fast, _ = pack_tracks(boston, 0.1)
    back, _ = pack_tracks(slow, 0.1)
    assert back.shape[1] == (len(keep) - 1) * 5 + 1
    both = (fast[:, keep, 9] > 0) & (back[:, ::5, 9] > 0)
    assert both.sum() > 100
    assert np.allclose(fast[:, keep, :2][both], back[:, ::5, :2][both], atol=1e-3)


def test_polyline_splitting_spacing_and_types():
    mf = MapFeatures.from_polylines(["a", "b"], [2, 18], [np.array([[0, 0], [10, 0]]), np.array([[0, 5], [0, 6]])])
    seg = split_polylines(mf, num_points=4, spacing_m=0.5)
    # Feature a: 21 points at 0.5 m → 6 segments of 4 (last partial); b: 3 points → 1 segment.
    assert seg.num_segments == 7
    assert seg.valid.sum() == 21 + 3
    pts = seg.points_m[:6][seg.valid[:6]]
    assert np.allclose(np.diff(pts[:, 0]), 0.5)
    assert seg.feature_type.tolist() == [2] * 6 + [18]
    assert np.allclose(seg.prev_m[1], [1.5, 0, 0])  # continuity across segments


def test_no_eligible_agent_raises(boston):
    tr = boston.tracks
    peds = dataclasses.replace(boston, tracks=dataclasses.replace(tr, object_type=np.full_like(tr.object_type, 2)))
    with pytest.raises(NoEligibleAgentError, match="scene-0103.*field tracks"):
        build_scene(peds, SMALL, require_samples=True)


def test_no_nan_in_any_batch_across_all_real_files(shared_data):
    paths = [str(shared_data / "scenarionet"), str(shared_data / "womd"), str(shared_data / "av2")]
    cfg = SMALL.replace(windows="sliding", window_stride=20)
    store = build_store(paths, cfg, workers=1, progress=False)
    assert store.num_scenes == 10
    assert set(store.dataset_names) == {"nuscenes", "waymo", "av2"}
    ds = SampleDataset(store)
    for batch in ds.loader(batch_size=64):
        validate_batch(batch, cfg)


def test_cache_round_trip_no_pickle_and_rebuild(shared_data, tmp_path, monkeypatch):
    src = str(shared_data / "scenarionet/nuscenes-singapore")
    s1 = load_or_build(src, SMALL, cache_dir=tmp_path, workers=2, progress=False)
    cached = list((tmp_path / "samples").iterdir())
    assert len(cached) == 1
    files = {p.suffix for p in cached[0].iterdir()}
    assert files == {".npy", ".json"}
    assert json.loads((cached[0] / "manifest.json").read_text())["format_version"] == FORMAT_VERSION
    import apekit.data.cache_build as build_mod

    def boom(*a, **k):
        raise AssertionError("should have loaded from cache")

    monkeypatch.setattr(build_mod, "build_store", boom)
    s2 = load_or_build(src, SMALL, cache_dir=tmp_path)
    assert isinstance(s2.arrays["track_states"], np.memmap)
    a = assemble_batch(s1, np.arange(8), SMALL)["input_dict"]
    b = assemble_batch(s2, np.arange(8), SMALL)["input_dict"]
    assert torch.equal(a["map_polylines"], b["map_polylines"])
    with pytest.raises(AssertionError, match="should have loaded"):
        load_or_build(src, SMALL, cache_dir=tmp_path, rebuild=True)
    assert cache_key(src, SMALL) != cache_key(src, SMALL.replace(window_stride=3))
    # Another format version is refused with a clear error.
    man = json.loads((cached[0] / "manifest.json").read_text())
    man["format_version"] = 999
    (cached[0] / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(CacheError, match="format version 999"):
        SampleStore.load(cached[0])


def test_parallel_build_equals_serial(shared_data):
    src = str(shared_data / "scenarionet/nuscenes-boston")
    a = build_store(src, SMALL, workers=1, progress=False)
    b = build_store(src, SMALL, workers=2, progress=False)
    assert a.scenario_ids == b.scenario_ids
    for k in a.arrays:
        assert np.array_equal(a.arrays[k], b.arrays[k]), k


def test_on_error_skip_reports_and_raise_names_file(shared_data, tmp_path):
    good = shared_data / "scenarionet/nuscenes-boston/sd_nuscenes_v1.0-mini_scene-0103.pkl"
    (tmp_path / "good.pkl").write_bytes(good.read_bytes())
    (tmp_path / "bad.pkl").write_bytes(good.read_bytes()[:1000])
    with pytest.raises(CorruptFileError, match="bad.pkl"):
        build_store(str(tmp_path), SMALL, workers=1, progress=False)
    report = SkipReport()
    store = build_store(str(tmp_path), SMALL, workers=1, on_error="skip", report=report, progress=False)
    assert store.num_scenes == 1 and len(report) == 1
    assert "bad.pkl" in report.skipped[0][0]


def test_dataset_single_items_and_collate_agree(boston):
    ds = SampleDataset(_store([boston]))
    items = [ds[i] for i in range(3)]
    from apekit.data.collate import collate

    stacked = collate(items)["input_dict"]
    batch = ds.batch([0, 1, 2])["input_dict"]
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(v, stacked[k]), k
        elif isinstance(v, np.ndarray):  # center_objects_type under the unitraj rules
            assert isinstance(stacked[k], np.ndarray) and np.array_equal(v, stacked[k]), k
        else:
            assert v == stacked[k]


def test_load_dataset_from_synthetic_spec(tmp_path):
    ds = load_dataset("synthetic:highway?n=3&seed=1", SMALL.replace(past_len=11, future_len=80),
                      cache_dir=tmp_path, workers=1, progress=False)
    assert len(ds) > 0
    assert set(ds.store.dataset_names) == {"synthetic-highway"}
