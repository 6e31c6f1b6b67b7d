"""The ``unitraj-*`` presets against UniTraj's published preprocessing rules, on the shared
nuScenes Boston scenes.

The reference values are computed here, from the raw ScenarioNet dicts, by a deliberately plain
loop-based re-statement of the rules of UniTraj's ``datasets/base_dataset.py``
(``preprocess``, ``get_map_data``, ``get_manually_split_map_data``) and
``datasets/common_utils.py`` (``interpolate_polyline``, ``get_polyline_dir``,
``estimate_kalman_filter``, ``get_kalman_difficulty``, ``classify_track``,
``get_trajectory_type``): one feature, one run, one sample at a time, sharing no code with
``apekit.data``. Where apekit keeps a documented choice over a UniTraj defect the reference
states apekit's choice and says so.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from apekit.data.collate import assemble_batch, collate
from apekit.data.config import builder_config
from apekit.data.dataset import SampleDataset
from apekit.data.readers.scenarionet import load_scenarionet_scenario
from apekit.data.safe_pickle import load_pickle_safely
from apekit.data.scene_record import build_scene
from apekit.data.store import SampleStore

BOSTON = "scenarionet/nuscenes-boston"

# --------------------------------------------------------------------------- UniTraj's rules
#: ``datasets/types.py`` ``polyline_type`` (MetaDrive type names → codes); anything else is 0,
#: which ``preprocess`` skips.
POLYLINE_TYPE = {
    "LANE_FREEWAY": 1, "LANE_SURFACE_STREET": 2, "LANE_SURFACE_UNSTRUCTURE": 2, "LANE_BIKE_LANE": 3,
    "ROAD_LINE_BROKEN_SINGLE_WHITE": 6, "ROAD_LINE_SOLID_SINGLE_WHITE": 7, "ROAD_EDGE_SIDEWALK": 7,
    "ROAD_LINE_SOLID_DOUBLE_WHITE": 8, "ROAD_LINE_BROKEN_SINGLE_YELLOW": 9,
    "ROAD_LINE_BROKEN_DOUBLE_YELLOW": 10, "ROAD_LINE_SOLID_SINGLE_YELLOW": 11,
    "ROAD_LINE_SOLID_DOUBLE_YELLOW": 12, "ROAD_LINE_PASSING_DOUBLE_YELLOW": 13,
    "ROAD_EDGE_BOUNDARY": 15, "ROAD_EDGE_MEDIAN": 16, "STOP_SIGN": 17, "CROSSWALK": 18, "SPEED_BUMP": 19,
}
CENTER_OFFSET = (30.0, 0.0)  # config.yaml center_offset_of_map


def ref_interpolate(polyline, step=0.5):
    """interpolate_polyline: 2-D arc length, points at arange(0, length, step), z = 0."""
    polyline = np.asarray(polyline, dtype=np.float64)
    if polyline.shape[0] == 1:
        return polyline
    xy = polyline[:, :2]
    dist = [0.0]
    for i in range(1, len(xy)):
        dist.append(dist[-1] + math.hypot(xy[i, 0] - xy[i - 1, 0], xy[i, 1] - xy[i - 1, 1]))
    targets = np.arange(0, dist[-1], step)
    out = np.zeros((len(targets), 3))
    for j, t in enumerate(targets):
        for d in range(2):
            out[j, d] = np.interp(t, dist, xy[:, d])
    return out


def ref_direction(points):
    """get_polyline_dir: (p[i] - p[i-1]) / max(|.|, 1e-6), the first point's previous is itself."""
    out = np.zeros_like(points)
    for i in range(1, len(points)):
        d = points[i] - points[i - 1]
        out[i] = d / max(float(np.linalg.norm(d)), 1e-6)
    return out


def ref_map_features(raw):
    """preprocess: [(code, map_infos list, points [n, 3] float32, dirs [n, 3] float32)] in dict order."""
    feats = []
    for _, v in raw["map_features"].items():
        code = POLYLINE_TYPE.get(v["type"], 0)
        if code == 0:
            continue
        if code in (1, 2, 3) or 6 <= code <= 16:
            poly = ref_interpolate(v["polyline"] if v.get("polyline") is not None else v["polygon"])
            group = "lane" if code <= 3 else "road_line"  # road edges go to the road_line list
        elif code == 17:
            poly, group = np.asarray(v["position"], np.float64)[None], "stop_sign"
        else:
            poly, group = np.asarray(v["polygon"], np.float64), "crosswalk"  # speed bumps too
        if poly.shape[-1] == 2:
            poly = np.concatenate([poly, np.zeros((len(poly), 1))], axis=1)
        feats.append((code, group, poly.astype(np.float32), ref_direction(poly).astype(np.float32)))
    return feats


def ref_to_centre(points, dirs, centre):
    """transform_to_center_coordinates: subtract x, y, z; rotate xy (and direction xy) by -heading."""
    x, y, z, h = centre
    c, s = math.cos(h), math.sin(h)
    out = np.array(points, np.float64)
    out[:, 0:3] -= (x, y, z)
    px, py = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0], out[:, 1] = c * px + s * py, -s * px + c * py
    d = np.array(dirs, np.float64)
    dx, dy = d[:, 0].copy(), d[:, 1].copy()
    d[:, 0], d[:, 1] = c * dx + s * dy, -s * dx + c * dy
    return out, d


def ref_rows(piece_pts, piece_dirs, codes, num_points):
    """One [P, 29] polyline: xyz, direction, previous xyz (the first point its own), one-hot;
    z and the previous point's z zeroed (masked_attributes z_axis, apekit's ``map_z="zero"``)."""
    row = np.zeros((num_points, 29))
    n = len(piece_pts)
    for k in range(n):
        row[k, 0:3] = piece_pts[k]
        row[k, 3:6] = piece_dirs[k]
        row[k, 6:9] = piece_pts[k - 1] if k > 0 else piece_pts[0]
        row[k, 9 + int(codes[k])] = 1.0
    row[:, 2] = 0.0
    row[:, 8] = 0.0
    return row


def ref_box_map(feats, centre, num_points, num_roads, map_range):
    """get_map_data (manually_split_lane False): per map_infos list in order, per feature, the
    runs of points inside the box, thinned by np.linspace(dtype=int), ranked by the mean distance
    of the P slots to the offset point (an empty slot counts as a point at the agent)."""
    pieces = []
    for group in ("lane", "road_line", "road_edge", "stop_sign", "crosswalk", "speed_bump"):
        for code, g, pts, dirs in feats:
            if g != group:
                continue
            local, ldir = ref_to_centre(pts, dirs, centre)
            inside = [abs(p[0] - CENTER_OFFSET[0]) < map_range and abs(p[1] - CENTER_OFFSET[1]) < map_range
                      for p in local]
            runs, cur = [], []
            for i, flag in enumerate(inside):
                if flag:
                    cur.append(i)
                elif cur:
                    runs.append(cur)
                    cur = []
            if cur:
                runs.append(cur)
            for run in runs:
                run = np.asarray(run)
                sel = run[np.linspace(0, len(run) - 1, num_points, dtype=int)] if len(run) > num_points else run
                total = sum(math.hypot(local[i, 0] - CENTER_OFFSET[0], local[i, 1] - CENTER_OFFSET[1]) for i in sel)
                total += (num_points - len(sel)) * math.hypot(*CENTER_OFFSET)
                pieces.append((total / len(sel), local[sel], ldir[sel], [code] * len(sel)))
    pieces.sort(key=lambda t: t[0])
    return [ref_rows(p, d, c, num_points) for _, p, d, c in pieces[:num_roads]], \
        [p.mean(axis=0) for _, p, _, _ in pieces[:num_roads]]


def ref_split_map(feats, centre, num_points, num_roads, break_dist=1.0):
    """get_manually_split_map_data (manually_split_lane True): all points of the map in one
    sequence, broken where consecutive points are more than break_dist apart, cut into P-point
    pieces; more than R pieces: the R whose mean xy is nearest the offset point (world frame),
    nearest first; otherwise all, in order."""
    pts = np.concatenate([f[2] for f in feats]).astype(np.float64)
    dirs = np.concatenate([f[3] for f in feats])
    codes = np.concatenate([[f[0]] * len(f[2]) for f in feats])
    polylines, cur = [], [0]
    for i in range(1, len(pts)):
        if math.hypot(pts[i, 0] - pts[i - 1, 0], pts[i, 1] - pts[i - 1, 1]) > break_dist:
            polylines.append(cur)
            cur = []
        cur.append(i)
    polylines.append(cur)
    pieces = [pl[j:j + num_points] for pl in polylines for j in range(0, len(pl), num_points)]
    if len(pieces) > num_roads:
        x, y, _, h = centre
        ax, ay = x + CENTER_OFFSET[0] * math.cos(h), y + CENTER_OFFSET[0] * math.sin(h)
        dist = [math.hypot(pts[p, 0].mean() - ax, pts[p, 1].mean() - ay) for p in pieces]
        pieces = [pieces[i] for i in np.argsort(dist, kind="stable")[:num_roads]]
    rows, centres = [], []
    for p in pieces:
        local, ldir = ref_to_centre(pts[p], dirs[p], centre)
        rows.append(ref_rows(local, ldir, codes[p], num_points))
        centres.append(local.mean(axis=0))
    return rows, centres


def ref_kalman(history, horizon):
    """estimate_kalman_filter (its constants: unit initial variances, Q 1e-5, R 1e-4)."""
    n = len(history)
    vx = sum(history[i + 1, 0] - history[i, 0] for i in range(n - 1)) / (n - 1)
    vy = sum(history[i + 1, 1] - history[i, 1] for i in range(n - 1)) / (n - 1)
    x, y, p, pv, q, r = history[0, 0], history[0, 1], 1.0, 1.0, 1e-5, 1e-4
    for k in range(n - 1):
        x, y = x + vx, y + vy
        p, pv = p + pv + q, pv + q
        gain = p / (p + r)
        x, y = x + gain * (history[k + 1, 0] - x), y + gain * (history[k + 1, 1] - y)
        p = p - gain * p
        pv = pv - pv / (pv + r) * pv
    return x + vx * horizon, y + vy * horizon


def ref_kalman_difficulty(past_xy, past_mask, fut_xy, fut_mask):
    """get_kalman_difficulty on the trailing valid history; -1 at an invalid ground-truth step
    (apekit's choice where UniTraj compares with the zeros of an invalid step)."""
    n = 0
    for m in past_mask[::-1]:
        if not m:
            break
        n += 1
    out = [-1.0, -1.0, -1.0]
    if n < 2:
        return out
    hist = past_xy[len(past_xy) - n:]
    for j, h in enumerate((20, 40, 60)):
        if h - 1 < len(fut_mask) and fut_mask[h - 1]:
            px, py = ref_kalman(hist, h)
            out[j] = math.hypot(fut_xy[h - 1, 0] - px, fut_xy[h - 1, 1] - py)
    return out


def ref_trajectory_type(fut_state, fut_mask, start_velocity):
    """get_trajectory_type + classify_track (Waymo's thresholds of the MTR era)."""
    last = max(i for i in range(len(fut_mask)) if fut_mask[i])
    end, end_v = fut_state[last, :2], fut_state[last, 2:4]
    prev = fut_state[last - 1, :2] if last > 0 else np.zeros(2)  # last == 0: apekit's choice
    heading = math.atan2(end[1] - prev[1], end[0] - prev[0])
    dx, dy = end
    max_speed = max(math.hypot(*start_velocity), math.hypot(*end_v))
    if max_speed < 2.0 and math.hypot(dx, dy) < 5.0:
        return 0
    if abs(heading) < math.pi / 6:
        if abs(dy) < 5.0:
            return 1
        return 2 if dy < 0 else 3
    if heading < -math.pi / 6 and dy < 0:
        return 4 if dx < -5.0 else 5
    if dx < -5.0:
        return 6
    return 7


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def boston_paths(shared_data):
    return sorted((shared_data / BOSTON).glob("sd_*.pkl"))


@pytest.fixture(scope="module")
def raw_scenes(boston_paths):
    return {load_pickle_safely(p)["metadata"]["scenario_id"]: load_pickle_safely(p) for p in boston_paths}


def _build(paths, cfg):
    recs = [build_scene(load_scenarionet_scenario(p), cfg) for p in paths]
    return SampleStore.from_records(recs, cfg.to_dict(), num_points=cfg.num_points_per_polyline,
                                    num_agents=cfg.max_num_agents, num_roads=cfg.max_num_roads)


def _handful(store, per_scene=3):
    """A few samples of every scene: the first two at step 20 (UniTraj's one window) and a later one."""
    picks = []
    scene, step = store.arrays["sample_scene"], store.arrays["sample_current_step"]
    for k in range(store.num_scenes):
        at20 = np.flatnonzero((scene == k) & (step == 20))[: per_scene - 1]
        later = np.flatnonzero((scene == k) & (step > 60))[:1]
        picks += at20.tolist() + later.tolist()
    return np.asarray(picks)


def _raw_centre(raw, track_id, step):
    st = raw["tracks"][track_id]["state"]
    pos = np.asarray(st["position"], np.float64)[step]
    return (pos[0], pos[1], pos[2] if len(pos) > 2 else 0.0, float(np.asarray(st["heading"]).reshape(-1)[step]))


@pytest.fixture(scope="module")
def wayformer(boston_paths):
    cfg = builder_config("unitraj-wayformer")
    store = _build(boston_paths, cfg)
    ids = _handful(store)
    return cfg, store, ids, assemble_batch(store, ids, cfg)["input_dict"]


@pytest.fixture(scope="module")
def mtr(boston_paths):
    cfg = builder_config("unitraj-mtr")
    store = _build(boston_paths, cfg)
    ids = _handful(store)
    return cfg, store, ids, assemble_batch(store, ids, cfg)["input_dict"]


_TOLERANCES = (("xyz", slice(0, 3), 2e-3), ("direction", slice(3, 6), 1e-4),
               ("previous xyz", slice(6, 9), 2e-3), ("type one-hot", slice(9, 29), 0.0))


def _row_matches(a, b):
    return all(np.abs(a[:, cols] - b[:, cols]).max() <= atol for _, cols, atol in _TOLERANCES)


def _compare_map(d, b, rows, centres, what):
    """Row i of apekit's polylines is reference row i, column by column; two polylines at the
    same distance (nuScenes has overlapping lanes) may come in either order, so a row may also
    match an unused reference row a few places away."""
    mp, mask = d["map_polylines"][b].numpy(), d["map_polylines_mask"][b].numpy()
    n = len(rows)
    assert mask.any(axis=1).sum() == n, f"{what}: {mask.any(axis=1).sum()} polylines, reference {n}"
    ref = np.stack(rows)
    centres = np.stack(centres)
    used = np.zeros(n, bool)
    swapped = 0
    for i in range(n):
        near = [j for j in [i] + [i + k for k in (-1, 1, -2, 2, -3, 3)] if 0 <= j < n and not used[j]]
        j = next((j for j in near if _row_matches(mp[i], ref[j])), None)
        if j is None:  # report the first column group that differs
            for name, cols, atol in _TOLERANCES:
                np.testing.assert_allclose(mp[i, :, cols], ref[i, :, cols], atol=atol, rtol=0,
                                           err_msg=f"{what}: polyline {i}, {name}")
        used[j] = True
        swapped += j != i
        np.testing.assert_array_equal(mask[i], ref[j, :, 9:].sum(axis=-1) > 0, err_msg=f"{what}: mask {i}")
        np.testing.assert_allclose(d["map_polylines_center"][b, i].numpy(), centres[j], atol=2e-3, rtol=0,
                                   err_msg=f"{what}: map_polylines_center {i}")
    assert swapped <= max(2, n // 50), f"{what}: {swapped} polylines out of place"
    assert not mask[n:].any() and not mp[n:].any()


# --------------------------------------------------------------------------- the map
def test_wayformer_map_is_unitrajs_box_rule_column_by_column(wayformer, raw_scenes):
    cfg, store, ids, d = wayformer
    feats = {sid: ref_map_features(raw) for sid, raw in raw_scenes.items()}
    for b, i in enumerate(ids):
        sid, tid = d["scenario_id"][b], d["center_objects_id"][b]
        centre = _raw_centre(raw_scenes[sid], tid, int(store.arrays["sample_current_step"][i]))
        rows, centres = ref_box_map(feats[sid], centre, cfg.num_points_per_polyline, cfg.max_num_roads, cfg.map_range_m)
        _compare_map(d, b, rows, centres, f"{sid}/{tid}")


def test_mtr_map_is_unitrajs_split_rule_column_by_column(mtr, raw_scenes):
    cfg, store, ids, d = mtr
    feats = {sid: ref_map_features(raw) for sid, raw in raw_scenes.items()}
    for b, i in enumerate(ids[::2]):  # the 768 nearest of ~2000 pieces: every other sample is plenty
        b *= 2
        sid, tid = d["scenario_id"][b], d["center_objects_id"][b]
        centre = _raw_centre(raw_scenes[sid], tid, int(store.arrays["sample_current_step"][i]))
        rows, centres = ref_split_map(feats[sid], centre, cfg.num_points_per_polyline, cfg.max_num_roads)
        _compare_map(d, b, rows, centres, f"{sid}/{tid}")


def test_map_statistics_move_towards_unitrajs(boston_paths):
    """UniTraj's Wayformer pipeline on these scenes (unitraj-batch.md): ~109 polylines per
    sample, median point spacing ~1 m, x from -70 to 130 m, 68% of the points ahead; apekit's
    own pieces (the presets' rule before): ~260 polylines, 0.5 m, 55% ahead."""
    def stats(cfg):
        store = _build(boston_paths, cfg)
        ids = np.flatnonzero(store.arrays["sample_current_step"] == 20)
        d = assemble_batch(store, ids, cfg)["input_dict"]
        mask, mp = d["map_polylines_mask"].numpy(), d["map_polylines"].numpy()
        x = mp[..., 0][mask]
        both = mask[..., 1:] & mask[..., :-1]
        spacing = np.linalg.norm(mp[..., 1:, :2] - mp[..., :-1, :2], axis=-1)[both]
        return mask.any(-1).sum(-1).mean(), (x > 0).mean(), np.median(spacing), x.min(), x.max()

    n_box, ahead_box, sp_box, lo, hi = stats(builder_config("unitraj-wayformer"))
    n_pieces, ahead_pieces, sp_pieces, _, _ = stats(builder_config("unitraj-wayformer", map_selection="pieces",
                                                                   map_z="keep"))
    assert 95 <= n_box <= 125 and n_pieces > 200, (n_box, n_pieces)
    assert abs(n_box - 109) < abs(n_pieces - 109)
    assert ahead_box > 0.6 and ahead_box > ahead_pieces + 0.05, (ahead_box, ahead_pieces)
    assert 0.9 <= sp_box <= 1.2 and sp_pieces == pytest.approx(0.5, abs=0.01)
    assert -70 <= lo < -60 and 120 < hi <= 130


def test_map_z_rules(boston_paths):
    """map_z: "zero" zeroes columns 2 and 8, "unitraj" only column 2 (UniTraj's leak of the
    previous point's relative z), "keep" neither; the centre keeps its z in every case."""
    path = boston_paths[:1]
    out = {}
    for z in ("zero", "unitraj", "keep"):
        cfg = builder_config("unitraj-wayformer", map_z=z)
        d = assemble_batch(_build(path, cfg), np.arange(4), cfg)["input_dict"]
        out[z] = d
    mask = out["keep"]["map_polylines_mask"]
    keep = out["keep"]["map_polylines"]
    assert keep[..., 2][mask].abs().max() > 0.1 and keep[..., 8][mask].abs().max() > 0.1  # z = -agent z
    assert not out["zero"]["map_polylines"][..., [2, 8]].any()
    assert not out["unitraj"]["map_polylines"][..., 2].any()
    assert torch.equal(out["unitraj"]["map_polylines"][..., 8], keep[..., 8])
    for z in out:
        assert torch.equal(out[z]["map_polylines_center"], out["keep"]["map_polylines_center"])


# --------------------------------------------------------------------------- the other keys
@pytest.mark.parametrize("which", ["wayformer", "mtr"])
def test_kalman_difficulty_and_trajectory_type_are_unitrajs(which, request):
    cfg, store, ids, d = request.getfixturevalue(which)
    kd = d["kalman_difficulty"].numpy()
    assert kd.dtype == np.float32
    for b in range(len(ids)):
        past = d["obj_trajs"][b, 0, :, :2].numpy().astype(np.float64)
        mask = d["obj_trajs_mask"][b, 0].numpy()
        fut = d["center_gt_trajs"][b].numpy().astype(np.float64)
        fmask = d["center_gt_trajs_mask"][b].numpy()
        np.testing.assert_allclose(kd[b], ref_kalman_difficulty(past, mask, fut, fmask), atol=2e-3, rtol=1e-4)
        start_v = d["obj_trajs"][b, 0, -1, 14 + cfg.past_len:16 + cfg.past_len].numpy().astype(np.float64)
        assert int(d["trajectory_type"][b]) == ref_trajectory_type(fut, fmask, start_v), b


def test_center_objects_type_is_numpy_and_src_is_the_raw_track(wayformer, raw_scenes):
    cfg, store, ids, d = wayformer
    cot = d["center_objects_type"]
    assert isinstance(cot, np.ndarray) and cot.dtype == np.int64 and cot.shape == (len(ids),)
    assert (cot == 1).all()  # vehicles
    types = {"VEHICLE": 1, "PEDESTRIAN": 2, "CYCLIST": 3}
    T, F = cfg.past_len, cfg.future_len
    for b, i in enumerate(ids):
        raw = raw_scenes[d["scenario_id"][b]]["tracks"][d["center_objects_id"][b]]
        assert types[raw["type"]] == cot[b]
        st, t = raw["state"], int(store.arrays["sample_current_step"][i])
        n = len(np.asarray(st["valid"]).reshape(-1))
        cols = [np.asarray(st["position"], np.float64)[:, :3]]
        cols += [np.asarray(st[k], np.float64).reshape(n, -1)[:, :1] for k in ("length", "width", "height", "heading")]
        cols += [np.asarray(st["velocity"], np.float64)[:, :2], np.asarray(st["valid"], np.float64).reshape(n, 1)]
        full = np.concatenate(cols, axis=1)  # UniTraj's obj_trajs_full columns
        window = np.zeros((T + F, 10))
        lo, hi = t - T + 1, min(t + F + 1, n)
        window[: hi - lo] = full[lo:hi]
        np.testing.assert_allclose(d["center_gt_trajs_src"][b].numpy(), window, atol=1e-3, rtol=0)


def test_numpy_center_type_through_the_dataset_and_switches(boston_paths):
    cfg = builder_config("unitraj-mtr")
    ds = SampleDataset(_build(boston_paths[:1], cfg))
    one = collate([ds[0], ds[1]])["input_dict"]["center_objects_type"]
    assert isinstance(one, np.ndarray) and one.dtype == np.int64
    for name in ("small", "paper"):
        c = builder_config(name)
        assert (c.map_selection, c.map_z, c.center_objects_type_numpy, c.kalman_difficulty,
                c.trajectory_type_rules) == ("pieces", "keep", False, "apekit", "current")
    off = cfg.replace(center_objects_type_numpy=False)
    d = assemble_batch(_build(boston_paths[:1], off), np.arange(2), off)["input_dict"]
    assert isinstance(d["center_objects_type"], torch.Tensor)
    with pytest.raises(ValueError, match="map_selection"):
        builder_config("unitraj-mtr", map_selection="nearest")


def test_split_and_box_rules_on_a_small_map():
    """Hand-checkable cases: features closer than 1 m end to start join (UniTraj breaks the
    one point sequence only at gaps), a long run is thinned by linspace, a dropped type."""
    from apekit.data.preprocess import split_polylines
    from apekit.data.schema import MapFeatures
    from apekit.data.selection import select_box_pieces

    mf = MapFeatures.from_polylines(
        ["a", "b", "c", "d"], [2, 7, 4, 18],
        [np.array([[0.0, 0.0], [10.0, 0.0]]),  # 20 points at 0.5 m (10.0 itself excluded)
         np.array([[10.2, 0.0], [10.2, 3.0]]),  # starts 0.7 m after a's last point: joined
         np.array([[0.0, 50.0], [5.0, 50.0]]),  # driveway: UniTraj has no code, left out
         np.array([[50.0, 0.0], [52.0, 0.0], [52.0, 2.0], [50.0, 0.0]])])  # crosswalk, as is
    seg = split_polylines(mf, 8, 0.5, mode="unitraj_split")
    assert seg.point_xyz.shape[0] == 20 + 6 + 4
    # a + b form one stretch of 26 points → 8, 8, 8, 2; the crosswalk's points are 2+ m apart.
    assert seg.count.tolist() == [8, 8, 8, 2, 1, 1, 1, 1]
    assert seg.point_type[seg.start[2] + 3] == 2 and seg.point_type[seg.start[2] + 4] == 7  # one piece, two types
    assert np.allclose(seg.point_dir[20], 0) and np.allclose(seg.point_dir[21], [0, 1, 0])
    assert not seg.point_xyz[:, 2].any()
    box = split_polylines(mf, 8, 0.5, mode="unitraj_box")
    assert box.count.tolist() == [20, 6, 4]  # whole features, lanes, lines, crosswalks
    cfg = builder_config("unitraj-wayformer", num_points_per_polyline=8, max_num_roads=4)
    tracks = np.zeros((1, 1, 10), np.float32)
    tracks[0, 0, 9] = 1.0  # an agent at the origin facing +x
    pieces, rows = select_box_pieces(box, tracks, np.array([0]), np.array([0]), cfg)
    idx, valid = pieces.index()
    got = {(int(s), int(n)) for s, n in zip(pieces.start, pieces.count)}
    assert got == {(0, 20), (20, 6), (26, 4)}
    lane = [i for i in range(pieces.num_segments) if pieces.start[i] == 0][0]
    assert idx[lane].tolist() == np.linspace(0, 19, 8, dtype=int).tolist() and valid[lane].all()
    assert (rows[0] >= 0).sum() == 3


def test_box_points_and_runs_at_the_box_edges():
    """The box is open (``|lx − off| < half``, ``|ly| < half``, as UniTraj's comparison); inside
    points form runs broken by an outside point, by a feature's first point and between samples."""
    from apekit.data.selection import _box_runs

    half, off = 10.0, 2.0
    xy = np.array([[0.0, 0.0], [1.0, half], [2.0, half - 1e-9], [3.0, 0.0], [off + half, 0.0],
                   [off - half + 1e-9, 0.0], [4.0, -half + 1e-9], [5.0, 1.0]])
    first = np.zeros(len(xy), bool)
    first[[0, 6]] = True  # features start at points 0 and 6
    zero, one = np.zeros(2), np.ones(2)
    ox = np.array([0.0, 0.0])
    lx, ly, run_at, run_sample, run_point = _box_runs(xy, first, ox, ox.copy(), one, zero, off, half)
    inside = [0, 2, 3, 5, 6, 7]  # 1 sits on y = half, 4 on x = off + half: outside
    assert np.array_equal(lx, np.tile(xy[inside, 0], 2)) and np.array_equal(ly, np.tile(xy[inside, 1], 2))
    # runs per sample: [0], [2, 3] (after the outside 1), [5] (after the outside 4), [6, 7] (a feature start)
    assert run_at.tolist() == [0, 1, 3, 4, 6, 7, 9, 10]
    assert run_sample.tolist() == [0] * 4 + [1] * 4 and run_point.tolist() == [0, 2, 5, 6] * 2
    # a heading of 90°: the frame turns, the world point (0, 5) lies ahead at lx = 5
    lx, ly, *_ = _box_runs(np.array([[0.0, 5.0]]), np.array([True]), np.zeros(1), np.zeros(1), np.array([0.0]),
                           np.array([1.0]), off, half)
    assert lx.tolist() == [5.0] and ly.tolist() == [0.0]
