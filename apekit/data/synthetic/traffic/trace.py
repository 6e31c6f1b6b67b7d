"""Simulated ground truth: vehicle states along lanes (:class:`VehicleTrace`), their world-frame
poses, and the common row count of every trace."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Tuple

import numpy as np

from apekit.data.synthetic.roads import RoadNetwork
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


class AgentRows:
    """Mixin for trace dataclasses whose fields all have one row per agent."""

    @property
    def count(self) -> int:
        """Number of agents (rows of the first field)."""
        return int(getattr(self, fields(self)[0].name).shape[0])


@dataclass(frozen=True)
class VehicleTrace(AgentRows):
    """True vehicle states over ``T`` steps for ``N`` vehicles.

    Attributes:
        lane: ``[N, T]`` lane row, ``-1`` where not ``active``.
        s_m: ``[N, T]`` arc length along the lane, metres.
        offset_m: ``[N, T]`` lateral offset from the lane centre, metres, left positive.
        offset_rate_mps: ``[N, T]`` its time derivative.
        speed_mps: ``[N, T]`` speed along the lane.
        active: ``[N, T]`` the vehicle is on the network.
        changing_lane: ``[N, T]`` a lane change is in progress.
        size_m: ``[N, 3]`` length, width, height.
        is_truck: ``[N]``.
    """

    lane: NDArrayInt
    s_m: NDArrayFloat
    offset_m: NDArrayFloat
    offset_rate_mps: NDArrayFloat
    speed_mps: NDArrayFloat
    active: NDArrayBool
    changing_lane: NDArrayBool
    size_m: NDArrayFloat
    is_truck: NDArrayBool

    @property
    def num_vehicles(self) -> int:
        return self.count


def vehicle_poses(net: RoadNetwork, trace: VehicleTrace, rows: NDArrayInt
                  ) -> Tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """World-frame poses of the vehicles ``rows`` (``[n]``) at every step of ``trace``.

    Returns:
        position ``[n, T, 2]`` metres, heading ``[n, T]`` radians, velocity ``[n, T, 2]`` m/s.
        Values where the vehicle is not active are meaningless.
    """
    lane = np.maximum(trace.lane[rows], 0)
    s = trace.s_m[rows]
    d = trace.offset_m[rows]
    dr = trace.offset_rate_mps[rows]
    v = trace.speed_mps[rows]
    xy, h = net.lanes.locate(lane, s)
    c, sn = np.cos(h), np.sin(h)
    pos = xy + d[..., None] * np.stack([-sn, c], axis=-1)
    heading = h + np.arctan2(dr, np.maximum(v, 1.0))
    vel = np.stack([v * c - dr * sn, v * sn + dr * c], axis=-1)
    return pos, heading, vel
