"""Generating one scenario of a preset: :func:`generate_scenario` and :func:`generate` (which
also returns the road network and the true vehicle states); docs/synthetic.md has the steps."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Union

import numpy as np

from apekit.data.schema import Scenario
from apekit.data.synthetic.ids import (
    DEFAULT_CURRENT_INDEX,
    DEFAULT_DT_S,
    DEFAULT_NUM_STEPS,
    scenario_id,
    scenario_rng,
    spec_string,
)
from apekit.data.synthetic.presets import Preset, get_preset
from apekit.data.synthetic.roads import RoadNetwork, build_network
from apekit.data.synthetic.scene import (
    map_near,
    observed_tracks,
    pick_ego,
    tracks_to_predict,
    true_tracks,
)
from apekit.data.synthetic.traffic import VehicleTrace, simulate_vehicles
from apekit.errors import NoEligibleAgentError
from apekit.typing import NDArrayInt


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


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, not {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, not {value}")
    return int(value)


def generate_scenario(preset: Union[str, Preset], seed: int = 0, index: int = 0,
                      **window) -> Scenario:
    """Generate scenario ``index`` of ``preset`` under ``seed``.

    Args:
        preset: a preset name (:func:`~apekit.data.synthetic.list_presets`) or a :class:`Preset`.
        seed: non-negative integer.
        index: non-negative integer.
        **window: keyword-only ``num_steps`` (recorded steps ``T`` >= 2, default 91),
            ``current_index`` (``0 <= current_index < num_steps``, default 10) and ``dt_s``
            (step length in seconds, default 0.1), as in :func:`generate`.
    Returns:
        A validated :class:`Scenario` with ``T`` steps.
    Raises:
        ValueError: unknown preset or bad arguments.
    """
    return generate(preset, seed, index, **window).scenario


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
    ci = _check_int("current_index", current_index, 0)
    if ci >= num_steps:
        raise ValueError(f"current_index {ci} must be < num_steps {num_steps}")
    if not dt_s > 0:
        raise ValueError(f"dt_s must be positive, not {dt_s!r}")
    source = spec_string(p.name, seed, index, num_steps, ci)
    rng = scenario_rng(p.name, seed, index)
    net = build_network(p.roads, rng)
    if p.left_hand_traffic:
        net = net.mirrored()
    t0 = -ci * dt_s  # the current step is at t = 0 on the signal clock
    trace = simulate_vehicles(net, p.traffic, rng, num_steps, dt_s, t0)
    times = dt_s * np.arange(num_steps)
    ego = pick_ego(net, trace, ci)
    if ego < 0:
        raise NoEligibleAgentError("no vehicle on the network to be the ego", file=source,
                                   record=scenario_id(p.name, seed, index))
    truth = true_tracks(p, net, trace, ego, times, dt_s, rng)
    tracks, kept, ego_idx = observed_tracks(p, truth, dt_s, rng)
    map_features, dyn = map_near(net, truth.position_m[truth.ego_row, ci], p.sensor.map_radius_m,
                                 times + t0)
    scenario = Scenario(
        scenario_id=scenario_id(p.name, seed, index),
        dataset_name=f"synthetic-{p.name}",
        timestamps_s=times,
        current_index=ci,
        tracks=tracks,
        map_features=map_features,
        dynamic_map_states=dyn,
        tracks_to_predict=tracks_to_predict(p, truth, tracks, kept, ego_idx, ci),
        sdc_index=ego_idx,
        map_center_m=np.zeros(3),
        source=source,
    ).validate()
    n_veh = int((kept < truth.vehicle_rows.shape[0]).sum())
    return GeneratedScenario(scenario, net, trace, truth.vehicle_rows[kept[:n_veh]])
