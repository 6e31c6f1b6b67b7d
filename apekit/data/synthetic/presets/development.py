"""Development domains: each shifts one thing relative to ``urban`` (docs/synthetic.md), for
choosing router designs on shifts other than the reported urban <-> highway ones.

- ``arterial``: road class and speed (long blocks, 2-3 lanes, desired speeds ~17 m/s);
- ``stopgo``: longitudinal dynamics (dense traffic, sudden hard braking, slow re-acceleration);
- ``junction``: junction geometry (skewed grid, 5- to 8-way junctions, curved streets, tight turns);
- ``noisy``: the sensor (heavy position / heading / velocity noise, dropped observations);
- ``rural``: a development *source* of the highway kind (one lane per direction, tight curves,
  no junctions, ~22 m/s), for "trained on open road, tested in town" without the reported domains.

Everything not named in a preset is drawn exactly as in ``urban`` (``rural`` is built from the
highway builder and lists all of its values).
"""

from __future__ import annotations

from dataclasses import replace

from apekit.data.synthetic.presets.model import Preset
from apekit.data.synthetic.presets.reported import URBAN
from apekit.data.synthetic.roads import HighwayParams
from apekit.data.synthetic.traffic import SensorParams, TrafficParams

_ROADS, _TRAFFIC, _SENSOR = URBAN.roads, URBAN.traffic, URBAN.sensor

ARTERIAL = replace(
    URBAN,
    name="arterial",
    summary="signalised arterial grid: blocks of 200-320 m, 2-3 lanes per direction, long "
    "greens on the main streets, desired speeds ~N(17, 2) m/s, few pedestrians, no bike lanes",
    roads=replace(_ROADS, nodes_per_side=(3, 3), block_length_m=(200.0, 320.0),
                  two_lane_street_probability=1.0, extra_lane_probability=0.4,
                  lane_width_m=(3.3, 3.7), bowed_street_probability=0.1, stub_length_m=150.0,
                  bike_lanes=False, signal_green_s=(45.0, 70.0), cross_green_s=(10.0, 15.0)),
    traffic=replace(_TRAFFIC, speed_mean_mps=17.0, speed_range_mps=(13.0, 21.0),
                    density_veh_per_km=10.0, inflow_veh_per_h=250.0, turn_probability=0.2,
                    lane_change_rate_per_min=0.6, truck_fraction=0.06, pedestrians_per_km=2.0,
                    cyclists_per_km=0.0),
    sensor=replace(_SENSOR, sensor_range_m=90.0, map_radius_m=180.0),
    predict_radius_m=60.0,
)
"""Faster multi-lane arterial roads with signals: what shifts is the road class and the speed
(between ``urban`` and ``highway``); junction layout, signals and the sensor model stay
urban-like."""

STOPGO = replace(
    URBAN,
    name="stopgo",
    summary="the urban grid in dense stop-and-go traffic: short headways, sudden hard braking "
    "and slow re-acceleration",
    traffic=replace(_TRAFFIC, density_veh_per_km=45.0, inflow_veh_per_h=800.0,
                    time_headway_s=(0.8, 1.3), min_gap_m=(1.0, 2.0), max_accel_mps2=(0.8, 1.4),
                    comfort_decel_mps2=(2.0, 3.0), lane_change_rate_per_min=0.6,
                    brake_event_rate_per_min=1.5),
)
"""Dense stop-and-go congestion on the urban grid: what shifts is the longitudinal dynamics
(frequent hard braking, standstills and re-acceleration); roads, speeds wanted and the sensor
are urban's."""

JUNCTION = replace(
    URBAN,
    name="junction",
    summary="the urban grid with unusual junctions: skewed crossings, 5- to 8-way junctions "
    "with diagonal streets, strongly curved streets, tight corners",
    roads=replace(_ROADS, block_length_m=(80.0, 130.0), skew_rad=(0.3, 0.6),
                  diagonal_probability=0.5, bowed_street_probability=0.6, bow_m=(6.0, 14.0),
                  junction_margin_m=(1.0, 2.5), lane_width_m=(2.9, 3.3)),
)
"""Unusual junction geometry: what shifts is the map (oblique and many-armed junctions, curved
streets, tight turns); traffic rules, speeds wanted and the sensor are urban's."""

NOISY = replace(
    URBAN,
    name="noisy",
    summary="urban traffic seen by a poor sensor: heavy position, heading and velocity noise, "
    "random dropouts and occlusions",
    sensor=replace(_SENSOR, position_std_m=0.5, ego_position_std_m=0.1, heading_std_rad=0.15,
                   velocity_std_mps=0.8, dropout_at_range=0.3, dropout_probability=0.1,
                   occlusion_rate_per_s=0.15, occlusion_s=(0.3, 1.5)),
    predict_min_valid_fraction=0.7,
)
"""Heavy sensor noise and dropped observations on urban traffic: what shifts is the
observation model only (the scenes themselves are drawn exactly as in ``urban``, but from
their own random stream)."""


RURAL = Preset(
    name="rural",
    summary="rural two-lane road: one lane per direction, narrow median, tight curves, no ramps, "
    "no junctions, desired speeds ~N(22, 3) m/s",
    roads=HighwayParams(lanes_per_direction=(1, 1), lane_width_m=(3.2, 3.5), median_width_m=(0.3, 1.0),
                        shoulder_m=1.0, min_radius_m=150.0, curve_count=(3, 6), curve_width_m=(60.0, 160.0),
                        on_ramp_probability=0.0, off_ramp_probability=0.0),
    traffic=TrafficParams(
        speed_mean_mps=22.0,
        speed_std_mps=3.0,
        speed_range_mps=(15.0, 28.0),
        density_veh_per_km=25.0,
        inflow_veh_per_h=900.0,
        turn_probability=0.0,
        lane_change_rate_per_min=0.0,
        lateral_accel_mps2=2.5,
        truck_fraction=0.10,
        truck_speed_factor=0.85,
        pedestrians_per_km=0.0,
        cyclists_per_km=0.0,
        burn_in_s=4.0,
    ),
    sensor=SensorParams(map_radius_m=200.0, sensor_range_m=160.0),
    predict_radius_m=120.0,
)
"""A development *source* of the highway kind without being the highway: a junction-free,
single-lane-per-direction curving road at speeds between ``arterial`` and ``highway``, seen
by the urban sensor. Trained on it and tested on the urban-like development domains, a model
has never seen a junction, a turn or a red light — "trained on open road, tested in town",
the shape of the reported highway → urban direction on domains that are not the reported
ones."""

DEVELOPMENT = (ARTERIAL, STOPGO, JUNCTION, NOISY, RURAL)
