"""The :class:`Preset` of a synthetic domain: which road network, traffic and sensor it draws,
and its one-parameter-per-line description."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import List, Union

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
        predict_min_valid_fraction: tracks to predict are observed at every step (1.0), else
            at the current step and at least this fraction of all steps (for lossy sensors).
    """

    name: str
    summary: str
    roads: RoadParams
    traffic: TrafficParams
    sensor: SensorParams
    left_hand_traffic: bool = False
    max_tracks_to_predict: int = 8
    predict_radius_m: float = 40.0
    predict_min_valid_fraction: float = 1.0

    def describe(self) -> str:
        """Every parameter this preset draws, one per line, grouped by part."""
        network = "urban grid" if isinstance(self.roads, UrbanGridParams) else "highway"
        t = self.traffic
        lines = [f"{self.name}: {self.summary}",
                 f"  traffic side: {'left' if self.left_hand_traffic else 'right'}",
                 f"  desired speed: N({t.speed_mean_mps:g}, {t.speed_std_mps:g}) m/s clipped to "
                 f"[{t.speed_range_mps[0]:g}, {t.speed_range_mps[1]:g}] (trucks x{t.truck_speed_factor:g})",
                 f"  tracks to predict: up to {self.max_tracks_to_predict} moving vehicles "
                 f"{self._validity()} within {self.predict_radius_m:g} m of the ego",
                 f"  roads ({network}):"]
        lines += _describe_fields(self.roads)
        lines.append("  traffic:")
        lines += _describe_fields(self.traffic)
        lines.append("  sensor:")
        lines += _describe_fields(self.sensor)
        return "\n".join(lines)

    def _validity(self) -> str:
        if self.predict_min_valid_fraction >= 1.0:
            return "valid over the whole window"
        return (f"valid at the current step and at least {self.predict_min_valid_fraction:.0%} "
                "of the window")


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

