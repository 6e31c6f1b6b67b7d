"""Pedestrians and cyclists: constant speed along sidewalks and bike lanes, braking to a halt
1 m before the end of their path; they do not interact with vehicles."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from apekit.data.synthetic.roads import PolylineSet
from apekit.data.synthetic.traffic.trace import AgentRows
from apekit.typing import NDArrayFloat


@dataclass(frozen=True)
class WalkerTrace(AgentRows):
    """Pedestrians or cyclists: ``[n, T, 2]`` positions, ``[n, T]`` headings, ``[n, T, 2]``
    velocities, ``[n, 3]`` sizes."""

    position_m: NDArrayFloat
    heading_rad: NDArrayFloat
    velocity_mps: NDArrayFloat
    size_m: NDArrayFloat


def simulate_walkers(paths: PolylineSet, per_km: float, speed_mps: Tuple[float, float],
                     size_m: Tuple[float, float, float], decel_mps2: float,
                     rng: np.random.Generator, times_s: NDArrayFloat,
                     standing_fraction: float = 0.0, near_m: Optional[NDArrayFloat] = None,
                     radius_m: float = np.inf) -> WalkerTrace:
    """Agents on ``paths`` at a constant speed, braking at ``decel_mps2`` to stop 1 m before
    the end of their path (closed form, all agents and steps at once).

    ``Poisson(per_km x path length)`` agents are drawn on the whole path set; with ``near_m``
    (``[T, 2]``, e.g. the ego's positions) only those that come within ``radius_m`` of it at
    the same step are returned (the draws do not depend on it).
    """
    t = np.asarray(times_s, float) - float(times_s[0])
    T = t.shape[0]
    total_km = paths.length_m.sum() / 1000.0 if paths.num_polylines else 0.0
    count = int(rng.poisson(per_km * total_km)) if total_km > 0 else 0
    k = (rng.choice(paths.num_polylines, count, p=paths.length_m / paths.length_m.sum())
         if count else np.zeros(0, np.int64))
    plen = paths.length_m[k]
    s_start = rng.uniform(1.0, np.maximum(plen - 1.0, 1.0))
    forward = rng.random(count) < 0.5
    speed = rng.uniform(*speed_mps, count) * (rng.random(count) >= standing_fraction)
    size = np.tile(np.asarray(size_m, float), (count, 1)) * rng.uniform(0.9, 1.1, (count, 1))
    if near_m is not None and count:
        # Nobody who starts farther than the radius plus the path they can cover is kept.
        start = paths.locate(k, s_start, heading=False)
        reach = radius_m + speed * t[-1] + 1.0
        dmin = np.linalg.norm(start[:, None, :] - np.asarray(near_m)[None], axis=-1).min(axis=1)
        sel = np.flatnonzero(dmin <= reach)
        k, plen, s_start, forward, speed, size = (x[sel] for x in (k, plen, s_start, forward, speed, size))
    count = k.shape[0]
    if count == 0:
        z = np.zeros((0, T))
        return WalkerTrace(np.zeros((0, T, 2)), z, np.zeros((0, T, 2)), np.zeros((0, 3)))
    room = np.maximum(np.where(forward, plen - 1.0 - s_start, s_start - 1.0), 0.0)
    # Distance travelled: constant speed, then braking so as to stop after `room` metres.
    brake_d = speed**2 / (2.0 * decel_mps2)
    cruise_d = np.maximum(room - brake_d, 0.0)
    v_b = np.sqrt(np.minimum(speed**2, 2.0 * decel_mps2 * room))  # speed when braking starts
    t_b = cruise_d / np.maximum(speed, 1e-6)
    tt = t[None, :]
    tau = np.clip(tt - t_b[:, None], 0.0, (v_b / decel_mps2)[:, None])
    cruising = tt < t_b[:, None]
    dist = np.where(cruising, speed[:, None] * tt,
                    cruise_d[:, None] + v_b[:, None] * tau - 0.5 * decel_mps2 * tau**2)
    spd = np.where(cruising, speed[:, None], np.maximum(v_b[:, None] - decel_mps2 * tau, 0.0))
    sgn = np.where(forward, 1.0, -1.0)[:, None]
    xy, h = paths.locate(np.broadcast_to(k[:, None], dist.shape), s_start[:, None] + sgn * dist)
    heading = np.where(forward[:, None], h, h + np.pi)
    heading = (heading + np.pi) % (2 * np.pi) - np.pi
    vel = spd[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    out = WalkerTrace(xy, heading, vel, size)
    if near_m is None:
        return out
    close = (np.linalg.norm(xy - np.asarray(near_m)[None], axis=-1) <= radius_m).any(axis=1)
    sel = np.flatnonzero(close)
    return WalkerTrace(xy[sel], heading[sel], vel[sel], size[sel])
