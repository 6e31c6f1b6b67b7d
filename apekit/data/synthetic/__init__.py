"""Synthetic traffic domains: procedural road networks, lane-following traffic and a noisy
sensor, written as :class:`~apekit.data.schema.Scenario` objects (pure numpy).

:func:`generate_scenario` builds one scenario:

1. a road network from the preset (:mod:`~apekit.data.synthetic.roads`), mirrored for
   left-hand traffic if the preset says so;
2. traffic simulated for a burn-in period plus the recorded window
   (:mod:`~apekit.data.synthetic.traffic`), and pedestrians / cyclists;
3. the ego (SDC) track: a car on the network for the whole window, nearest the network's
   focus point (a junction approach in the city, the middle of the highway);
4. the sensor model: tracks within range of the ego, dropouts, noise, velocity;
5. ``tracks_to_predict``: up to ``max_tracks_to_predict`` vehicles other than the ego, valid at
   every step, that move at least 5 m, within ``predict_radius_m`` of the ego at the current
   step, nearest first;
6. the map features within ``map_radius_m`` of the ego at the current step, and the signal
   states of the controlled lanes among them (Waymo's lane-state codes).

Scenarios are at 10 Hz by default, 91 steps (11 past including the current one, 80 future, so
an 8 s horizon fits), ``current_index`` 10. The random stream of scenario ``index`` depends only
on ``(preset name, seed, index)``: item 17 is the same whether 20 or 2000 are generated, in
whichever process. Track z is half the object's height (a box centre on a flat road at z = 0).
Track ids are the simulator's vehicle numbers; pedestrians are numbered from 100000, cyclists
from 200000. Scenario ids are ``<preset>-<index:06d>`` for seed 0 and
``<preset>-s<seed>-<index:06d>`` otherwise; ``source`` is the reader item naming the scenario
(``synthetic:urban?seed=0&index=17&steps=91``). :func:`generate` also returns the road network
and the true vehicle states, for tests and plots.

What each preset draws: :func:`get_preset` ``(name).describe()``.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Union

import numpy as np

from apekit.data.schema import DynamicMapStates, ObjectType, Scenario, Tracks
from apekit.data.synthetic.presets import Preset, get_preset, list_presets
from apekit.data.synthetic.roads import RoadNetwork, build_network
from apekit.data.synthetic.traffic import (
    VehicleTrace,
    observe,
    simulate_vehicles,
    simulate_walkers,
    vehicle_poses,
)
from apekit.errors import NoEligibleAgentError
from apekit.typing import NDArrayInt

__all__ = [
    "GeneratedScenario",
    "Preset",
    "generate",
    "generate_scenario",
    "get_preset",
    "list_presets",
    "scenario_rng",
    "scenario_id",
    "spec_string",
]

DEFAULT_NUM_STEPS = 91
DEFAULT_CURRENT_INDEX = 10
DEFAULT_DT_S = 0.1
_PEDESTRIAN_ID0 = 100000
_CYCLIST_ID0 = 200000


def scenario_rng(preset_name: str, seed: int, index: int) -> np.random.Generator:
    """The random generator of scenario ``index`` of ``preset_name`` under ``seed``.

    Derived with :class:`numpy.random.SeedSequence` from ``seed`` and a spawn key of
    ``(crc32(preset_name), index)``: stable across processes and numpy sessions.
    """
    key = (zlib.crc32(str(preset_name).encode("utf-8")), int(index))
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=key))


def scenario_id(preset_name: str, seed: int, index: int) -> str:
    """``urban-000042`` for seed 0, ``urban-s3-000042`` for seed 3."""
    if int(seed) == 0:
        return f"{preset_name}-{int(index):06d}"
    return f"{preset_name}-s{int(seed)}-{int(index):06d}"


def spec_string(preset_name: str, seed: int, index: int, num_steps: int,
                current_index: int = DEFAULT_CURRENT_INDEX) -> str:
    """The reader item naming one scenario: ``synthetic:urban?seed=0&index=17&steps=91``
    (``&current=<i>`` appended when the current index is not the default)."""
    out = f"synthetic:{preset_name}?seed={int(seed)}&index={int(index)}&steps={int(num_steps)}"
    if int(current_index) != DEFAULT_CURRENT_INDEX:
        out += f"&current={int(current_index)}"
    return out


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, not {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, not {value}")
    return int(value)


@dataclass(frozen=True)
class GeneratedScenario:
    """A scenario with the ground truth it was generated from.

    Attributes:
        scenario: the observed, validated :class:`Scenario`.
        network: the whole road network (the scenario's map is cropped from it).
        trace: the true states of every simulated vehicle.
        vehicle_rows: ``[V]`` for the first ``V`` tracks of the scenario (its vehicles), their
            row in ``trace``; pedestrians and cyclists follow them in the tracks.
    """

    scenario: Scenario
    network: RoadNetwork
    trace: VehicleTrace
    vehicle_rows: NDArrayInt


def generate_scenario(
    preset: Union[str, Preset],
    seed: int = 0,
    index: int = 0,
    *,
    num_steps: int = DEFAULT_NUM_STEPS,
    current_index: int = DEFAULT_CURRENT_INDEX,
    dt_s: float = DEFAULT_DT_S,
) -> Scenario:
    """Generate scenario ``index`` of ``preset`` under ``seed`` (see the module docstring).

    Args:
        preset: a preset name (:func:`list_presets`) or a :class:`Preset`.
        seed: non-negative integer.
        index: non-negative integer.
        num_steps: recorded steps ``T`` (>= 2).
        current_index: the "current" step, ``0 <= current_index < num_steps``.
        dt_s: step length in seconds.
    Returns:
        A validated :class:`Scenario` with ``T`` steps.
    Raises:
        ValueError: unknown preset or bad arguments.
    """
    return generate(preset, seed, index, num_steps=num_steps, current_index=current_index,
                    dt_s=dt_s).scenario


def generate(
    preset: Union[str, Preset],
    seed: int = 0,
    index: int = 0,
    *,
    num_steps: int = DEFAULT_NUM_STEPS,
    current_index: int = DEFAULT_CURRENT_INDEX,
    dt_s: float = DEFAULT_DT_S,
) -> GeneratedScenario:
    """:func:`generate_scenario`, also returning the network and the true vehicle states."""
    p = get_preset(preset)
    seed = _check_int("seed", seed, 0)
    index = _check_int("index", index, 0)
    num_steps = _check_int("num_steps", num_steps, 2)
    current_index = _check_int("current_index", current_index, 0)
    if current_index >= num_steps:
        raise ValueError(f"current_index {current_index} must be < num_steps {num_steps}")
    if not dt_s > 0:
        raise ValueError(f"dt_s must be positive, not {dt_s!r}")
    rng = scenario_rng(p.name, seed, index)
    net = build_network(p.roads, rng)
    if p.left_hand_traffic:
        net = net.mirrored()
    t0 = -current_index * dt_s  # the current step is at t = 0 on the signal clock
    trace = simulate_vehicles(net, p.traffic, rng, num_steps, dt_s, t0)
    times = dt_s * np.arange(num_steps)

    # Ego: a car present throughout, nearest the focus point at the current step.
    ci = current_index
    full = trace.active.all(axis=1)
    cand = np.flatnonzero(full & ~trace.is_truck)
    if cand.size == 0:
        cand = np.flatnonzero(full)
    if cand.size == 0:
        cand = np.flatnonzero(trace.active[:, ci])
    if cand.size == 0:
        raise NoEligibleAgentError("no vehicle on the network to be the ego",
                                   file=spec_string(p.name, seed, index, num_steps, current_index),
                                   record=scenario_id(p.name, seed, index))
    xy_c = net.lanes.locate(trace.lane[cand, ci], trace.s_m[cand, ci], heading=False)
    ego = int(cand[np.argmin(np.linalg.norm(xy_c - net.focus_m, axis=1))])

    # Vehicles that may come within sensor range (checked every second, with a margin).
    stride = max(int(round(1.0 / dt_s)), 1)
    steps = np.arange(0, num_steps, stride)
    cxy = net.lanes.locate(np.maximum(trace.lane[:, steps], 0), trace.s_m[:, steps], heading=False)
    reach = p.sensor.sensor_range_m + 40.0
    near = (np.linalg.norm(cxy - cxy[ego][None], axis=-1) <= reach) & trace.active[:, steps]
    rows = np.flatnonzero(near.any(axis=1))
    pos, heading, vel = vehicle_poses(net, trace, rows)
    present = trace.active[rows]
    size = np.repeat(trace.size_m[rows][:, None, :], num_steps, axis=1)
    otype = np.full(rows.shape[0], ObjectType.VEHICLE, np.int8)
    ids = [str(int(r)) for r in rows]
    ego_row = int(np.flatnonzero(rows == ego)[0])

    tr = p.traffic
    walkers = [
        (net.walkways, tr.pedestrians_per_km, (0.9, 1.7), (0.6, 0.6, 1.75), 1.0, 0.2,
         ObjectType.PEDESTRIAN, _PEDESTRIAN_ID0),
        (net.bike_lanes, tr.cyclists_per_km, (3.5, 6.5), (1.8, 0.7, 1.7), 1.5, 0.0,
         ObjectType.CYCLIST, _CYCLIST_ID0),
    ]
    parts = [(pos, heading, vel, present, size, otype)]
    for paths, per_km, speed, sz, decel, standing, kind, id0 in walkers:
        if per_km <= 0 or paths.num_polylines == 0:
            continue
        w = simulate_walkers(paths, per_km, speed, sz, decel, rng, times, standing,
                             near_m=pos[ego_row], radius_m=p.sensor.sensor_range_m)
        parts.append((w.position_m, w.heading_rad, w.velocity_mps,
                      np.ones((w.count, num_steps), bool),
                      np.repeat(w.size_m[:, None, :], num_steps, axis=1),
                      np.full(w.count, kind, np.int8)))
        ids += [str(id0 + i) for i in range(w.count)]
    pos, heading, vel, present, size, otype = (np.concatenate(x, axis=0) for x in zip(*parts))

    obs = observe(pos, heading, vel, present, ego_row, p.sensor, dt_s, rng)
    keep = obs.valid.any(axis=1)
    keep[ego_row] = True
    kept = np.flatnonzero(keep)
    ego_idx = int(np.flatnonzero(kept == ego_row)[0])
    valid = obs.valid[kept]
    size = np.where(valid[..., None], size[kept], 0.0)
    z = 0.5 * size[..., 2:3]
    tracks = Tracks(
        track_id=tuple(ids[i] for i in kept),
        object_type=otype[kept],
        position_m=np.concatenate([obs.position_m[kept], z], axis=-1),
        heading_rad=obs.heading_rad[kept],
        velocity_mps=obs.velocity_mps[kept],
        size_m=size,
        valid=valid,
    )

    # Tracks to predict.
    ego_xy = pos[ego_row, ci]
    true_pos = pos[kept]
    moved = np.linalg.norm(true_pos[:, -1] - true_pos[:, 0], axis=-1) >= 5.0
    dist = np.linalg.norm(true_pos[:, ci] - ego_xy, axis=-1)
    ok = (valid.all(axis=1) & moved & (otype[kept] == ObjectType.VEHICLE)
          & (dist <= p.predict_radius_m))
    ok[ego_idx] = False
    cand = np.flatnonzero(ok)
    to_predict = cand[np.argsort(dist[cand], kind="stable")][: p.max_tracks_to_predict]

    map_features, dyn = _map_near(net, ego_xy, p.sensor.map_radius_m, times + t0)
    scenario = Scenario(
        scenario_id=scenario_id(p.name, seed, index),
        dataset_name=f"synthetic-{p.name}",
        timestamps_s=times,
        current_index=current_index,
        tracks=tracks,
        map_features=map_features,
        dynamic_map_states=dyn,
        tracks_to_predict=to_predict.astype(np.int64),
        sdc_index=ego_idx,
        map_center_m=np.zeros(3),
        source=spec_string(p.name, seed, index, num_steps, current_index),
    ).validate()
    n_veh = int((kept < rows.shape[0]).sum())
    return GeneratedScenario(scenario, net, trace, rows[kept[:n_veh]])


def _map_near(net: RoadNetwork, xy, radius_m: float, times_s):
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
