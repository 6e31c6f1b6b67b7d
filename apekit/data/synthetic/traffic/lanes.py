"""Per-lane look-up tables of the simulation, with a sentinel row ``L`` meaning "no lane"
(``-1`` in the network's tables becomes ``L`` here, so look-ups need no masking), and the
random choice of a successor lane."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

from apekit.data.synthetic.roads import RoadNetwork, TurnKind
from apekit.data.synthetic.traffic.params import TrafficParams
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


@dataclass(frozen=True)
class LaneTables:
    """Per-lane arrays of ``L + 1`` rows; row ``L`` is the sentinel."""

    L: int
    length: NDArrayFloat  # sentinel: 1e9 (nothing ever reaches its end)
    base: NDArrayFloat
    v_curve: NDArrayFloat  # curvature speed limit, m/s
    succ: NDArrayInt  # [L + 1, S]
    cdf: NDArrayFloat  # [L + 1, S] cumulative choice probabilities
    left: NDArrayInt
    right: NDArrayInt
    width: NDArrayFloat
    ends: NDArrayBool  # merge lane that ends (a standing obstacle at its end)
    junction: NDArrayBool
    into_junction: NDArrayBool  # some successor is a junction connector
    merged_start: NDArrayFloat  # no lane change ends closer than this to a merged lane's start
    crossing: NDArrayBool  # the turn that crosses oncoming traffic
    siblings: NDArrayInt  # [L + 1, G] other lanes feeding this lane's only successor
    has_sib: NDArrayBool
    single_pred: NDArrayInt  # the only predecessor, L if none or several
    opposing: NDArrayInt  # [L + 1, 2] lanes entering the junction from straight across
    opp_conn: NDArrayInt  # [L + 1, K] their connectors other than crossing turns
    source: NDArrayInt  # [n_src] lanes where vehicles enter the network
    is_source: NDArrayBool


def _pad(a: np.ndarray, value, L: int) -> np.ndarray:
    out = np.full((L + 1,) + a.shape[1:], value, dtype=a.dtype)
    out[:L] = a
    return out


def _choice_cdf(net: RoadNetwork, p: TrafficParams) -> NDArrayFloat:
    """``[L, S]`` cumulative successor-choice probabilities: each turning successor with
    ``turn_probability`` shared out, the straight ones with the rest."""
    succ = net.successors
    has = succ >= 0
    turning = has & np.isin(net.turn[np.maximum(succ, 0)],
                            [TurnKind.LEFT, TurnKind.RIGHT, TurnKind.RAMP_OFF])
    straight = has & ~turning
    n_turn = turning.sum(axis=1, keepdims=True)
    n_straight = straight.sum(axis=1, keepdims=True)
    p_turn = np.where(n_straight > 0, p.turn_probability, 1.0) * (n_turn > 0)
    w = (np.where(turning, p_turn / np.maximum(n_turn, 1), 0.0)
         + np.where(straight, (1.0 - p_turn) / np.maximum(n_straight, 1), 0.0))
    cdf = np.cumsum(w, axis=1)
    cdf[:, -1] = np.where(has.sum(axis=1) > 0, 2.0, 0.0)
    return cdf


def _predecessors(net: RoadNetwork) -> Tuple[NDArrayInt, NDArrayInt, NDArrayInt, NDArrayInt,
                                             NDArrayInt]:
    """``[L, G]`` predecessor table (``L`` padded), the single predecessor of each lane (``L``
    if none or several), predecessor counts, and the (from, to) rows of every successor link."""
    L = net.num_lanes
    succ = net.successors
    rows, cols = np.nonzero(succ >= 0)
    to = succ[rows, cols]
    n_pred = np.bincount(to, minlength=L)
    order = np.argsort(to, kind="stable")
    to_s, from_s = to[order], rows[order]
    slot = np.arange(to_s.shape[0]) - np.concatenate([[0], np.cumsum(n_pred)[:-1]])[to_s]
    preds = np.full((L, max(int(n_pred.max(initial=0)), 1)), L, np.int64)
    preds[to_s, slot] = from_s
    single_pred = np.full(L, L, np.int64)
    single_pred[to] = rows
    single_pred[n_pred != 1] = L
    return preds, single_pred, n_pred, rows, to


def lane_tables(net: RoadNetwork, p: TrafficParams) -> LaneTables:
    """The simulation's look-up tables of ``net``."""
    L = net.num_lanes
    succ = net.successors
    has = succ >= 0
    n_succ = has.sum(axis=1)
    succ_s = np.where(has, succ, L)
    preds, single_pred, n_pred, rows, to = _predecessors(net)
    only = np.where(n_succ == 1, succ[:, 0], -1)
    merging = (only >= 0) & (n_pred[np.maximum(only, 0)] >= 2)
    sib = np.where(merging[:, None], preds[np.maximum(only, 0)], L)
    sib = np.where(sib == np.arange(L)[:, None], L, sib)
    crossing = net.turn == net.crossing_turn
    opp_conn = np.where((net.opposing >= 0)[:, :, None], succ_s[np.maximum(net.opposing, 0)], L)
    opp_conn = opp_conn.reshape(L, -1)
    opp_conn = np.where(crossing[np.minimum(opp_conn, L - 1)] & (opp_conn < L), L, opp_conn)
    kappa = net.lanes.max_curvature()
    v_curve = np.maximum(np.sqrt(p.lateral_accel_mps2 / np.maximum(kappa, 1e-5)), 3.0)
    source = np.flatnonzero((n_pred == 0) & ~net.is_junction)
    is_source = np.zeros(L + 1, bool)
    is_source[source] = True
    # Lanes fed by several lanes, or by a junction connector: vehicles arriving there are not
    # found by the follower search of a lane change, so none ends in their first 30 m.
    from_junction = np.zeros(L, bool)
    from_junction[to[net.is_junction[rows]]] = True
    merged_start = np.where((n_pred >= 2) | from_junction, 30.0, 0.0)
    return LaneTables(
        L=L,
        length=_pad(net.lanes.length_m, 1e9, L),
        base=_pad(net.lanes.base_m, 0.0, L),
        v_curve=_pad(v_curve, 1e3, L),
        succ=_pad(succ_s, L, L),
        cdf=_pad(_choice_cdf(net, p), 2.0, L),
        left=_pad(np.where(net.left_neighbor >= 0, net.left_neighbor, L), L, L),
        right=_pad(np.where(net.right_neighbor >= 0, net.right_neighbor, L), L, L),
        width=_pad(net.lane_width_m, 3.5, L),
        ends=_pad(net.lane_ends, False, L),
        junction=_pad(net.is_junction, False, L),
        into_junction=_pad((has & net.is_junction[np.maximum(succ, 0)]).any(axis=1), False, L),
        merged_start=_pad(merged_start, 0.0, L),
        crossing=_pad(crossing, False, L),
        siblings=_pad(sib, L, L),
        has_sib=_pad((sib < L).any(axis=1), False, L),
        single_pred=_pad(single_pred, L, L),
        opposing=_pad(np.where(net.opposing >= 0, net.opposing, L), L, L),
        opp_conn=_pad(opp_conn, L, L),
        source=source,
        is_source=is_source,
    )


def choose(lt: LaneTables, lane: NDArrayInt, u: NDArrayFloat) -> NDArrayInt:
    """A successor of each lane (``L`` at a dead end) for uniforms ``u`` in [0, 1)."""
    cdf = lt.cdf[lane]
    slot = np.zeros(lane.shape[0], np.int64)
    for c in range(cdf.shape[1] - 1):  # a handful of successors at most
        slot += u >= cdf[:, c]
    return lt.succ[lane, slot]
