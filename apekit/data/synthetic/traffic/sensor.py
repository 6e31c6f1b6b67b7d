"""The sensor model: range, dropouts (distance-dependent, random, occlusion runs), Gaussian
noise on positions and headings, and velocity from the tracker or from finite differences of
the noisy positions."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

from apekit.typing import NDArrayBool, NDArrayFloat


@dataclass(frozen=True)
class SensorParams:
    """How the ego vehicle's perception sees the scene.

    Attributes:
        position_std_m: Gaussian noise on x and y of other tracks.
        ego_position_std_m: Gaussian noise on the ego's own x, y (localisation).
        heading_std_rad: Gaussian noise on headings.
        velocity_source: ``"finite_difference"`` (central differences of the noisy positions,
            one-sided at the ends of a valid run) or ``"state"`` (true velocity plus noise).
        velocity_std_mps: noise of ``"state"`` velocities.
        sensor_range_m: tracks farther than this from the ego are not observed.
        dropout_at_range: probability that an observation is missing at the edge of the range,
            falling off with the fourth power of the distance (0 at the ego).
        map_radius_m: map features with a point within this distance of the ego at the current
            step are kept.
        dropout_probability: probability that any one observation of another track is
            missing, independently of distance (0: none, and nothing drawn).
        occlusion_rate_per_s: per track and second, rate at which an occlusion starts that
            hides the track for a duration drawn from ``occlusion_s`` (0: none, nothing drawn).
    """

    position_std_m: float = 0.1
    ego_position_std_m: float = 0.02
    heading_std_rad: float = 0.02
    velocity_source: str = "state"
    velocity_std_mps: float = 0.15
    sensor_range_m: float = 70.0
    dropout_at_range: float = 0.05
    map_radius_m: float = 150.0
    dropout_probability: float = 0.0
    occlusion_rate_per_s: float = 0.0
    occlusion_s: Tuple[float, float] = (0.3, 1.5)

    def __post_init__(self) -> None:
        if self.velocity_source not in ("finite_difference", "state"):
            raise ValueError(
                f"velocity_source must be 'finite_difference' or 'state', not {self.velocity_source!r}")


@dataclass(frozen=True)
class Observation:
    """Observed tracks: ``[A, T, 2]`` positions, ``[A, T]`` headings, ``[A, T, 2]``
    velocities and ``[A, T]`` validity (values zero where invalid)."""

    position_m: NDArrayFloat
    heading_rad: NDArrayFloat
    velocity_mps: NDArrayFloat
    valid: NDArrayBool


def observe(position_m: NDArrayFloat, heading_rad: NDArrayFloat, velocity_mps: NDArrayFloat,
            present: NDArrayBool, ego_row: int, sensor: SensorParams, dt_s: float,
            rng: np.random.Generator) -> Observation:
    """Apply the sensor model to true tracks.

    Args:
        position_m: ``[A, T, 2]`` true positions; heading_rad ``[A, T]``; velocity_mps
            ``[A, T, 2]``; present ``[A, T]`` the object exists (on the network).
        ego_row: row of the ego vehicle (always observed where present, with its own noise).
    """
    a, t = present.shape
    dist = np.linalg.norm(position_m - position_m[ego_row][None], axis=-1)
    valid = present & (dist <= sensor.sensor_range_m)
    p_drop = sensor.dropout_at_range * np.clip(dist / sensor.sensor_range_m, 0.0, 1.0) ** 4
    valid &= rng.random((a, t)) >= p_drop
    if sensor.dropout_probability > 0:
        valid &= rng.random((a, t)) >= sensor.dropout_probability
    if sensor.occlusion_rate_per_s > 0:
        valid &= ~_occlusions(a, t, sensor, dt_s, rng)
    valid[ego_row] = present[ego_row]
    std = np.full((a, 1, 1), sensor.position_std_m)
    std[ego_row] = sensor.ego_position_std_m
    pos = position_m + rng.normal(0.0, 1.0, (a, t, 2)) * std
    heading = heading_rad + rng.normal(0.0, sensor.heading_std_rad, (a, t))
    heading = (heading + np.pi) % (2 * np.pi) - np.pi
    if sensor.velocity_source == "state":
        vel = velocity_mps + rng.normal(0.0, sensor.velocity_std_mps, (a, t, 2))
    else:
        vel = _finite_difference_velocity(pos, valid, velocity_mps, dt_s)
    pos = np.where(valid[..., None], pos, 0.0)
    vel = np.where(valid[..., None], vel, 0.0)
    heading = np.where(valid, heading, 0.0)
    return Observation(pos, heading, vel, valid)


def _finite_difference_velocity(pos: NDArrayFloat, valid: NDArrayBool, fallback: NDArrayFloat,
                                dt_s: float) -> NDArrayFloat:
    """Central differences where both neighbours are valid, one-sided where one is, else
    ``fallback`` (an isolated observation has no neighbour to difference with)."""
    prev_ok = np.zeros_like(valid)
    next_ok = np.zeros_like(valid)
    prev_ok[:, 1:] = valid[:, :-1] & valid[:, 1:]
    next_ok[:, :-1] = valid[:, 1:] & valid[:, :-1]
    fwd = np.zeros_like(pos)
    bwd = np.zeros_like(pos)
    fwd[:, :-1] = (pos[:, 1:] - pos[:, :-1]) / dt_s
    bwd[:, 1:] = (pos[:, 1:] - pos[:, :-1]) / dt_s
    both = (prev_ok & next_ok)[..., None]
    vel = np.where(both, 0.5 * (fwd + bwd),
                   np.where(next_ok[..., None], fwd, np.where(prev_ok[..., None], bwd, fallback)))
    return vel


def _occlusions(a: int, t: int, sensor: SensorParams, dt_s: float, rng: np.random.Generator
                ) -> NDArrayBool:
    """``[a, t]`` steps hidden by occlusions: each starts at a step with probability
    ``occlusion_rate_per_s * dt_s`` and lasts ``occlusion_s`` (uniform) seconds."""
    start = rng.random((a, t)) < sensor.occlusion_rate_per_s * dt_s
    steps = np.ceil(rng.uniform(*sensor.occlusion_s, (a, t)) / dt_s).astype(np.int64)
    rows, cols = np.nonzero(start)
    change = np.zeros((a, t + 1), np.int64)
    np.add.at(change, (rows, cols), 1)
    np.add.at(change, (rows, np.minimum(cols + steps[rows, cols], t)), -1)
    return np.cumsum(change[:, :t], axis=1) > 0
