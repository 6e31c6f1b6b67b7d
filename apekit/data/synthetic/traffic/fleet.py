"""The simulated vehicles: per-vehicle driver parameters and state, the inflow pool that feeds
the source lanes, and the settled initial speeds."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

from apekit.data.synthetic.roads import RoadNetwork, TurnKind
from apekit.data.synthetic.traffic.lanes import LaneTables, choose
from apekit.data.synthetic.traffic.leaders import Leaders, find_leaders
from apekit.data.synthetic.traffic.params import TrafficParams
from apekit.data.synthetic.traffic.placement import draw_sizes, spawn
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


@dataclass
class Fleet:
    """Every vehicle the simulation may use: those placed at the start, then the inflow pool;
    row ``n`` (the last) is a sentinel "no vehicle", far ahead of everyone.

    Driver and body parameters are fixed; ``lane`` .. ``progress`` are the state the steps
    update (lateral offset ``d`` left positive, ``d0`` its value when the current lane change
    began, ``progress`` of that change in [0, 1]).
    """

    n: int
    length: NDArrayFloat
    half: NDArrayFloat
    width: NDArrayFloat
    height: NDArrayFloat
    truck: NDArrayBool
    v0: NDArrayFloat  # desired speed
    T_h: NDArrayFloat  # IDM time headway
    s0: NDArrayFloat  # IDM minimum gap
    a_max: NDArrayFloat
    b_c: NDArrayFloat  # comfortable deceleration
    sqrt_ab: NDArrayFloat  # 2 sqrt(a_max b_c)
    lc_dur: NDArrayFloat  # lane change duration
    two_b_stop: NDArrayFloat  # stopping is possible at 1.5 x the comfortable deceleration
    lane: NDArrayInt
    s: NDArrayFloat
    nxt: NDArrayInt
    nxt2: NDArrayInt
    active: NDArrayBool
    v: NDArrayFloat
    d: NDArrayFloat
    d_rate: NDArrayFloat
    d0: NDArrayFloat
    progress: NDArrayFloat
    brake_left_s: NDArrayFloat  # seconds left of a hard-braking event (0: none)
    brake_decel: NDArrayFloat  # its deceleration


@dataclass
class Inflow:
    """Vehicles enter at the source lanes as a Poisson stream of ``inflow_veh_per_h`` per lane
    (a fraction of it on on-ramps) with a 1 s minimum headway, each waiting until there is
    ``room`` behind the last vehicle in. Pool rows are used in order from ``next_row``."""

    src: NDArrayInt
    headway: NDArrayFloat
    next_spawn: NDArrayFloat
    room: float
    next_row: int


def make_fleet(net: RoadNetwork, p: TrafficParams, lt: LaneTables, rng: np.random.Generator,
               t_start: float, span: float) -> Tuple[Fleet, Inflow]:
    """Place the initial vehicles at time ``t_start``, size the inflow pool for ``span``
    simulated seconds and draw every vehicle's body and driver parameters and its first two
    route lanes (speeds still zero)."""
    L = lt.L
    lane0, s_init, len0, truck0 = spawn(net, p, rng, t_start)
    n_init = lane0.shape[0]
    src = lt.source
    mean_headway = 3600.0 / max(p.inflow_veh_per_h, 1e-6)
    src_headway = mean_headway / np.where(net.turn[src] == TurnKind.RAMP_ON, p.ramp_inflow_fraction, 1.0)
    expected = float((span / src_headway).sum()) if src.size and p.inflow_veh_per_h > 0 else 0.0
    n_pool = int(np.ceil(1.5 * expected)) + 8 if expected > 0 else 0
    pool_len, pool_truck = draw_sizes(p, rng, n_pool)
    n = n_init + n_pool
    N = n + 1
    length = np.concatenate([len0, pool_len, [0.0]])
    truck = np.concatenate([truck0, pool_truck, [False]])
    width = np.where(truck, rng.uniform(2.4, 2.6, N), np.clip(rng.normal(1.85, 0.08, N), 1.6, 2.1))
    height = np.where(truck, rng.uniform(3.0, 4.0, N), np.clip(rng.normal(1.55, 0.12, N), 1.3, 2.0))
    v0 = np.clip(rng.normal(p.speed_mean_mps, p.speed_std_mps, N), *p.speed_range_mps)
    v0 = np.where(truck, v0 * p.truck_speed_factor, v0)
    T_h = rng.uniform(*p.time_headway_s, N)
    s0 = rng.uniform(*p.min_gap_m, N)
    a_max = rng.uniform(*p.max_accel_mps2, N) * np.where(truck, 0.6, 1.0)
    b_c = rng.uniform(*p.comfort_decel_mps2, N)
    lc_dur = rng.uniform(*p.lane_change_duration_s, N)
    inflow = Inflow(
        src=src, headway=src_headway, room=float(length[n_init:n].max(initial=0.0)) + p.min_gap_m[1] + 0.5,
        next_spawn=t_start + rng.uniform(0.0, 1.0, src.size) * (
            1.0 + rng.exponential(1.0, src.size) * np.maximum(src_headway - 1.0, 0.1)),
        next_row=n_init)
    lane = np.concatenate([lane0, np.full(n_pool + 1, L)])
    nxt = choose(lt, lane, rng.random(N))
    fleet = Fleet(
        n=n, length=length, half=0.5 * length, width=width, height=height, truck=truck, v0=v0,
        T_h=T_h, s0=s0, a_max=a_max, b_c=b_c, sqrt_ab=2.0 * np.sqrt(a_max * b_c), lc_dur=lc_dur,
        two_b_stop=3.0 * b_c, lane=lane, s=np.concatenate([s_init, np.zeros(n_pool), [1e12]]),
        nxt=nxt, nxt2=choose(lt, nxt, rng.random(N)), active=np.arange(N) < n_init,
        v=np.zeros(N), d=np.zeros(N), d_rate=np.zeros(N), d0=np.zeros(N), progress=np.ones(N),
        brake_left_s=np.zeros(N), brake_decel=np.zeros(N))
    return fleet, inflow


def initial_speeds(lt: LaneTables, f: Fleet, blocked: NDArrayBool) -> Leaders:
    """Set the starting speeds: the desired speed, capped by curvature, by the equilibrium
    speed for the gap ahead, by a stop at a lane end that is ``blocked`` (``[L + 1]``) and (a
    few passes along each queue) by what lets a vehicle stop behind its leader. Returns the
    leaders it used."""
    lane, s, half, b_c = f.lane, f.s, f.half, f.b_c
    ld = find_leaders(lt, lane, s, half, f.active, f.nxt, f.nxt2)
    room = np.maximum(ld.gap - f.s0, 0.0)
    v = np.minimum(np.minimum(f.v0, lt.v_curve[lane]), room / f.T_h)
    to_line = np.maximum(lt.length[lane] - s - half - 1.0, 0.0)
    v = np.where(blocked[lane], np.minimum(v, np.sqrt(2.0 * b_c * to_line)), v)
    for _ in range(4):
        v = np.minimum(v, np.sqrt(v[ld.ahead] ** 2 + 2.0 * b_c * room))
    v[f.n] = 0.0
    f.v = v
    return ld
