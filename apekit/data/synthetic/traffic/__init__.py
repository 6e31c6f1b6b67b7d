"""Lane-following traffic on a :class:`~apekit.data.synthetic.roads.RoadNetwork` and its
observation by a noisy sensor; metres, seconds, m/s throughout.

- :func:`simulate_vehicles` (:mod:`.simulation`): IDM car following, signals, permissive turns,
  merging, lane changes, inflow at the network's entries;
- :func:`simulate_walkers` (:mod:`.walkers`): pedestrians and cyclists on their paths;
- :func:`observe` (:mod:`.sensor`): range, dropouts, noise and velocity estimation.

docs/synthetic.md describes the model and its known simplifications.
"""

from __future__ import annotations

from apekit.data.synthetic.traffic.params import TrafficParams
from apekit.data.synthetic.traffic.sensor import Observation, SensorParams, observe
from apekit.data.synthetic.traffic.simulation import simulate_vehicles
from apekit.data.synthetic.traffic.trace import VehicleTrace, vehicle_poses
from apekit.data.synthetic.traffic.walkers import WalkerTrace, simulate_walkers

__all__ = [
    "Observation",
    "SensorParams",
    "TrafficParams",
    "VehicleTrace",
    "WalkerTrace",
    "observe",
    "simulate_vehicles",
    "simulate_walkers",
    "vehicle_poses",
]
