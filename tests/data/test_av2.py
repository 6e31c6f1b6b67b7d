"""Tests of the Argoverse 2 reader against the real AV2 test scenario and broken copies of it.

The expected numbers were established separately with a scratch pyarrow / json inspection of
the shared files (``pq.read_table(...).to_pydict()`` and ``json.load``), not with the reader.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa  # a hard dependency of the AV2 reader: missing, these tests fail
import pyarrow.parquet as pq
import pytest

from apekit.data.preprocess import resample_polylines
from apekit.data.readers.av2 import (
    AV2Source,
    lane_centerlines,
    load_av2_scenario,
)
from apekit.data.schema import MapFeatureType, ObjectType
from apekit.errors import (
    CorruptFileError,
    InvalidValueError,
    MissingFieldError,
    UnknownMapFeatureError,
)

SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
FOCAL_ID = "138951"
PARQUET = f"scenario_{SCENARIO_ID}.parquet"
MAP_JSON = f"log_map_archive_{SCENARIO_ID}.json"


@pytest.fixture(scope="module")
def scenario_dir(shared_data: Path) -> Path:
    return shared_data / "av2" / SCENARIO_ID


@pytest.fixture(scope="module")
def scenario(scenario_dir: Path):
    return load_av2_scenario(scenario_dir)


@pytest.fixture()
def copy_dir(scenario_dir: Path, tmp_path: Path) -> Path:
    """A writable copy of the scenario directory (in pytest's tmp dir, never in the repo)."""
    out = tmp_path / SCENARIO_ID
    out.mkdir()
    for name in (PARQUET, MAP_JSON):
        shutil.copyfile(scenario_dir / name, out / name)
    return out


# --------------------------------------------------------------------------- real data


def test_scenario_header(scenario, scenario_dir):
    assert scenario.scenario_id == SCENARIO_ID
    assert scenario.dataset_name == "av2"
    assert scenario.source == str(scenario_dir)
    assert scenario.num_steps == 110
    assert scenario.current_index == 49
    assert scenario.timestamps_s[0] == 0.0
    assert scenario.timestamps_s[-1] == pytest.approx(10.9)
    np.testing.assert_allclose(np.diff(scenario.timestamps_s), 0.1, atol=1e-9)
    assert scenario.dynamic_map_states.state.shape == (0, 110)


def test_tracks(scenario):
    tr = scenario.tracks
    assert tr.num_tracks == 58
    assert tr.valid.sum() == 2434  # one row per valid (track, step)
    f = tr.index_of(FOCAL_ID)
    np.testing.assert_allclose(tr.position_m[f, 49], [-421.92191158, 1445.48246132, 0.0], atol=1e-6)
    assert tr.heading_rad[f, 49] == pytest.approx(1.4896016, abs=1e-6)
    assert tr.valid[f].all()  # the focal track spans all 110 steps
    # Focal first, then the one scored track.
    assert [tr.track_id[i] for i in scenario.tracks_to_predict] == [FOCAL_ID, "139344"]
    assert tr.track_id[scenario.sdc_index] == "AV"
    assert tr.category[tr.index_of("AV")] == 1
    types, counts = np.unique(tr.object_type, return_counts=True)
    assert dict(zip(types.tolist(), counts.tolist())) == {
        ObjectType.VEHICLE: 32,
        ObjectType.PEDESTRIAN: 12,
        ObjectType.OTHER: 14,  # 8 static + 4 riderless_bicycle + 2 background
    }
    cats, counts = np.unique(tr.category, return_counts=True)
    assert dict(zip(cats.tolist(), counts.tolist())) == {0: 51, 1: 5, 2: 1, 3: 1}
    np.testing.assert_allclose(tr.size_m[f, 0], [4.5, 2.0, 1.6])
    assert (tr.size_m[~tr.valid] == 0).all()
    assert (tr.position_m[..., 2] == 0).all()


def test_tracks_match_parquet_rows(scenario, scenario_dir):
    """Every parquet row lands at (its track, its timestep); checked with a plain row loop."""
    rows = pq.read_table(scenario_dir / PARQUET).to_pylist()
    tr = scenario.tracks
    assert len(rows) == tr.valid.sum()
    for r in rows[::7]:
        a, t = tr.index_of(r["track_id"]), r["timestep"]
        assert tr.valid[a, t]
        assert tr.position_m[a, t, 0] == r["position_x"] and tr.position_m[a, t, 1] == r["position_y"]
        assert tr.heading_rad[a, t] == r["heading"]
        assert tuple(tr.velocity_mps[a, t]) == (r["velocity_x"], r["velocity_y"])


def test_map_features(scenario, scenario_dir):
    mf = scenario.map_features
    lanes = json.loads((scenario_dir / MAP_JSON).read_text())["lane_segments"]
    assert len(lanes) == 71
    centre_ids = [i for i in mf.feature_id if i.startswith("lane:") and i.count(":") == 1]
    assert sorted(centre_ids) == sorted(f"lane:{k}" for k in lanes)
    counts = mf.counts_by_type()
    assert counts["LANE_SURFACE_STREET"] == 34  # lane_type VEHICLE
    assert counts["LANE_BIKE_LANE"] == 37  # lane_type BIKE
    # 142 boundaries: NONE 92, DASHED_YELLOW 20, SOLID_WHITE 13, DASHED_WHITE 13, DOUBLE_SOLID_YELLOW 4
    assert counts["ROAD_LINE_UNKNOWN"] == 92
    assert counts["ROAD_LINE_BROKEN_SINGLE_YELLOW"] == 20
    assert counts["ROAD_LINE_SOLID_SINGLE_WHITE"] == 13
    assert counts["ROAD_LINE_BROKEN_SINGLE_WHITE"] == 13
    assert counts["ROAD_LINE_SOLID_DOUBLE_YELLOW"] == 4
    assert counts["CROSSWALK"] == 6
    assert counts["ROAD_EDGE_BOUNDARY"] == 2
    assert mf.num_features == 71 * 3 + 6 + 2
    # The left boundary is kept as stored in x, y; z is flattened to the tracks' plane.
    k = next(iter(lanes))
    stored = np.array([[p["x"], p["y"], 0.0] for p in lanes[k]["left_lane_boundary"]])
    np.testing.assert_array_equal(mf.polyline(mf.feature_id.index(f"lane:{k}:left")), stored)
    # Crosswalks and drivable areas are closed rings; a crosswalk is edge1 + reversed edge2.
    for m, fid in enumerate(mf.feature_id):
        if fid.startswith(("crosswalk:", "drivable:")):
            ring = mf.polyline(m)
            np.testing.assert_array_equal(ring[0], ring[-1])
            if fid.startswith("crosswalk:"):
                assert len(ring) == 5  # 2 + 2 points, closed


def _signed_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """``[N]`` distance of ``points [N, 2]`` to the polyline ``line [M, 2]``; positive on its left."""
    a, ab = line[:-1], np.diff(line, axis=0)
    rel = points[:, None] - a[None]
    t = np.clip((rel * ab).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12), 0.0, 1.0)
    d = rel - t[..., None] * ab
    dist = np.linalg.norm(d, axis=-1)
    j = dist.argmin(axis=1)
    n = np.arange(len(points))
    cross = ab[j, 0] * rel[n, j, 1] - ab[j, 1] * rel[n, j, 0]
    return np.sign(cross) * dist[n, j]


def test_centerline_lies_between_boundaries(scenario, scenario_dir):
    mf = scenario.map_features
    lanes = json.loads((scenario_dir / MAP_JSON).read_text())["lane_segments"]
    for k, lane in lanes.items():
        centre = mf.polyline(mf.feature_id.index(f"lane:{k}"))[:, :2]
        left = mf.polyline(mf.feature_id.index(f"lane:{k}:left"))[:, :2]
        right = mf.polyline(mf.feature_id.index(f"lane:{k}:right"))[:, :2]
        to_left = _signed_distance(centre, left)  # the centre is right of the left boundary
        to_right = _signed_distance(centre, right)  # and left of the right boundary
        assert (to_left <= 0.05).all() and (to_right >= -0.05).all(), k
        # The file's own centre line (stored for this map) agrees within a few centimetres.
        stored = np.array([[p["x"], p["y"]] for p in lane["centerline"]])
        assert np.abs(_signed_distance(stored, centre)).max() < 0.15, k


def test_resample_polylines_keeps_ends_and_spacing():
    pts = np.array([[0, 0, 0], [1, 0, 0], [4, 0, 0], [5, 5, 1], [5, 5, 1]], dtype=float)
    offsets = np.array([0, 3, 5])
    out = resample_polylines(pts, offsets, np.array([5, 3]))
    np.testing.assert_allclose(out[:5, 0], [0, 1, 2, 3, 4])  # evenly spaced along x
    np.testing.assert_allclose(out[5:], [[5, 5, 1]] * 3)  # a zero-length polyline stays put
    # A 90° bend: the centre of two parallel L-shaped boundaries sits midway between them.
    left = np.array([[0, 1, 0], [10, 1, 0], [10, 11, 0]], dtype=float)
    right = np.array([[0, -1, 0], [12, -1, 0], [12, 11, 0]], dtype=float)
    centre, off = lane_centerlines(left, np.array([0, 3]), right, np.array([0, 3]))
    np.testing.assert_allclose(centre[0], [0, 0, 0])
    np.testing.assert_allclose(centre[-1], [11, 11, 0])
    assert off[-1] == len(centre) >= 21  # about one point per metre


# --------------------------------------------------------------------------- the source


def test_source_detection_and_items(scenario_dir, tmp_path, shared_data):
    assert AV2Source.can_read(str(scenario_dir))
    assert AV2Source.can_read(str(scenario_dir.parent))
    assert AV2Source.can_read(str(scenario_dir / PARQUET))
    assert not AV2Source.can_read(str(scenario_dir / MAP_JSON))
    assert not AV2Source.can_read(str(shared_data / "womd" / "motion_data_one_scenario.tfrecord"))
    assert not AV2Source.can_read(str(tmp_path / "nothing-here"))
    for name in ("b-second", "a-first"):
        d = tmp_path / "split" / name
        d.mkdir(parents=True)
        for f in (PARQUET, MAP_JSON):
            (d / f).symlink_to(scenario_dir / f)
    (tmp_path / "split" / "not-a-scenario").mkdir()
    split = str(tmp_path / "split")
    assert AV2Source.can_read(split)
    items = AV2Source.list_items(split)
    assert [Path(i).name for i in items] == ["a-first", "b-second"]
    scenarios = list(AV2Source.read_item(items[0]))
    assert len(scenarios) == 1 and scenarios[0].source == items[0]
    from_file = list(AV2Source.read_item(str(scenario_dir / PARQUET)))[0]
    assert from_file.scenario_id == SCENARIO_ID


# --------------------------------------------------------------------------- bad input


def _check_located(err, file: Path, *fields: str) -> None:
    msg = str(err.value)
    assert file.name in msg, msg
    assert SCENARIO_ID in msg, msg
    for f in fields:
        assert f in msg, msg


def test_missing_map_json(copy_dir):
    (copy_dir / MAP_JSON).unlink()
    with pytest.raises(MissingFieldError) as err:
        load_av2_scenario(copy_dir)
    _check_located(err, copy_dir, "log_map_archive")


def test_missing_parquet(copy_dir):
    (copy_dir / PARQUET).unlink()
    with pytest.raises(MissingFieldError) as err:
        load_av2_scenario(copy_dir)
    assert copy_dir.name in str(err.value) and "scenario_parquet" in str(err.value)


def test_truncated_parquet(copy_dir):
    data = (copy_dir / PARQUET).read_bytes()
    (copy_dir / PARQUET).write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptFileError) as err:
        load_av2_scenario(copy_dir)
    _check_located(err, copy_dir / PARQUET)


@pytest.mark.parametrize("column", ["heading", "observed", "focal_track_id"])
def test_parquet_missing_column(copy_dir, column):
    table = pq.read_table(copy_dir / PARQUET)
    pq.write_table(table.drop_columns([column]), copy_dir / PARQUET)
    with pytest.raises(MissingFieldError) as err:
        load_av2_scenario(copy_dir)
    _check_located(err, copy_dir / PARQUET, column)
    assert err.value.field == column


def _rewrite_column(path: Path, name: str, fn) -> None:
    table = pq.read_table(path)
    i = table.schema.get_field_index(name)
    values = fn(table.column(name).to_numpy(zero_copy_only=False).copy(), table)
    pq.write_table(table.set_column(i, name, pa.array(values)), path)


def _nan_at_observed_focal_step(values, table):
    ids = np.asarray(table.column("track_id").to_pylist())
    ts = table.column("timestep").to_numpy()
    values[np.flatnonzero((ids == FOCAL_ID) & (ts == 49))[0]] = np.nan
    return values


def test_nan_position_at_observed_step(copy_dir):
    _rewrite_column(copy_dir / PARQUET, "position_x", _nan_at_observed_focal_step)
    with pytest.raises(InvalidValueError) as err:
        load_av2_scenario(copy_dir)
    _check_located(err, copy_dir / PARQUET, "position_x", FOCAL_ID, "timestep 49", "(observed)")


def test_duplicate_row(copy_dir):
    _rewrite_column(copy_dir / PARQUET, "timestep", lambda v, t: np.where(v == 1, 0, v))
    with pytest.raises(InvalidValueError) as err:
        load_av2_scenario(copy_dir)
    _check_located(err, copy_dir / PARQUET, "timestep")


def test_string_position_column(copy_dir):
    _rewrite_column(copy_dir / PARQUET, "position_y", lambda v, t: v.astype(str))
    with pytest.raises(InvalidValueError) as err:
        load_av2_scenario(copy_dir)
    _check_located(err, copy_dir / PARQUET, "position_y")


def _first_lane(m):
    return next(iter(m["lane_segments"]))


def _set_mark(m):
    k = _first_lane(m)
    m["lane_segments"][k]["left_lane_mark_type"] = "ZIGZAG_PURPLE"
    return f"lane_segments.{k}.left_lane_mark_type"


def _set_lane_type(m):
    k = _first_lane(m)
    m["lane_segments"][k]["lane_type"] = "TRAM"
    return f"lane_segments.{k}.lane_type"


def _drop_boundary(m):
    k = _first_lane(m)
    del m["lane_segments"][k]["right_lane_boundary"]
    return f"lane_segments.{k}.right_lane_boundary"


def _drop_point_key(m):
    k = next(iter(m["pedestrian_crossings"]))
    del m["pedestrian_crossings"][k]["edge2"][1]["y"]
    return f"pedestrian_crossings.{k}.edge2"


def _one_point_boundary(m):
    k = _first_lane(m)
    m["lane_segments"][k]["left_lane_boundary"] = m["lane_segments"][k]["left_lane_boundary"][:1]
    return f"lane_segments.{k}.left_lane_boundary"


def _drop_section(m):
    del m["drivable_areas"]
    return "drivable_areas"


@pytest.mark.parametrize(
    "mutate, error",
    [
        (_set_mark, UnknownMapFeatureError),
        (_set_lane_type, UnknownMapFeatureError),
        (_drop_boundary, MissingFieldError),
        (_drop_point_key, MissingFieldError),
        (_one_point_boundary, InvalidValueError),
        (_drop_section, MissingFieldError),
    ],
)
def test_bad_map_json(copy_dir, mutate, error):
    path = copy_dir / MAP_JSON
    m = json.loads(path.read_text())
    field = mutate(m)
    path.write_text(json.dumps(m))
    with pytest.raises(error) as err:
        load_av2_scenario(copy_dir)
    _check_located(err, path, field)
    assert err.value.field == field


def test_truncated_map_json(copy_dir):
    path = copy_dir / MAP_JSON
    text = path.read_text()
    path.write_text(text[: len(text) // 3])
    with pytest.raises(CorruptFileError) as err:
        load_av2_scenario(copy_dir)
    _check_located(err, path, "json")


def test_lane_type_codes_are_lanes(scenario):
    mf = scenario.map_features
    centre = np.array([i.count(":") == 1 and i.startswith("lane:") for i in mf.feature_id])
    assert all(MapFeatureType(int(c)).is_lane for c in mf.feature_type[centre])
    assert not any(MapFeatureType(int(c)).is_lane for c in mf.feature_type[~centre])
