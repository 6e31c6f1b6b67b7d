"""Longitudinal control of one step: the leader each vehicle follows (including yielding at
merges), the standing obstacles at lane ends, the desired speed and the IDM acceleration."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apekit.data.synthetic.traffic.fleet import Fleet
from apekit.data.synthetic.traffic.lanes import LaneTables
from apekit.data.synthetic.traffic.leaders import Leaders
from apekit.data.synthetic.traffic.params import TrafficParams
from apekit.typing import NDArrayBool, NDArrayFloat

_BIG = 1e9


@dataclass
class Command:
    """What one step decided: the gap and leader speed each vehicle reacted to (after merge
    yielding), its lane length, the standing obstacles braked for, and the acceleration."""

    gap: NDArrayFloat
    v_lead: NDArrayFloat
    lane_len: NDArrayFloat
    obstacle: NDArrayBool
    acc: NDArrayFloat


def longitudinal(p: TrafficParams, lt: LaneTables, f: Fleet, ld: Leaders, blocked: NDArrayBool,
                 green: NDArrayBool) -> Command:
    """The step's :class:`Command`; ``blocked`` and ``green`` are ``[L + 1]`` lane-end masks
    at this step. ``ld.gap`` is updated in place by merge yielding."""
    gap = ld.gap
    v_lead = f.v[ld.ahead]
    lane_len = lt.length[f.lane]
    remaining = lane_len - f.s
    stop_gap = remaining - f.half
    obstacle = _standing_obstacles(p, lt, f, ld, blocked, green, remaining, stop_gap, v_lead)
    _yield_at_merges(lt, f, ld, remaining, obstacle, gap, v_lead)
    acc = _acceleration(lt, f, gap, v_lead, remaining, stop_gap, obstacle)
    acc = np.clip(acc, -p.max_decel_mps2, f.a_max)
    return Command(gap, v_lead, lane_len, obstacle, acc)


def _standing_obstacles(p: TrafficParams, lt: LaneTables, f: Fleet, ld: Leaders, blocked, green,
                        remaining, stop_gap, v_lead) -> NDArrayBool:
    """Vehicles that brake for a standing obstacle at their lane end: a yellow or red signal,
    the end of a merge lane, a permissive crossing turn with oncoming traffic about to arrive
    or already in the junction, a junction exit with no room; unless they can no longer stop."""
    n, lane, nxt, s, v = f.n, f.lane, f.nxt, f.s, f.v
    must_stop = blocked[lane]
    ti = (lt.crossing[nxt] & (remaining < 40.0) & f.active).nonzero()[0]
    if ti.size:
        opp = lt.opposing[lane[ti]]  # [m, 2]
        fv = ld.last_on[opp]
        d_o = lt.length[opp] - s[fv]
        v_o = v[fv]
        will_go = green[opp] | (d_o * f.two_b_stop[fv] < v_o * v_o)
        conflict = ((fv < n) & ~lt.crossing[nxt[fv]] & will_go
                    & (d_o < p.left_turn_gap_s * np.maximum(v_o, 1.0)))
        oc = lt.opp_conn[lane[ti]]  # [m, K]
        cv = ld.last_on[oc]
        inside = (cv < n) & (s[cv] < lt.length[oc] - 3.0)
        must_stop[ti] |= conflict.any(axis=1) | inside.any(axis=1)
    # Do not enter a junction whose exit has no room for this vehicle.
    beyond = ld.gap - remaining - lt.length[nxt]
    must_stop |= (lt.junction[nxt] & (ld.lead == n) & (beyond < f.length + 3.0) & (v_lead < 3.0))
    return must_stop & f.active & (lt.ends[lane] | (stop_gap * f.two_b_stop > v * v))


def _yield_at_merges(lt: LaneTables, f: Fleet, ld: Leaders, remaining, obstacle, gap,
                     v_lead) -> None:
    """Yield to whoever is nearer the merge point on a sibling lane (or about to enter one and
    not held at its end), as if it were a leader on the merged lane (``gap`` and ``v_lead``
    are updated in place)."""
    n, lane, nxt, s, half = f.n, f.lane, f.nxt, f.s, f.half
    here = lt.has_sib[lane]
    mi = ((here | (lt.has_sib[nxt] & (remaining < 40.0))) & f.active).nonzero()[0]
    if not mi.size:
        return
    on_it = here[mi]
    ml = np.where(on_it, lane[mi], nxt[mi])
    r_i = np.where(on_it, remaining[mi], remaining[mi] + lt.length[ml])
    sib = lt.siblings[ml]  # [m, G]
    j_on = ld.last_on[sib]
    pq = lt.single_pred[sib]
    j_ap = ld.last_on[pq]
    j_ap = np.where((nxt[j_ap] == sib) & ~obstacle[j_ap], j_ap, n)
    r_on = lt.length[sib] - s[j_on]
    r_ap = lt.length[pq] - s[j_ap] + lt.length[sib]
    j = np.concatenate([j_on, j_ap], axis=1)
    r_j = np.concatenate([r_on, r_ap], axis=1)
    g = r_i[:, None] - r_j - half[mi][:, None] - half[j]
    g = np.where((j < n) & (r_j < r_i[:, None]) & (j != mi[:, None]), g, _BIG)
    best = np.argmin(g, axis=1)
    pick = np.arange(mi.size)
    gm = g[pick, best]
    closer = gm < gap[mi]
    mc = mi[closer]
    gap[mc] = gm[closer]
    v_lead[mc] = f.v[j[pick, best][closer]]


def _acceleration(lt: LaneTables, f: Fleet, gap, v_lead, remaining, stop_gap, obstacle
                  ) -> NDArrayFloat:
    """IDM behind the leading vehicle, toward a desired speed capped by the curvature here and
    (within a comfortable braking distance) on the next lane; a standing obstacle is braked
    for at the deceleration that stops just before it (IDM over-reacts to an obstacle that
    appears at a short distance, such as a signal turning yellow). Not yet clipped."""
    v, b_c = f.v, f.b_c
    v_des = np.minimum(np.minimum(f.v0, lt.v_curve[f.lane]),
                       np.sqrt(lt.v_curve[f.nxt] ** 2 + 2.0 * b_c * np.maximum(remaining, 0.0)))
    v_des = np.maximum(v_des, 0.5)
    free = 1.0 - (v / v_des) ** 4
    s_star = f.s0 + np.maximum(0.0, v * f.T_h + v * (v - v_lead) / f.sqrt_ab)
    acc = f.a_max * (free - (s_star / np.maximum(gap, 0.1)) ** 2)
    oi = obstacle.nonzero()[0]
    if oi.size:
        vo, sg = v[oi], stop_gap[oi]
        b_req = vo * vo / (2.0 * np.maximum(sg - 1.0, 0.05))
        s_star_o = f.s0[oi] + vo * f.T_h[oi] + vo * vo / f.sqrt_ab[oi]
        a_idm_o = f.a_max[oi] * (free[oi] - (s_star_o / np.maximum(sg, 0.1)) ** 2)
        a_obs = np.where(b_req > 0.3 * b_c[oi], -1.05 * b_req, a_idm_o)
        acc[oi] = np.minimum(acc[oi], a_obs)
    return acc


def brake_events(p: TrafficParams, f: Fleet, cmd: Command, h: float,
                 rng: np.random.Generator) -> None:
    """Start sudden hard-braking events (moving vehicles, ``brake_event_rate_per_min``) and
    apply the ones in progress to ``cmd.acc`` (in place) for a step of ``h`` seconds."""
    u = rng.random(f.n + 1)
    start = (f.active & (f.brake_left_s <= 0.0) & (f.v > 3.0)
             & (u < p.brake_event_rate_per_min / 60.0 * h)).nonzero()[0]
    if start.size:
        f.brake_left_s[start] = rng.uniform(*p.brake_event_s, start.size)
        f.brake_decel[start] = rng.uniform(*p.brake_event_decel_mps2, start.size)
    on = (f.active & (f.brake_left_s > 0.0)).nonzero()[0]
    cmd.acc[on] = np.minimum(cmd.acc[on], -f.brake_decel[on])
    f.brake_left_s[on] -= h
