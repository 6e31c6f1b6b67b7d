"""The reported domains: ``urban``, ``highway`` and ``urban_lht`` (docs/synthetic.md).

Each preset lists only the values that differ from the parameter classes' defaults
(:class:`SensorParams` defaults are exactly the urban sensor); ``Preset.describe()`` prints
every value a preset draws.
"""

from __future__ import annotations

from dataclasses import replace

from apekit.data.synthetic.presets.model import Preset
from apekit.data.synthetic.roads import HighwayParams, UrbanGridParams
from apekit.data.synthetic.traffic import SensorParams, TrafficParams

URBAN = Preset(
    name="urban",
    summary="signalised city grid: junctions every 60-120 m, 1-2 lanes per direction, "
    "turns, stops at red lights, pedestrians and cyclists",
    roads=UrbanGridParams(),
    traffic=TrafficParams(
        speed_mean_mps=12.0,
        speed_range_mps=(5.0, 17.0),
        inflow_veh_per_h=550.0,
        truck_fraction=0.03,
        pedestrians_per_km=8.0,
        cyclists_per_km=3.0,
        burn_in_s=8.0,
    ),
    sensor=SensorParams(),
    predict_radius_m=50.0,
)
"""Signalised city grid (desired speeds N(12, 2) m/s in [5, 17]); the reference domain."""

HIGHWAY = Preset(
    name="highway",
    summary="divided, gently curving highway: 2-4 lanes per direction, on/off ramps, "
    "lane changes, trucks",
    roads=HighwayParams(),
    traffic=TrafficParams(
        speed_mean_mps=28.0,
        speed_std_mps=3.0,
        speed_range_mps=(20.0, 36.0),
        density_veh_per_km=18.0,
        inflow_veh_per_h=1400.0,
        turn_probability=0.15,
        lane_change_rate_per_min=1.0,
        time_headway_s=(0.9, 1.6),
        min_gap_m=(2.0, 3.5),
        max_accel_mps2=(1.0, 1.8),
        lateral_accel_mps2=2.0,
        truck_fraction=0.12,
        truck_speed_factor=0.8,
    ),
    sensor=SensorParams(
        position_std_m=0.15,
        heading_std_rad=0.01,
        velocity_source="finite_difference",
        velocity_std_mps=0.0,
        sensor_range_m=110.0,
        dropout_at_range=0.08,
        map_radius_m=200.0,
    ),
    predict_radius_m=60.0,
)
"""Divided highway with ramps (desired speeds N(28, 3) m/s in [20, 36], finite-difference
velocities)."""

URBAN_LHT = replace(
    URBAN,
    name="urban_lht",
    summary="the urban grid mirrored into left-hand traffic (otherwise drawn as 'urban')",
    left_hand_traffic=True,
)
"""``urban`` mirrored into left-hand traffic; everything else drawn exactly as ``urban``."""
