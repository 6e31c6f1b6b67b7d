"""Who is ahead of whom: one sort of all vehicles along the global lane axis per step."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apekit.data.synthetic.traffic.lanes import LaneTables
from apekit.typing import NDArrayFloat, NDArrayInt


@dataclass
class Leaders:
    """Who is ahead of whom, from one sort of all vehicles along the global lane axis.

    Vehicle index ``n`` (the sentinel row) means "none"."""

    key_sorted: NDArrayFloat  # [N] sorted positions on the global axis (inf: inactive)
    order: NDArrayInt  # [N] vehicles in that order
    lead: NDArrayInt  # [N] next vehicle on the same lane
    first_on: NDArrayInt  # [L + 1] vehicle nearest the start of each lane
    last_on: NDArrayInt  # [L + 1] vehicle nearest the end of each lane
    ahead: NDArrayInt  # [N] leader on this lane or on the next two lanes of the route
    gap: NDArrayFloat  # [N] bumper-to-bumper gap to ``ahead`` (huge if none)


def find_leaders(lt: LaneTables, lane, s, half, active, nxt, nxt2) -> Leaders:
    """The :class:`Leaders` of ``N`` vehicle rows (the last one the sentinel) from their lanes,
    arc positions, half lengths, activity and next two route lanes."""
    N = lane.shape[0]
    n = N - 1
    L = lt.L
    key = np.where(active, lt.base[lane] + s, np.inf)
    order = np.argsort(key)
    ls = np.where(active, lane, L)[order]
    brk = ls[1:] != ls[:-1]
    start = np.empty(N, bool)
    start[0] = True
    start[1:] = brk
    end = np.empty(N, bool)
    end[-1] = True
    end[:-1] = brk
    first_on = np.full(L + 1, n, np.int64)
    last_on = np.full(L + 1, n, np.int64)
    first_on[ls[start]] = order[start]
    last_on[ls[end]] = order[end]
    first_on[L] = last_on[L] = n
    lead = np.full(N, n, np.int64)
    same = ~brk
    lead[order[:-1][same]] = order[1:][same]
    lead[n] = n
    f1 = first_on[nxt]
    f2 = first_on[nxt2]
    none = lead == n
    ahead = np.where(none, np.where(f1 < n, f1, f2), lead)
    remaining = lt.length[lane] - s
    offset = np.where(none, remaining + np.where(f1 < n, 0.0, lt.length[nxt]), -s)
    gap = s[ahead] + offset - half - half[ahead]
    # At a fork, a vehicle that just took another branch still overlaps this lane's end.
    if lt.succ.shape[1] > 1:
        fk = first_on[lt.succ[lane]]  # [N, S]
        near_split = (fk < n) & (s[fk] < 2.0 * half[fk] + 3.0)
        g_fk = np.where(near_split, remaining[:, None] + s[fk] - half[:, None] - half[fk], np.inf)
        best = np.argmin(g_fk, axis=1)
        g_best = g_fk[np.arange(N), best]
        use = none & (g_best < gap)
        ahead = np.where(use, fk[np.arange(N), best], ahead)
        gap = np.where(use, g_best, gap)
    return Leaders(key[order], order, lead, first_on, last_on, ahead, gap)
