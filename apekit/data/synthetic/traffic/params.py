"""What the vehicle simulation draws (:class:`TrafficParams`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple


@dataclass(frozen=True)
class TrafficParams:
    """What the traffic simulation draws. Speeds in m/s, ranges sampled uniformly per vehicle.

    Attributes:
        speed_mean_mps, speed_std_mps: normal distribution of desired speeds (cars).
        speed_range_mps: desired speeds are clipped to this range.
        density_veh_per_km: initial vehicles per km of (non-junction) lane.
        inflow_veh_per_h: vehicles entering per hour at each lane where the network begins
            (red lights also start with the queue this flow builds up over their red time).
        ramp_inflow_fraction: an on-ramp's inflow relative to a main lane's.
        turn_probability: chance of taking a turning successor at a fork.
        lane_change_rate_per_min: discretionary lane changes per vehicle-minute.
        lane_change_duration_s: duration of the lateral move.
        time_headway_s, min_gap_m, max_accel_mps2, comfort_decel_mps2: IDM parameters.
        max_decel_mps2: hard limit of any deceleration.
        lateral_accel_mps2: curve speed limit ``sqrt(a_lat / curvature)``.
        truck_fraction: share of trucks (8-16 m long, slower, weaker acceleration).
        truck_speed_factor: trucks' desired speed relative to a car's draw.
        left_turn_gap_s: gap to oncoming traffic a permissive left turn accepts.
        pedestrians_per_km, cyclists_per_km: per km of sidewalk / bike lane.
        burn_in_s: simulated before the first recorded step, so traffic is settled.
        brake_event_rate_per_min: sudden hard-braking events per vehicle-minute (a driver
            reacting to something off the map); 0: none, and nothing is drawn.
        brake_event_decel_mps2, brake_event_s: deceleration and duration of each event;
            afterwards the driver re-accelerates as the IDM says.
    """

    speed_mean_mps: float = 11.0
    speed_std_mps: float = 2.0
    speed_range_mps: Tuple[float, float] = (4.0, 20.0)
    density_veh_per_km: float = 30.0
    inflow_veh_per_h: float = 500.0
    ramp_inflow_fraction: float = 0.3
    turn_probability: float = 0.35
    lane_change_rate_per_min: float = 0.3
    lane_change_duration_s: Tuple[float, float] = (3.0, 4.0)
    time_headway_s: Tuple[float, float] = (1.0, 1.8)
    min_gap_m: Tuple[float, float] = (1.5, 3.0)
    max_accel_mps2: Tuple[float, float] = (1.2, 2.2)
    comfort_decel_mps2: Tuple[float, float] = (1.5, 2.5)
    max_decel_mps2: float = 8.0
    lateral_accel_mps2: float = 2.5
    truck_fraction: float = 0.0
    truck_speed_factor: float = 0.85
    left_turn_gap_s: float = 5.0
    pedestrians_per_km: float = 0.0
    cyclists_per_km: float = 0.0
    burn_in_s: float = 2.0
    brake_event_rate_per_min: float = 0.0
    brake_event_decel_mps2: Tuple[float, float] = (3.5, 6.0)
    brake_event_s: Tuple[float, float] = (1.0, 2.5)

