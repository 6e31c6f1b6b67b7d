"""Assembling a scenario from a simulation: the ego, the true tracks near it (vehicles, then
pedestrians and cyclists), the observed tracks, the tracks to predict and the map crop."""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np

from apekit.data.schema import DynamicMapStates, MapFeatures, ObjectType, Tracks
from apekit.data.synthetic.presets import Preset
from apekit.data.synthetic.roads import RoadNetwork
from apekit.data.synthetic.traffic import VehicleTrace, observe, simulate_walkers, vehicle_poses
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt

#: Walker kinds: (traffic rate field, network paths, speed range m/s, size m, braking m/s^2,
#: standing fraction, object type, first track id).
_WALKERS = (
    ("pedestrians_per_km", "walkways", (0.9, 1.7), (0.6, 0.6, 1.75), 1.0, 0.2,
     ObjectType.PEDESTRIAN, 100000),
    ("cyclists_per_km", "bike_lanes", (3.5, 6.5), (1.8, 0.7, 1.7), 1.5, 0.0,
     ObjectType.CYCLIST, 200000),
)


@dataclass(frozen=True)
class TrueTracks:
    """True states of every agent the sensor may see: ``[A, T, ...]`` arrays, the vehicles first
    (``vehicle_rows``: their rows in the trace), then pedestrians and cyclists."""

    position_m: NDArrayFloat
    heading_rad: NDArrayFloat
    velocity_mps: NDArrayFloat
    present: NDArrayBool
    size_m: NDArrayFloat
    object_type: NDArrayInt
    track_id: List[str]
    ego_row: int
    vehicle_rows: NDArrayInt


def pick_ego(net: RoadNetwork, trace: VehicleTrace, ci: int) -> int:
    """The ego: a car present throughout (else any vehicle present throughout, else one present
    at step ``ci``) nearest the network's focus point at step ``ci``; -1 if there is none."""
    full = trace.active.all(axis=1)
    cand = np.flatnonzero(full & ~trace.is_truck)
    if cand.size == 0:
        cand = np.flatnonzero(full)
    if cand.size == 0:
        cand = np.flatnonzero(trace.active[:, ci])
    if cand.size == 0:
        return -1
    xy_c = net.lanes.locate(trace.lane[cand, ci], trace.s_m[cand, ci], heading=False)
    return int(cand[np.argmin(np.linalg.norm(xy_c - net.focus_m, axis=1))])


def true_tracks(p: Preset, net: RoadNetwork, trace: VehicleTrace, ego: int, times: NDArrayFloat,
                dt_s: float, rng: np.random.Generator) -> TrueTracks:
    """The vehicles that may come within sensor range of the ego (checked every second, with a
    margin) and the walkers that do."""
    num_steps = times.shape[0]
    stride = max(int(round(1.0 / dt_s)), 1)
    steps = np.arange(0, num_steps, stride)
    cxy = net.lanes.locate(np.maximum(trace.lane[:, steps], 0), trace.s_m[:, steps], heading=False)
    reach = p.sensor.sensor_range_m + 40.0
    near = (np.linalg.norm(cxy - cxy[ego][None], axis=-1) <= reach) & trace.active[:, steps]
    rows = np.flatnonzero(near.any(axis=1))
    pos, heading, vel = vehicle_poses(net, trace, rows)
    ego_row = int(np.flatnonzero(rows == ego)[0])
    parts = [(pos, heading, vel, trace.active[rows],
              np.repeat(trace.size_m[rows][:, None, :], num_steps, axis=1),
              np.full(rows.shape[0], ObjectType.VEHICLE, np.int8))]
    ids = [str(int(r)) for r in rows]
    for rate, paths_name, speed, size, decel, standing, kind, id0 in _WALKERS:
        per_km, paths = getattr(p.traffic, rate), getattr(net, paths_name)
        if per_km <= 0 or paths.num_polylines == 0:
            continue
        w = simulate_walkers(paths, per_km, speed, size, decel, rng, times, standing,
                             near_m=pos[ego_row], radius_m=p.sensor.sensor_range_m)
        parts.append((w.position_m, w.heading_rad, w.velocity_mps,
                      np.ones((w.count, num_steps), bool),
                      np.repeat(w.size_m[:, None, :], num_steps, axis=1),
                      np.full(w.count, kind, np.int8)))
        ids += [str(id0 + i) for i in range(w.count)]
    pos, heading, vel, present, size, otype = (np.concatenate(x, axis=0) for x in zip(*parts))
    return TrueTracks(pos, heading, vel, present, size, otype, ids, ego_row, rows)


def observed_tracks(p: Preset, truth: TrueTracks, dt_s: float, rng: np.random.Generator
                    ) -> Tuple[Tracks, NDArrayInt, int]:
    """The sensor's view: the tracks observed at least once (and the ego), their rows in
    ``truth`` and the ego's index among them."""
    obs = observe(truth.position_m, truth.heading_rad, truth.velocity_mps, truth.present,
                  truth.ego_row, p.sensor, dt_s, rng)
    keep = obs.valid.any(axis=1)
    keep[truth.ego_row] = True
    kept = np.flatnonzero(keep)
    valid = obs.valid[kept]
    size = np.where(valid[..., None], truth.size_m[kept], 0.0)
    z = 0.5 * size[..., 2:3]
    tracks = Tracks(
        track_id=tuple(truth.track_id[i] for i in kept),
        object_type=truth.object_type[kept],
        position_m=np.concatenate([obs.position_m[kept], z], axis=-1),
        heading_rad=obs.heading_rad[kept],
        velocity_mps=obs.velocity_mps[kept],
        size_m=size,
        valid=valid,
    )
    return tracks, kept, int(np.flatnonzero(kept == truth.ego_row)[0])


def tracks_to_predict(p: Preset, truth: TrueTracks, tracks: Tracks, kept: NDArrayInt,
                      ego_idx: int, ci: int) -> NDArrayInt:
    """Up to ``max_tracks_to_predict`` vehicles other than the ego, valid at every step (or as
    ``predict_min_valid_fraction`` says), that move at least 5 m, within ``predict_radius_m``
    of the ego at step ``ci``, nearest first."""
    true_pos = truth.position_m[kept]
    moved = np.linalg.norm(true_pos[:, -1] - true_pos[:, 0], axis=-1) >= 5.0
    dist = np.linalg.norm(true_pos[:, ci] - truth.position_m[truth.ego_row, ci], axis=-1)
    valid = tracks.valid
    if p.predict_min_valid_fraction >= 1.0:
        observed = valid.all(axis=1)
    else:
        observed = valid[:, ci] & (valid.mean(axis=1) >= p.predict_min_valid_fraction)
    ok = (observed & moved & (tracks.object_type == ObjectType.VEHICLE)
          & (dist <= p.predict_radius_m))
    ok[ego_idx] = False
    cand = np.flatnonzero(ok)
    return cand[np.argsort(dist[cand], kind="stable")][: p.max_tracks_to_predict].astype(np.int64)


def map_near(net: RoadNetwork, xy, radius_m: float, times_s) -> Tuple[MapFeatures, DynamicMapStates]:
    """Map features with a point within ``radius_m`` of ``xy``, and the signal states of the
    controlled lanes among them at ``times_s`` (``[T]`` seconds on the signal clock)."""
    cropped, kept = net.map_features(xy, radius_m)
    num_steps = len(times_s)
    plan = net.signals
    if plan is None or plan.lane.size == 0:
        return cropped, DynamicMapStates.empty(num_steps)
    sel = np.flatnonzero(kept[plan.lane])  # lane rows are the first map feature ids
    lanes = plan.lane[sel]
    states = plan.states(np.asarray(times_s))[sel]
    end = net.lanes.points_m[net.lanes.offsets[lanes + 1] - 1]
    stop = np.concatenate([end, np.zeros((lanes.size, 1))], axis=1)
    return cropped, DynamicMapStates(tuple(str(int(i)) for i in lanes), states.astype(np.int8), stop)
