"""Named synthetic domains: which road network, traffic and sensor each one draws.

The presets are meant to differ the way real datasets differ (road layout, speeds, manoeuvre
mix, agent mix, sensor noise and how velocity is measured), so that a model trained on one is
out of distribution on another. Their values describe plausible traffic; they are not tuned to
make any predictor look good or bad. ``Preset.describe()`` lists every parameter a preset
draws.

- ``urban``: a 3-4 x 3-4 grid of signalised 4-way junctions (blocks 60-120 m, 1-2 lanes per
  direction, bike lanes, crosswalks); desired speeds N(12, 2) m/s clipped to [5, 17]; turns
  with probability 0.35 at each junction; 0.3 lane changes per vehicle-minute; 3 % trucks;
  pedestrians (8 per km of sidewalk) and cyclists (3 per km of bike lane); fixed-time
  two-phase signals, so many vehicles stand in queues; 8 s of burn-in so the recorded window
  starts with settled queues. Sensor: 0.1 m position noise, velocity from the tracker (true
  + 0.15 m/s noise), 70 m range.
- ``highway``: a 1-1.2 km divided road, curve radii >= 500 m, 2-4 lanes per direction, on-ramps
  with a merge lane and off-ramps (each with probability 0.6 per carriageway); desired speeds
  N(28, 3) m/s clipped to [20, 36]; off-ramp taken with probability 0.15; 1 lane change per
  vehicle-minute; 12 % trucks; no pedestrians. Sensor: 0.15 m position noise, velocity from
  central differences of the noisy positions, 110 m range with more dropouts at its edge.
- ``urban_lht``: ``urban`` mirrored into left-hand traffic (a right turn now crosses oncoming
  traffic), otherwise drawn exactly like ``urban``.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Dict, List, Union

from apekit.data.synthetic.roads import HighwayParams, UrbanGridParams
from apekit.data.synthetic.traffic import SensorParams, TrafficParams

RoadParams = Union[UrbanGridParams, HighwayParams]


@dataclass(frozen=True)
class Preset:
    """A synthetic domain.

    Attributes:
        name: preset name (``dataset_name`` is ``synthetic-<name>``).
        summary: one line on what the domain is.
        roads: road-network parameters (the class selects the generator).
        traffic: traffic parameters.
        sensor: observation parameters.
        left_hand_traffic: mirror the network so vehicles keep left.
        max_tracks_to_predict: at most this many tracks are marked to predict.
        predict_radius_m: tracks to predict are within this distance of the ego at the current
            step.
    """

    name: str
    summary: str
    roads: RoadParams
    traffic: TrafficParams
    sensor: SensorParams
    left_hand_traffic: bool = False
    max_tracks_to_predict: int = 8
    predict_radius_m: float = 40.0

    def describe(self) -> str:
        """Every parameter this preset draws, one per line, grouped by part."""
        network = "urban grid" if isinstance(self.roads, UrbanGridParams) else "highway"
        t = self.traffic
        lines = [f"{self.name}: {self.summary}",
                 f"  traffic side: {'left' if self.left_hand_traffic else 'right'}",
                 f"  desired speed: N({t.speed_mean_mps:g}, {t.speed_std_mps:g}) m/s clipped to "
                 f"[{t.speed_range_mps[0]:g}, {t.speed_range_mps[1]:g}] (trucks x{t.truck_speed_factor:g})",
                 f"  tracks to predict: up to {self.max_tracks_to_predict} moving vehicles "
                 f"valid over the whole window within {self.predict_radius_m:g} m of the ego",
                 f"  roads ({network}):"]
        lines += _describe_fields(self.roads)
        lines.append("  traffic:")
        lines += _describe_fields(self.traffic)
        lines.append("  sensor:")
        lines += _describe_fields(self.sensor)
        return "\n".join(lines)


#: How a ``(low, high)`` field is used where it is not a uniform draw.
_RANGE_NOTES = {
    "speed_range_mps": "desired speeds clipped to this range",
    "nodes_per_side": "integer, uniform",
    "lanes_per_direction": "integer, uniform",
    "curve_count": "integer, uniform",
}


def _fmt(name: str, value) -> str:
    if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, (int, float)) for v in value):
        return f"{value[0]:g} .. {value[1]:g} ({_RANGE_NOTES.get(name, 'uniform')})"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _describe_fields(obj) -> List[str]:
    return [f"    {f.name}: {_fmt(f.name, getattr(obj, f.name))}" for f in fields(obj)]


URBAN = Preset(
    name="urban",
    summary="signalised city grid: junctions every 60-120 m, 1-2 lanes per direction, "
    "turns, stops at red lights, pedestrians and cyclists",
    roads=UrbanGridParams(),
    traffic=TrafficParams(
        speed_mean_mps=12.0,
        speed_std_mps=2.0,
        speed_range_mps=(5.0, 17.0),
        density_veh_per_km=30.0,
        inflow_veh_per_h=550.0,
        turn_probability=0.35,
        lane_change_rate_per_min=0.3,
        time_headway_s=(1.0, 1.8),
        min_gap_m=(1.5, 3.0),
        max_accel_mps2=(1.2, 2.2),
        comfort_decel_mps2=(1.5, 2.5),
        lateral_accel_mps2=2.5,
        truck_fraction=0.03,
        left_turn_gap_s=5.0,
        pedestrians_per_km=8.0,
        cyclists_per_km=3.0,
        burn_in_s=8.0,
    ),
    sensor=SensorParams(
        position_std_m=0.1,
        ego_position_std_m=0.02,
        heading_std_rad=0.02,
        velocity_source="state",
        velocity_std_mps=0.15,
        sensor_range_m=70.0,
        dropout_at_range=0.05,
        map_radius_m=150.0,
    ),
    predict_radius_m=50.0,
)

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
        comfort_decel_mps2=(1.5, 2.5),
        lateral_accel_mps2=2.0,
        truck_fraction=0.12,
        truck_speed_factor=0.8,
        pedestrians_per_km=0.0,
        cyclists_per_km=0.0,
        burn_in_s=2.0,
    ),
    sensor=SensorParams(
        position_std_m=0.15,
        ego_position_std_m=0.02,
        heading_std_rad=0.01,
        velocity_source="finite_difference",
        velocity_std_mps=0.0,
        sensor_range_m=110.0,
        dropout_at_range=0.08,
        map_radius_m=200.0,
    ),
    predict_radius_m=60.0,
)

URBAN_LHT = Preset(
    name="urban_lht",
    summary="the urban grid mirrored into left-hand traffic (otherwise drawn as 'urban')",
    roads=URBAN.roads,
    traffic=URBAN.traffic,
    sensor=URBAN.sensor,
    left_hand_traffic=True,
    predict_radius_m=URBAN.predict_radius_m,
)

_PRESETS: Dict[str, Preset] = {p.name: p for p in (URBAN, HIGHWAY, URBAN_LHT)}


def list_presets() -> List[str]:
    """Names of the built-in presets."""
    return list(_PRESETS)


def get_preset(name: Union[str, Preset]) -> Preset:
    """The preset called ``name`` (a :class:`Preset` is returned as it is).

    Raises:
        ValueError: unknown name; the message lists the known ones.
    """
    if isinstance(name, Preset):
        return name
    try:
        return _PRESETS[str(name)]
    except KeyError:
        raise ValueError(
            f"unknown synthetic preset {name!r}; known presets: {', '.join(_PRESETS)}"
        ) from None
