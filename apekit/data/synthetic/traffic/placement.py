"""Initial vehicles: free flow on the road lanes plus the queues waiting at red lights, and the
vehicle length / truck draws shared with the inflow pool."""

from __future__ import annotations

from typing import Tuple

import numpy as np

from apekit.data.synthetic.roads import RoadNetwork, TurnKind
from apekit.data.synthetic.traffic.params import TrafficParams


def spacing(p: TrafficParams) -> Tuple[float, float]:
    """Centre-to-centre mean spacing and the smallest bumper gap vehicles are placed at.

    The smallest gap is a standstill gap plus about half a second at the mean desired speed, so
    no one starts in an emergency; the rest of the spacing is exponential.
    """
    return 1000.0 / max(p.density_veh_per_km, 1e-3), 3.0 + 0.6 * p.speed_mean_mps


def draw_sizes(p: TrafficParams, rng: np.random.Generator, shape):
    """Vehicle lengths (cars ~N(4.6, 0.35) m, trucks 8-16 m) and which ones are trucks."""
    truck = rng.random(shape) < p.truck_fraction
    length = np.where(truck, rng.uniform(8.0, 16.0, shape),
                      np.clip(rng.normal(4.6, 0.35, shape), 3.6, 5.6))
    return length, truck


def spawn(net: RoadNetwork, p: TrafficParams, rng: np.random.Generator, t0_s: float):
    """Initial vehicles on the non-junction lanes: lanes, arc positions, lengths, trucks.

    Free flow at ``density_veh_per_km``; lanes held at a red light start with the queue that
    built up since their green ended (Poisson(inflow x red time) vehicles nose to tail at the
    stop line, replacing the free-flow draws over that stretch).
    """
    road = np.flatnonzero(~net.is_junction & (net.turn != TurnKind.RAMP_OFF))
    lengths = net.lanes.length_m[road]
    mean_gap, min_bumper = spacing(p)
    kmax = int(np.ceil(lengths.max() / (4.6 + min_bumper))) + 1
    shape = (road.shape[0], kmax)
    length, truck = draw_sizes(p, rng, shape)
    prev = np.concatenate([np.zeros((shape[0], 1)), length[:, :-1]], axis=1)
    gaps = (min_bumper * rng.uniform(1.0, 1.3, shape)
            + rng.exponential(max(mean_gap - 4.6 - min_bumper, 1.0), shape))
    pos = np.cumsum(0.5 * (length + prev) + gaps, axis=1) - rng.uniform(0.0, mean_gap, (shape[0], 1))
    # Keep half the minimum gap free at both lane ends so vehicles on consecutive lanes do
    # not start on top of each other.
    margin = 0.5 * length + 0.5 * min_bumper
    keep = (pos > margin) & (pos < lengths[:, None] - margin)
    if net.signals is not None and net.signals.lane.size:
        _queue_at_signals(net, p, rng, road, lengths, length, margin, t0_s, pos, keep)
    lane = np.broadcast_to(road[:, None], shape)[keep]
    return lane, pos[keep], length[keep], truck[keep]


def _queue_at_signals(net: RoadNetwork, p: TrafficParams, rng: np.random.Generator, road,
                      lengths, length, margin, t0_s: float, pos, keep) -> None:
    """Replace the free-flow draws of the lanes held at a red light by their queue (in place:
    ``pos`` and ``keep`` are ``[road lanes, kmax]``)."""
    kmax = pos.shape[1]
    at = np.full(net.num_lanes, -1, np.int64)
    at[road] = np.arange(road.shape[0])
    row = at[net.signals.lane]
    row = row[row >= 0]
    arrivals = p.inflow_veh_per_h / 3600.0
    red = net.signals.red_elapsed_s(t0_s)[at[net.signals.lane] >= 0]
    q = np.minimum(rng.poisson(arrivals * red), kmax)
    queued = np.arange(kmax)[None, :] < q[:, None]  # [C, kmax]
    pitch = length[row] + rng.uniform(*p.min_gap_m, (row.size, kmax))
    back = lengths[row][:, None] - 1.0 - np.cumsum(pitch, axis=1) + pitch - 0.5 * length[row]
    pos[row] = np.where(queued, back, pos[row])
    tail = np.where(q > 0, back[np.arange(row.size), np.maximum(q - 1, 0)], np.inf)
    keep[row] = np.where(queued, back > margin[row],
                         keep[row] & (pos[row] < tail[:, None] - 10.0 - margin[row]))
