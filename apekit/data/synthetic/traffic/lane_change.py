"""Lateral motion and lane topology of one step: lane changes (started, and the lateral move of
those in progress) and moving on to the successor lane at a lane end."""

from __future__ import annotations

import numpy as np

from apekit.data.synthetic.roads import RoadNetwork
from apekit.data.synthetic.traffic.control import Command
from apekit.data.synthetic.traffic.fleet import Fleet
from apekit.data.synthetic.traffic.lanes import LaneTables, choose
from apekit.data.synthetic.traffic.leaders import Leaders

_BIG = 1e9


def advance_lateral(f: Fleet, h: float) -> None:
    """Progress the lane changes in progress: the offset decays as ``1 - (3u^2 - 2u^3)``."""
    if (f.progress < 1.0).any():
        f.progress = np.minimum(f.progress + h / f.lc_dur * np.clip(f.v / 3.0, 0.2, 1.0), 1.0)
        u = f.progress
        f.d = f.d0 * (1.0 - u * u * (3.0 - 2.0 * u))
        f.d_rate = np.where(u < 1.0, -f.d0 * 6.0 * u * (1.0 - u) / f.lc_dur, 0.0)


def change_lanes(k: int, h: float, net: RoadNetwork, lt: LaneTables, f: Fleet, ld: Leaders,
                 s_prev, ds, cmd: Command, rate_lc: float, rng: np.random.Generator) -> None:
    """Start new lane changes, left on even steps and right on odd ones; called after the
    longitudinal move (``s_prev`` the positions before it, ``ds`` its length)."""
    go_left = k % 2 == 0
    # Draw for everyone, then look closer only at those whose draw could succeed.
    u_lc = rng.random(f.n + 1)
    ci = (((u_lc < 5.0 * rate_lc * h) | (lt.ends[f.lane] & go_left)) & f.active
          & (f.progress >= 1.0)).nonzero()[0]
    if not ci.size:
        return
    lc_lane = f.lane[ci]
    tgt = (lt.left if go_left else lt.right)[lc_lane]
    n_avail = (lt.left[lc_lane] < lt.L).astype(float) + (lt.right[lc_lane] < lt.L)
    slow_leader = (ld.lead[ci] < f.n) & (cmd.gap[ci] < 50.0) & (cmd.v_lead[ci] < f.v0[ci] - 3.0)
    p_try = rate_lc * h / np.maximum(n_avail, 1.0) * np.where(slow_leader, 5.0, 1.0)
    mandatory = lt.ends[lc_lane] & go_left
    want = (tgt < lt.L) & (mandatory | ((u_lc[ci] < p_try) & (f.v[ci] > 3.0)))
    ci = ci[want]
    if not ci.size:
        return
    tg = tgt[want]
    st0 = net.lanes.transfer(s_prev[ci], f.lane[ci], tg)
    ok = ~lt.ends[tg] & (mandatory[want] | ~lt.into_junction[tg]
                         | (lt.length[tg] - st0 > f.v[ci] * f.lc_dur[ci] + 10.0))
    st_ = st0 + ds[ci]  # where it will be, as the others already moved this step
    ok &= _room_on_target(lt, f, ld, ci, tg, st0, st_)
    ok &= st_ >= lt.merged_start[tg]
    ci, tg, st_ = ci[ok], tg[ok], st_[ok]
    if ci.size:
        wsum = 0.5 * (lt.width[f.lane[ci]] + lt.width[tg])
        f.d0[ci] = -wsum if go_left else wsum
        f.d[ci] = f.d0[ci]
        f.progress[ci] = 0.0
        f.lane[ci] = tg
        f.s[ci] = st_
        f.nxt[ci] = choose(lt, tg, rng.random(ci.size))
        f.nxt2[ci] = choose(lt, f.nxt[ci], rng.random(ci.size))


def _room_on_target(lt: LaneTables, f: Fleet, ld: Leaders, ci, tg, st_before, st_):
    """Room ahead of and behind the arrival point ``st_`` on target lanes ``tg`` (new leader
    and follower on the target lane, else on the lane after / before it); ``st_before`` is the
    point before this step's move, where the leader search is done."""
    n, lane, s, v, half = f.n, f.lane, f.s, f.v, f.half
    pos = np.searchsorted(ld.key_sorted, lt.base[tg] + st_before)
    la = ld.order[np.minimum(pos, n)]
    la = np.where(lane[la] == tg, la, n)
    fo = ld.order[np.maximum(pos - 1, 0)]
    fo = np.where((pos > 0) & (lane[fo] == tg) & f.active[fo], fo, n)
    la_next = ld.first_on[lt.succ[tg, 0]]
    lead_pos = np.where(la < n, s[la], lt.length[tg] + s[la_next])
    la = np.where(la < n, la, la_next)
    fo_prev = ld.last_on[lt.single_pred[tg]]
    foll_pos = np.where(fo < n, s[fo], s[fo_prev] - lt.length[lt.single_pred[tg]])
    fo = np.where(fo < n, fo, fo_prev)
    vc = v[ci]
    g_lead = lead_pos - st_ - half[la] - half[ci]
    ok = g_lead > f.s0[ci] + 0.5 * vc + np.maximum(vc - v[la], 0.0) * 1.5
    vf = v[fo]
    g_foll = np.where(fo < n, st_ - foll_pos - half[fo] - half[ci], _BIG)
    return ok & (g_foll > f.s0[fo] + 0.8 * vf + np.maximum(vf - vc, 0.0) * 2.0)


def advance_lanes(lt: LaneTables, f: Fleet, rng: np.random.Generator) -> None:
    """Move on to the successor lane at a lane end (a few lanes per step at most); a vehicle
    at a dead end leaves the network."""
    lane, nxt, nxt2 = f.lane, f.nxt, f.nxt2
    for _ in range(4):
        oi = (f.active & (f.s >= lt.length[lane])).nonzero()[0]
        if not oi.size:
            break
        gone = nxt[oi] == lt.L
        f.active[oi[gone]] = False
        oi = oi[~gone]
        f.s[oi] -= lt.length[lane[oi]]
        lane[oi] = nxt[oi]
        nxt[oi] = nxt2[oi]
        nxt2[oi] = choose(lt, nxt[oi], rng.random(oi.size))
    f.s[f.n] = 1e12
