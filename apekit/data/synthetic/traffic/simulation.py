"""The vehicle simulation loop (:func:`simulate_vehicles`) and the recording of its states;
docs/synthetic.md describes the traffic model."""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from apekit.data.synthetic.roads import RoadNetwork, SignalState
from apekit.data.synthetic.traffic.control import Command, brake_events, longitudinal
from apekit.data.synthetic.traffic.fleet import Fleet, Inflow, initial_speeds, make_fleet
from apekit.data.synthetic.traffic.inflow import enter
from apekit.data.synthetic.traffic.lane_change import advance_lanes, advance_lateral, change_lanes
from apekit.data.synthetic.traffic.lanes import LaneTables, lane_tables
from apekit.data.synthetic.traffic.leaders import Leaders, find_leaders
from apekit.data.synthetic.traffic.params import TrafficParams
from apekit.data.synthetic.traffic.trace import VehicleTrace
from apekit.typing import NDArrayBool, NDArrayFloat


def simulate_vehicles(net: RoadNetwork, p: TrafficParams, rng: np.random.Generator,
                      num_steps: int, dt_s: float = 0.1, t0_s: float = 0.0,
                      substeps: int = 3, burn_in_step_s: float = 0.8) -> VehicleTrace:
    """Simulate traffic and record ``num_steps`` states ``dt_s`` apart, the first at ``t0_s``.

    Vehicles are placed ``p.burn_in_s`` seconds before ``t0_s`` and simulated in steps of at
    most ``burn_in_step_s`` until ``t0_s``, so the recorded traffic is settled. Over the recorded
    window the dynamics advance in steps of ``substeps * dt_s`` (0.3 s by default; IDM with a
    ballistic update is accurate at such steps) and the states in between are the exact
    interpolation of those constant-acceleration steps along the lane (lateral offsets
    linearly).

    Returns the :class:`VehicleTrace` of every vehicle that was on the network or could enter
    it (the inflow pool); ``active`` says when each one is on it.
    """
    lt = lane_tables(net, p)
    n_rec = (num_steps - 1 + substeps - 1) // substeps + 1  # recorded sim states
    n_burn = int(np.ceil(max(p.burn_in_s, 0.0) / burn_in_step_s - 1e-9))
    t_start = t0_s - max(p.burn_in_s, 0.0)
    times = np.concatenate([t_start + (t0_s - t_start) * np.arange(n_burn) / max(n_burn, 1),
                            t0_s + dt_s * substeps * np.arange(n_rec)])
    steps = np.diff(times)
    blocked, green = _lane_end_masks(net, lt, times)
    f, inflow = make_fleet(net, p, lt, rng, t_start, times[-1] - times[0])
    ld = initial_speeds(lt, f, blocked[0])
    rec = _Recorder(n_rec * substeps, f.n + 1, substeps)
    rate_lc = p.lane_change_rate_per_min / 60.0 * 2.0  # per s; each direction every other step
    for k in range(times.shape[0]):
        r = (k - n_burn) * substeps if k >= n_burn else None
        if r is not None:
            rec.state(r, f)
        if k == times.shape[0] - 1:
            break
        if k > 0:
            ld = find_leaders(lt, f.lane, f.s, f.half, f.active, f.nxt, f.nxt2)
        cmd = longitudinal(p, lt, f, ld, blocked[k], green[k])
        if p.brake_event_rate_per_min > 0:
            brake_events(p, f, cmd, steps[k], rng)
        _move(k, steps[k], net, lt, f, ld, cmd, rec, r, rate_lc, rng)
        if inflow.next_row < f.n and k % 2 == 1:
            enter(times[k + 1], lt, f, ld, inflow, rng)
    return rec.trace(num_steps, f)


def _lane_end_masks(net: RoadNetwork, lt: LaneTables, times: NDArrayFloat
                    ) -> Tuple[NDArrayBool, NDArrayBool]:
    """``[K, L + 1]`` at every sim step: the lane end is not green (or is a merge lane end),
    and the lane end is green (lanes without a signal: always)."""
    L = lt.L
    blocked = np.zeros((times.shape[0], L + 1), bool)
    green = np.ones((times.shape[0], L + 1), bool)
    if net.signals is not None and net.signals.lane.size:
        st = net.signals.states(times).T  # [K, C]
        blocked[:, net.signals.lane] = st != SignalState.GO
        green[:, net.signals.lane] = st == SignalState.GO
    blocked |= lt.ends[None, :]
    return blocked, green


def _move(k: int, h: float, net: RoadNetwork, lt: LaneTables, f: Fleet, ld: Leaders,
          cmd: Command, rec: "_Recorder", r: Optional[int], rate_lc: float,
          rng: np.random.Generator) -> None:
    """Apply one step's command: the exact constant-acceleration move (with the acceleration a
    stopping vehicle actually had), lateral motion, recording of the states in between, lane
    changes and moving on to the next lane."""
    v_new = np.maximum(f.v + cmd.acc * h, 0.0)
    v_new[f.n] = 0.0
    ds = 0.5 * (f.v + v_new) * h
    d_old = f.d
    advance_lateral(f, h)
    if r is not None:
        rec.between(r, h, f, lt, v_new, d_old, cmd.lane_len)
    s_prev = f.s
    f.s = f.s + ds
    f.v = v_new
    change_lanes(k, h, net, lt, f, ld, s_prev, ds, cmd, rate_lc, rng)
    advance_lanes(lt, f, rng)


class _Recorder:
    """The recorded states, ``[rows, N]`` per quantity (time major while simulating)."""

    def __init__(self, rows: int, N: int, substeps: int) -> None:
        self.substeps = substeps
        self.fracs = (np.arange(1, substeps) / substeps)[:, None]
        self.lane = np.zeros((rows, N), np.int64)
        self.s = np.zeros((rows, N))
        self.d = np.zeros((rows, N))
        self.dr = np.zeros((rows, N))
        self.v = np.zeros((rows, N))
        self.active = np.zeros((rows, N), bool)
        self.lc = np.zeros((rows, N), bool)

    def state(self, r: int, f: Fleet) -> None:
        """Record the state at sim step ``r`` (a recorded row)."""
        self.lane[r], self.s[r], self.d[r], self.dr[r], self.v[r] = f.lane, f.s, f.d, f.d_rate, f.v
        self.active[r] = f.active
        self.lc[r] = f.progress < 1.0

    def between(self, r: int, h: float, f: Fleet, lt: LaneTables, v_new: NDArrayFloat,
                d_old: NDArrayFloat, lane_len: NDArrayFloat) -> None:
        """The rows between ``r`` and the next sim state, on the current lane (or the next
        one once past its end), before ``f.s`` and ``f.v`` move on."""
        if self.substeps <= 1:
            return
        fracs, s, v = self.fracs, f.s, f.v
        sl = slice(r + 1, r + self.substeps)
        s_f = s + h * fracs * (v + 0.5 * fracs * (v_new - v))  # [substeps - 1, N]
        over = s_f >= lane_len
        ln_f = np.where(over, f.nxt, f.lane)
        self.lane[sl] = ln_f
        self.s[sl] = np.where(over, s_f - lane_len, s_f)
        self.d[sl] = d_old + fracs * (f.d - d_old)
        self.dr[sl] = f.d_rate
        self.v[sl] = v + fracs * (v_new - v)
        self.active[sl] = f.active & (ln_f < lt.L)
        self.lc[sl] = f.progress < 1.0

    def trace(self, num_steps: int, f: Fleet) -> VehicleTrace:
        """The first ``num_steps`` rows of the ``n`` real vehicles, vehicle major."""
        keep, n = slice(0, num_steps), f.n

        def rows(a):
            return np.ascontiguousarray(a[keep, :n].T)

        active = rows(self.active)
        return VehicleTrace(
            lane=np.where(active, rows(self.lane), -1),
            s_m=rows(self.s),
            offset_m=rows(self.d),
            offset_rate_mps=rows(self.dr),
            speed_mps=rows(self.v),
            active=active,
            changing_lane=rows(self.lc) & active,
            size_m=np.stack([f.length, f.width, f.height], axis=1)[:n],
            is_truck=f.truck[:n],
        )
