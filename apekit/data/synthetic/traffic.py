"""Lane-following traffic on a :class:`~apekit.data.synthetic.roads.RoadNetwork`, and its
observation by a noisy sensor.

Vehicles (:func:`simulate_vehicles`):

- state per vehicle: current lane, arc length ``s`` along it (metres), speed, lateral offset
  from the lane centre line (metres, left positive) and a two-lane route horizon;
- longitudinal control: the Intelligent Driver Model (Treiber et al.) with per-vehicle desired
  speed, time headway, minimum gap, acceleration and comfortable deceleration. The leader is the
  next vehicle on the same lane, else the first vehicle on the next two lanes of the route.
  Red and yellow signals, the end of a merge lane and a permissive left turn with oncoming
  traffic closer than ``left_turn_gap_s`` act as a standing obstacle at the lane end, unless
  the vehicle can no longer stop at ``1.5 ×`` its comfortable deceleration. The desired speed is
  capped by curvature (``lateral_accel_mps2``) on the current lane and, with a comfortable
  braking distance, on the next one;
- routing: at the end of a lane the vehicle moves to a successor; at a fork each turning
  successor (left, right, off-ramp) is taken with probability ``turn_probability`` shared out
  among them, the straight one otherwise;
- lane changes at ``lane_change_rate_per_min`` (several times that when the leader is slower
  than the desired speed), only with a gap ahead and behind on the target lane; mandatory off a
  merge lane. The vehicle switches lane at once and its lateral offset decays smoothly
  (``3u² − 2u³``) over ``lane_change_duration_s``;
- all per-step work is vectorised over vehicles; the loop is over time steps only.

Pedestrians and cyclists (:func:`simulate_walkers`) move at a constant speed along sidewalks and
bike lanes and brake to a halt before the end of their path (they do not interact).

The sensor (:func:`observe`) sees tracks within ``sensor_range_m`` of the ego vehicle, drops
single observations more often the farther a track is, adds Gaussian noise to positions and
headings and reports velocity either as finite differences of the noisy positions or as the
true velocity plus noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

from apekit.data.synthetic.roads import PolylineSet, RoadNetwork, SignalState, TurnKind
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


@dataclass(frozen=True)
class TrafficParams:
    """What the traffic simulation draws. Speeds in m/s, ranges sampled uniformly per vehicle.

    Attributes:
        speed_mean_mps, speed_std_mps: normal distribution of desired speeds (cars).
        speed_range_mps: desired speeds are clipped to this range.
        density_veh_per_km: initial vehicles per km of (non-junction) lane.
        inflow_veh_per_h: vehicles entering per hour at each lane where the network begins
            (red lights also start with the queue this flow builds up over their red time).
        ramp_inflow_fraction: an on-ramp's inflow relative to a main lane's.
        turn_probability: chance of taking a turning successor at a fork.
        lane_change_rate_per_min: discretionary lane changes per vehicle-minute.
        lane_change_duration_s: duration of the lateral move.
        time_headway_s, min_gap_m, max_accel_mps2, comfort_decel_mps2: IDM parameters.
        max_decel_mps2: hard limit of any deceleration.
        lateral_accel_mps2: curve speed limit ``sqrt(a_lat / curvature)``.
        truck_fraction: share of trucks (8-16 m long, slower, weaker acceleration).
        truck_speed_factor: trucks' desired speed relative to a car's draw.
        left_turn_gap_s: gap to oncoming traffic a permissive left turn accepts.
        pedestrians_per_km, cyclists_per_km: per km of sidewalk / bike lane.
        burn_in_s: simulated before the first recorded step, so traffic is settled.
    """

    speed_mean_mps: float = 11.0
    speed_std_mps: float = 2.0
    speed_range_mps: Tuple[float, float] = (4.0, 20.0)
    density_veh_per_km: float = 30.0
    inflow_veh_per_h: float = 500.0
    ramp_inflow_fraction: float = 0.3
    turn_probability: float = 0.35
    lane_change_rate_per_min: float = 0.3
    lane_change_duration_s: Tuple[float, float] = (3.0, 4.0)
    time_headway_s: Tuple[float, float] = (1.0, 1.8)
    min_gap_m: Tuple[float, float] = (1.5, 3.0)
    max_accel_mps2: Tuple[float, float] = (1.2, 2.2)
    comfort_decel_mps2: Tuple[float, float] = (1.5, 2.5)
    max_decel_mps2: float = 8.0
    lateral_accel_mps2: float = 2.5
    truck_fraction: float = 0.0
    truck_speed_factor: float = 0.85
    left_turn_gap_s: float = 5.0
    pedestrians_per_km: float = 0.0
    cyclists_per_km: float = 0.0
    burn_in_s: float = 2.0


@dataclass(frozen=True)
class VehicleTrace:
    """True vehicle states over ``T`` steps for ``N`` vehicles.

    Attributes:
        lane: ``[N, T]`` lane row (meaningless where not ``active``).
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
        return int(self.lane.shape[0])

    def window(self, start: int) -> "VehicleTrace":
        """The trace from step ``start`` on."""
        sl = (slice(None), slice(start, None))
        return VehicleTrace(self.lane[sl], self.s_m[sl], self.offset_m[sl],
                            self.offset_rate_mps[sl], self.speed_mps[sl], self.active[sl],
                            self.changing_lane[sl], self.size_m, self.is_truck)


def _successor_cdf(net: RoadNetwork, turn_probability: float) -> NDArrayFloat:
    """``[L, S]`` cumulative choice probabilities over each lane's successors."""
    succ = net.successors
    exists = succ >= 0
    turning = exists & np.isin(net.turn[np.maximum(succ, 0)],
                               [TurnKind.LEFT, TurnKind.RIGHT, TurnKind.RAMP_OFF])
    straight = exists & ~turning
    n_turn = turning.sum(axis=1, keepdims=True)
    n_straight = straight.sum(axis=1, keepdims=True)
    p_turn = np.where(n_straight > 0, turn_probability, 1.0)
    p_turn = np.where(n_turn > 0, p_turn, 0.0)
    w = np.where(turning, p_turn / np.maximum(n_turn, 1), 0.0)
    w = w + np.where(straight, (1.0 - p_turn) / np.maximum(n_straight, 1), 0.0)
    cdf = np.cumsum(w, axis=1)
    cdf[:, -1] = np.where(exists.any(axis=1), 1.0 + 1e-9, 0.0)
    return cdf


def _choose(succ: NDArrayInt, cdf: NDArrayFloat, lane: NDArrayInt, u: NDArrayFloat) -> NDArrayInt:
    """Successor of each ``lane`` (``-1`` at a dead end) for uniforms ``u``."""
    valid = lane >= 0
    ln = np.maximum(lane, 0)
    slot = (u[:, None] >= cdf[ln]).sum(axis=1)
    slot = np.minimum(slot, succ.shape[1] - 1)
    out = succ[ln, slot]
    return np.where(valid, out, -1)


def _spacing(p: TrafficParams) -> Tuple[float, float]:
    """Centre-to-centre mean spacing and the smallest bumper gap vehicles are placed at.

    The smallest gap is a standstill gap plus about half a second at the mean desired speed, so
    no one starts in an emergency; the rest of the spacing is exponential.
    """
    return 1000.0 / max(p.density_veh_per_km, 1e-3), 3.0 + 0.6 * p.speed_mean_mps


def _draw_sizes(p: TrafficParams, rng: np.random.Generator, shape):
    truck = rng.random(shape) < p.truck_fraction
    length = np.where(truck, rng.uniform(8.0, 16.0, shape),
                      np.clip(rng.normal(4.6, 0.35, shape), 3.6, 5.6))
    return length, truck


def _draw_gaps(p: TrafficParams, rng: np.random.Generator, shape) -> NDArrayFloat:
    """Bumper-to-bumper gaps between consecutive vehicles placed on a lane."""
    mean_gap, min_bumper = _spacing(p)
    return (min_bumper * rng.uniform(1.0, 1.3, shape)
            + rng.exponential(max(mean_gap - 4.6 - min_bumper, 1.0), shape))


def _spawn(net: RoadNetwork, p: TrafficParams, rng: np.random.Generator, t0_s: float):
    """Initial vehicles on the non-junction lanes: lanes, arc positions, sizes, trucks."""
    road = np.flatnonzero(~net.is_junction & (net.turn != TurnKind.RAMP_OFF))
    lengths = net.lanes.length_m[road]
    mean_gap, min_bumper = _spacing(p)
    kmax = int(np.ceil(lengths.max() / (4.6 + min_bumper))) + 1
    shape = (road.shape[0], kmax)
    length, truck = _draw_sizes(p, rng, shape)
    prev = np.concatenate([np.zeros((shape[0], 1)), length[:, :-1]], axis=1)
    pos = (np.cumsum(0.5 * (length + prev) + _draw_gaps(p, rng, shape), axis=1)
           - rng.uniform(0.0, mean_gap, (shape[0], 1)))
    # Keep half the minimum gap free at both lane ends so vehicles on consecutive lanes do
    # not start on top of each other.
    margin = 0.5 * length + 0.5 * min_bumper
    keep = (pos > margin) & (pos < lengths[:, None] - margin)
    # Lanes held at a red light start with the queue that built up since their green ended:
    # Poisson(arrivals per second x red time) vehicles standing nose to tail at the stop
    # line, replacing the free-flow draws over that stretch.
    if net.signals is not None and net.signals.lane.size:
        at = np.full(net.num_lanes, -1, np.int64)
        at[road] = np.arange(road.shape[0])
        row = at[net.signals.lane]
        ok = row >= 0
        row = row[ok]
        arrivals = p.inflow_veh_per_h / 3600.0
        q = np.minimum(rng.poisson(arrivals * net.signals.red_elapsed_s(t0_s)[ok]), kmax)
        slot = np.arange(kmax)[None, :]
        queued = slot < q[:, None]  # [C, kmax]
        pitch = length[row] + rng.uniform(*p.min_gap_m, (row.size, kmax))
        back = lengths[row][:, None] - 1.0 - np.cumsum(pitch, axis=1) + pitch - 0.5 * length[row]
        pos[row] = np.where(queued, back, pos[row])
        tail = np.where(q > 0, back[np.arange(row.size), np.maximum(q - 1, 0)], np.inf)
        keep[row] = np.where(queued, back > margin[row],
                             keep[row] & (pos[row] < tail[:, None] - 10.0 - margin[row]))
    lane = np.broadcast_to(road[:, None], shape)[keep]
    return lane, pos[keep], length[keep], truck[keep]


@dataclass
class _Leaders:
    """Who is ahead of whom, from one sort of all vehicles along the global lane axis."""

    key: NDArrayFloat  # [n] position on the global axis (inf for inactive vehicles)
    order: NDArrayInt  # [n] vehicles sorted by key
    lane_sorted: NDArrayInt  # [n] lane of each sorted vehicle (L for inactive ones)
    lead: NDArrayInt  # [n] next vehicle on the same lane, -1 if none
    first_on: NDArrayInt  # [L + 1] vehicle nearest the start of each lane, -1 if none
    last_on: NDArrayInt  # [L + 1] vehicle nearest the end of each lane, -1 if none
    ahead: NDArrayInt  # [n] leader on this lane or the next two lanes of the route, -1
    gap: NDArrayFloat  # [n] bumper-to-bumper gap to ``ahead`` (``big`` if none)


def _find_leaders(base, lane_len, lane, s, half, active, nxt, nxt2, num_lanes, big) -> _Leaders:
    n = lane.shape[0]
    L = num_lanes
    key = np.where(active, base[lane] + s, np.inf)
    order = np.argsort(key, kind="stable")
    ls = np.where(active, lane, L)[order]
    brk = ls[1:] != ls[:-1]
    first_on = np.full(L + 1, -1, np.int64)
    last_on = np.full(L + 1, -1, np.int64)
    first_on[ls[np.concatenate([[True], brk])]] = order[np.concatenate([[True], brk])]
    last_on[ls[np.concatenate([brk, [True]])]] = order[np.concatenate([brk, [True]])]
    first_on[L] = last_on[L] = -1
    lead = np.full(n, -1, np.int64)
    lead[order[:-1][~brk]] = order[1:][~brk]
    remaining = lane_len[lane] - s
    f1 = np.where((lead < 0) & (nxt >= 0), first_on[np.maximum(nxt, 0)], -1)
    f2 = np.where((lead < 0) & (f1 < 0) & (nxt2 >= 0), first_on[np.maximum(nxt2, 0)], -1)
    ahead = np.where(lead >= 0, lead, np.where(f1 >= 0, f1, f2))
    lead_pos = np.where(lead >= 0, s[ahead] - s,
                        np.where(f1 >= 0, remaining + s[ahead],
                                 remaining + lane_len[np.maximum(nxt, 0)] + s[ahead]))
    gap = np.where(ahead >= 0, lead_pos - half - half[ahead], big)
    return _Leaders(key, order, ls, lead, first_on, last_on, ahead, gap)


def _merge_siblings(succ: NDArrayInt, num_lanes: int) -> NDArrayInt:
    """``[L, G]`` for a lane with a single successor: the other lanes feeding that successor
    (``-1`` padded)."""
    rows, cols = np.nonzero(succ >= 0)
    pred_of = succ[rows, cols]
    n_succ = (succ >= 0).sum(axis=1)
    n_pred = np.bincount(pred_of, minlength=num_lanes)
    # Predecessor table [L, G].
    order = np.argsort(pred_of, kind="stable")
    p_sorted, r_sorted = pred_of[order], rows[order]
    width = max(int(n_pred.max(initial=0)), 1)
    slot = np.arange(p_sorted.shape[0]) - np.concatenate([[0], np.cumsum(n_pred)[:-1]])[p_sorted]
    preds = np.full((num_lanes, width), -1, np.int64)
    preds[p_sorted, slot] = r_sorted
    only = np.where(n_succ == 1, succ[:, 0], -1)
    sib = np.where((only >= 0)[:, None], preds[np.maximum(only, 0)], -1)
    sib = np.where(sib == np.arange(num_lanes)[:, None], -1, sib)
    merging = (only >= 0) & (n_pred[np.maximum(only, 0)] >= 2)
    return np.where(merging[:, None], sib, -1)


def _oncoming_connectors(net: RoadNetwork) -> NDArrayInt:
    """``[L, K]``: the junction connectors leaving each lane's opposing lanes, except the
    oncoming crossing turns (what a crossing turn must not cut through), ``-1`` padded."""
    opp = net.opposing  # [L, 2]
    conn = net.successors[np.maximum(opp, 0)]  # [L, 2, S]
    conn = np.where((opp >= 0)[:, :, None], conn, -1)
    conn = conn.reshape(opp.shape[0], -1)
    crossing = net.turn[np.maximum(conn, 0)] == net.crossing_turn
    return np.where(crossing, -1, conn)


def simulate_vehicles(net: RoadNetwork, p: TrafficParams, rng: np.random.Generator,
                      num_steps: int, dt_s: float = 0.1, t0_s: float = 0.0) -> VehicleTrace:
    """Simulate ``num_steps`` steps of ``dt_s`` seconds; step ``k`` is at ``t0_s + k dt_s``.

    Returns the :class:`VehicleTrace` (state *at* each step, the first being the spawn state).
    """
    lanes = net.lanes
    L = net.num_lanes
    lane_len = lanes.length_m
    lane, s, length, truck = _spawn(net, p, rng, t0_s)
    n_init = lane.shape[0]
    # Inflow: a pool of vehicles entering at the start of the source lanes (no predecessor)
    # as a Poisson stream of ``inflow_veh_per_h`` per lane with a 1 s minimum headway, each
    # waiting until there is room behind the last vehicle in.
    src = np.flatnonzero((net.predecessor_count() == 0) & ~net.is_junction)
    mean_gap, min_bumper = _spacing(p)
    mean_headway = 3600.0 / max(p.inflow_veh_per_h, 1e-6)
    expected = src.size * num_steps * dt_s / mean_headway
    n_pool = int(np.ceil(1.5 * expected)) + 8 if src.size and p.inflow_veh_per_h > 0 else 0
    # On-ramps carry a fraction of a main lane's flow.
    src_headway = mean_headway / np.where(net.turn[src] == TurnKind.RAMP_ON, p.ramp_inflow_fraction, 1.0)
    pool_len, pool_truck = _draw_sizes(p, rng, n_pool)
    lane = np.concatenate([lane, np.full(n_pool, src[0] if src.size else 0)])
    s = np.concatenate([s, np.zeros(n_pool)])
    length = np.concatenate([length, pool_len])
    truck = np.concatenate([truck, pool_truck])
    n = lane.shape[0]
    def headways(which: NDArrayInt) -> NDArrayFloat:
        return 1.0 + rng.exponential(1.0, which.size) * np.maximum(src_headway[which] - 1.0, 0.1)

    next_spawn = t0_s + rng.uniform(0.0, 1.0, src.size) * headways(np.arange(src.size))
    is_src = np.zeros(L, bool)
    is_src[src] = True
    pool_next = n_init
    half = 0.5 * length
    width = np.where(truck, rng.uniform(2.4, 2.6, n), np.clip(rng.normal(1.85, 0.08, n), 1.6, 2.1))
    height = np.where(truck, rng.uniform(3.0, 4.0, n), np.clip(rng.normal(1.55, 0.12, n), 1.3, 2.0))
    v0 = np.clip(rng.normal(p.speed_mean_mps, p.speed_std_mps, n), *p.speed_range_mps)
    v0 = np.where(truck, v0 * p.truck_speed_factor, v0)
    T_h = rng.uniform(*p.time_headway_s, n)
    s0 = rng.uniform(*p.min_gap_m, n)
    a_max = rng.uniform(*p.max_accel_mps2, n) * np.where(truck, 0.6, 1.0)
    b_c = rng.uniform(*p.comfort_decel_mps2, n)
    sqrt_ab = 2.0 * np.sqrt(a_max * b_c)
    lc_dur = rng.uniform(*p.lane_change_duration_s, n)
    b_stop = 1.5 * b_c

    kappa = lanes.max_curvature()
    v_curve = np.sqrt(p.lateral_accel_mps2 / np.maximum(kappa, 1e-5))
    v_curve = np.maximum(v_curve, 3.0)
    cdf = _successor_cdf(net, p.turn_probability)
    succ = net.successors
    turn = net.turn
    left_nb, right_nb = net.left_neighbor, net.right_neighbor
    lane_w = net.lane_width_m
    lane_ends = net.lane_ends
    crossing = int(net.crossing_turn)
    # Lanes whose end leads into a junction: no lane change may finish on a connector.
    into_junction = np.zeros(L, bool)
    has = succ >= 0
    into_junction[np.flatnonzero((has & net.is_junction[np.maximum(succ, 0)]).any(axis=1))] = True
    no_target = lane_ends.copy()  # never change *into* a merge lane
    siblings = _merge_siblings(succ, L)
    has_sib = (siblings >= 0).any(axis=1)
    has_sib_any = bool(has_sib.any())
    # The single predecessor of each lane (a connector's incoming lane), -1 if not one.
    rows_, cols_ = np.nonzero(succ >= 0)
    sib_pred = np.full(L, -1, np.int64)
    sib_pred[succ[rows_, cols_]] = rows_
    sib_pred[net.predecessor_count() != 1] = -1
    opp_conn = _oncoming_connectors(net)
    is_conn = net.is_junction
    base = lanes.base_m

    nxt = _choose(succ, cdf, lane, rng.random(n))
    nxt2 = _choose(succ, cdf, nxt, rng.random(n))

    # Signals, for every step at once: [K, L] "lane end is red or yellow".
    times = t0_s + dt_s * np.arange(num_steps)
    signal_block = np.zeros((num_steps, L), bool)
    signal_green = np.ones((num_steps, L), bool)
    if net.signals is not None and net.signals.lane.size:
        st = net.signals.states(times).T  # [K, C]
        signal_block[:, net.signals.lane] = st != SignalState.GO
        signal_green[:, net.signals.lane] = st == SignalState.GO

    big = 1e9
    active = np.arange(n) < n_init
    # Initial speeds: desired speed, capped by curvature, by the equilibrium speed for the gap
    # ahead and (a few passes along each queue) by what lets a vehicle stop behind its leader.
    ld = _find_leaders(base, lane_len, lane, s, half, active, nxt, nxt2, L, big)
    room = np.maximum(ld.gap - s0, 0.0)
    v = np.minimum(np.minimum(v0, v_curve[lane]), room / T_h)
    held = signal_block[0][lane] | lane_ends[lane]  # queue up at red lights from the start
    v = np.where(held, np.minimum(v, np.sqrt(2.0 * b_c * np.maximum(lane_len[lane] - s - half - 1.0, 0.0))), v)
    for _ in range(4):
        v_ahead = np.where(ld.ahead >= 0, v[ld.ahead], big)
        v = np.minimum(v, np.sqrt(v_ahead**2 + 2.0 * b_c * room))
    d = np.zeros(n)
    d_rate = np.zeros(n)
    d0 = np.zeros(n)
    progress = np.ones(n)

    out_lane = np.zeros((num_steps, n), np.int64)
    out_s = np.zeros((num_steps, n))
    out_d = np.zeros((num_steps, n))
    out_dr = np.zeros((num_steps, n))
    out_v = np.zeros((num_steps, n))
    out_active = np.zeros((num_steps, n), bool)
    out_lc = np.zeros((num_steps, n), bool)
    rate_step = p.lane_change_rate_per_min / 60.0 * dt_s

    for k in range(num_steps):
        out_lane[k], out_s[k], out_d[k], out_dr[k], out_v[k] = lane, s, d, d_rate, v
        out_active[k] = active
        changing = progress < 1.0
        out_lc[k] = changing & active
        if k == num_steps - 1:
            break

        # --- who is ahead of whom (same lane, else the next two lanes of the route) --------
        ld = _find_leaders(base, lane_len, lane, s, half, active, nxt, nxt2, L, big)
        key, order, ls, lead, last_on, ahead = ld.key, ld.order, ld.lane_sorted, ld.lead, ld.last_on, ld.ahead
        gap = ld.gap
        remaining = lane_len[lane] - s
        v_lead = np.where(ahead >= 0, v[ahead], v)

        # --- standing obstacle at the lane end -----------------------------------------------
        stop_gap = remaining - half
        must_stop = signal_block[k][lane] | lane_ends[lane]
        # Permissive crossing turn: yield to oncoming traffic that is about to arrive.
        turning = (nxt >= 0) & (turn[np.maximum(nxt, 0)] == crossing) & (remaining < 40.0) & active
        if turning.any():
            ti = np.flatnonzero(turning)
            opp = net.opposing[lane[ti]]  # [m, 2]
            fv = np.where(opp >= 0, last_on[np.maximum(opp, 0)], -1)
            okv = fv >= 0
            fvs = np.maximum(fv, 0)
            d_o = lane_len[np.maximum(opp, 0)] - s[fvs]
            v_o = v[fvs]
            t_o = d_o / np.maximum(v_o, 1.0)
            o_turn = (nxt[fvs] >= 0) & (turn[np.maximum(nxt[fvs], 0)] == crossing)
            will_go = signal_green[k][np.maximum(opp, 0)] | (d_o < v_o**2 / (2.0 * b_stop[fvs]))
            conflict = okv & ~o_turn & will_go & (t_o < p.left_turn_gap_s)
            # ... and to oncoming vehicles already inside the junction.
            oc = opp_conn[lane[ti]]  # [m, K]
            cv = np.where(oc >= 0, last_on[np.maximum(oc, 0)], -1)
            in_junction = (cv >= 0) & (s[np.maximum(cv, 0)] < lane_len[np.maximum(oc, 0)] - 3.0)
            must_stop[ti] |= conflict.any(axis=1) | in_junction.any(axis=1)
        # Do not enter a junction whose exit has no room for this vehicle.
        into = (nxt >= 0) & is_conn[np.maximum(nxt, 0)] & (lead < 0) & (ahead >= 0)
        room_after = gap - remaining - lane_len[np.maximum(nxt, 0)]
        must_stop |= into & (room_after < length + 3.0) & (v_lead < 3.0)
        can_stop = lane_ends[lane] | (stop_gap > v * v / (2.0 * b_stop))
        obstacle = must_stop & can_stop & active

        # Merging into a lane that other lanes also feed: yield to whoever on a sibling lane,
        # or about to enter one and not held at its end, is nearer the merge point (as if it
        # were a leader on the merged lane).
        if has_sib_any:
            here = has_sib[lane] & active
            soon = ~here & active & (nxt >= 0) & has_sib[np.maximum(nxt, 0)] & (remaining < 40.0)
            mi = np.flatnonzero(here | soon)
            if mi.size:
                ml = np.where(here[mi], lane[mi], nxt[mi])
                r_i = np.where(here[mi], remaining[mi], remaining[mi] + lane_len[ml])
                sib = siblings[ml]  # [m, G]
                sj = np.maximum(sib, 0)
                j_on = np.where(sib >= 0, last_on[sj], -1)
                pq = np.where(sib >= 0, sib_pred[sj], -1)
                j_ap = np.where(pq >= 0, last_on[np.maximum(pq, 0)], -1)
                ja = np.maximum(j_ap, 0)
                j_ap = np.where((j_ap >= 0) & (nxt[ja] == sib) & ~obstacle[ja], j_ap, -1)
                r_on = lane_len[sj] - s[np.maximum(j_on, 0)]
                r_ap = lane_len[np.maximum(pq, 0)] - s[ja] + lane_len[sj]
                j = np.concatenate([j_on, j_ap], axis=1)
                r_j = np.concatenate([r_on, r_ap], axis=1)
                jj = np.maximum(j, 0)
                g = r_i[:, None] - r_j - half[mi][:, None] - half[jj]
                g = np.where((j >= 0) & (r_j < r_i[:, None]) & (jj != mi[:, None]), g, big)
                best = np.argmin(g, axis=1)
                gm = g[np.arange(mi.size), best]
                closer = gm < gap[mi]
                mc = mi[closer]
                gap[mc] = gm[closer]
                v_lead[mc] = v[jj[np.arange(mi.size), best][closer]]

        # --- desired speed: curvature limits here and on the next lane ----------------------
        v_des = np.minimum(v0, v_curve[lane])
        v_next = np.where(nxt >= 0, v_curve[np.maximum(nxt, 0)], big)
        v_des = np.minimum(v_des, np.sqrt(v_next**2 + 2.0 * b_c * np.maximum(remaining, 0.0)))
        v_des = np.maximum(v_des, 0.5)

        # --- IDM behind the leading vehicle; a standing obstacle brakes at the deceleration
        # that stops just before it (IDM would over-react to an obstacle that appears at
        # a short distance, such as a signal turning yellow) -------------------------------
        free = 1.0 - (v / v_des) ** 4
        s_star = s0 + np.maximum(0.0, v * T_h + v * (v - v_lead) / sqrt_ab)
        acc = a_max * (free - (s_star / np.maximum(gap, 0.1)) ** 2)
        if obstacle.any():
            room = np.maximum(stop_gap - 1.0, 0.05)
            b_req = v * v / (2.0 * room)
            s_star_o = s0 + v * T_h + v * v / sqrt_ab
            a_idm_o = a_max * (free - (s_star_o / np.maximum(stop_gap, 0.1)) ** 2)
            a_obs = np.where(b_req > 0.3 * b_c, -1.05 * b_req, a_idm_o)
            acc = np.where(obstacle, np.minimum(acc, a_obs), acc)
        acc = np.clip(acc, -p.max_decel_mps2, a_max)
        v_new = np.maximum(v + acc * dt_s, 0.0)
        ds = np.where(active, 0.5 * (v + v_new) * dt_s, 0.0)
        s_prev = s
        s = s + ds
        v = v_new

        # --- lateral motion of lane changes in progress --------------------------------------
        if changing.any():
            progress = np.minimum(progress + dt_s / lc_dur * np.clip(v / 3.0, 0.2, 1.0), 1.0)
            u = progress
            shape = 1.0 - (3.0 * u**2 - 2.0 * u**3)
            d = d0 * shape
            d_rate = np.where(u < 1.0, -d0 * 6.0 * u * (1.0 - u) / lc_dur, 0.0)

        # --- new lane changes: left on even steps, right on odd steps ------------------------
        go_left = k % 2 == 0
        nb = left_nb if go_left else right_nb
        tgt = nb[lane]
        n_avail = (left_nb[lane] >= 0).astype(float) + (right_nb[lane] >= 0)
        slow_leader = (lead >= 0) & (gap < 50.0) & (v_lead < v0 - 3.0)
        p_lc = rate_step * 2.0 / np.maximum(n_avail, 1.0) * np.where(slow_leader, 5.0, 1.0)
        mandatory = lane_ends[lane] & go_left
        want = active & (progress >= 1.0) & (tgt >= 0) & (
            mandatory | ((rng.random(n) < p_lc) & (v > 3.0)))
        if want.any():
            ci = np.flatnonzero(want)
            tg = tgt[ci]
            st_ = lanes.transfer(s_prev[ci], lane[ci], tg)
            ok = ~no_target[tg]
            ok &= mandatory[ci] | ~into_junction[tg] | (lane_len[tg] - st_ > v[ci] * lc_dur[ci] + 10.0)
            key_t = base[tg] + st_
            skey = key[order]
            pos = np.searchsorted(skey, key_t)
            la = order[np.minimum(pos, n - 1)]
            la_ok = (pos < n) & (ls[np.minimum(pos, n - 1)] == tg)
            fo = order[np.maximum(pos - 1, 0)]
            fo_ok = (pos > 0) & (ls[np.maximum(pos - 1, 0)] == tg)
            g_lead = s[la] - st_ - half[la] - half[ci]
            g_foll = st_ - s[fo] - half[fo] - half[ci]
            ok &= ~la_ok | (g_lead > s0[ci] + 0.5 * v[ci] + np.maximum(v[ci] - v[la], 0.0) * 1.5)
            ok &= ~fo_ok | (g_foll > s0[fo] + 0.8 * v[fo] + np.maximum(v[fo] - v[ci], 0.0) * 2.0)
            ci, tg, st_ = ci[ok], tg[ok], st_[ok]
            if ci.size:
                wsum = 0.5 * (lane_w[lane[ci]] + lane_w[tg])
                d0[ci] = np.where(go_left, -wsum, wsum) + d[ci]
                d[ci] = d0[ci]
                progress[ci] = 0.0
                lane[ci] = tg
                s[ci] = st_ + ds[ci]
                nxt[ci] = _choose(succ, cdf, tg, rng.random(ci.size))
                nxt2[ci] = _choose(succ, cdf, nxt[ci], rng.random(ci.size))

        # --- move on to the successor lane at a lane end ------------------------------------
        for _ in range(4):
            over = active & (s >= lane_len[lane])
            if not over.any():
                break
            oi = np.flatnonzero(over)
            gone = nxt[oi] < 0
            active[oi[gone]] = False
            oi = oi[~gone]
            s[oi] -= lane_len[lane[oi]]
            lane[oi] = nxt[oi]
            nxt[oi] = nxt2[oi]
            nxt2[oi] = _choose(succ, cdf, nxt[oi], rng.random(oi.size))

        # --- inflow at the source lanes ------------------------------------------------------
        if pool_next < n:
            on_src = active & is_src[lane]
            rear = np.full(L, np.inf)
            np.minimum.at(rear, lane[on_src], (s - half)[on_src])
            room = rear[src]
            t_now = t0_s + (k + 1) * dt_s
            due = np.flatnonzero((t_now >= next_spawn) & (room >= 5.6 + min_bumper))[: n - pool_next]
            if due.size:
                new = pool_next + np.arange(due.size)
                pool_next += due.size
                sl = src[due]
                lane[new] = sl
                s[new] = half[new] + 0.1
                first = ld.first_on[sl]
                v_first = np.where(first >= 0, v[np.maximum(first, 0)], big)
                free_gap = np.maximum(room[due] - length[new] - 0.1 - s0[new], 0.0)
                v[new] = np.minimum(np.minimum(v0[new], v_curve[sl]),
                                    np.minimum(np.sqrt(v_first**2 + 2.0 * b_c[new] * free_gap),
                                               free_gap / T_h[new]))
                active[new] = True
                nxt[new] = _choose(succ, cdf, sl, rng.random(due.size))
                nxt2[new] = _choose(succ, cdf, nxt[new], rng.random(due.size))
                next_spawn[due] = np.maximum(next_spawn[due], t_now - 1.0) + headways(due)

    size = np.stack([length, width, height], axis=1)
    return VehicleTrace(out_lane.T.copy(), out_s.T.copy(), out_d.T.copy(), out_dr.T.copy(),
                        out_v.T.copy(), out_active.T.copy(), out_lc.T.copy(), size, truck)


def vehicle_poses(net: RoadNetwork, trace: VehicleTrace, rows: NDArrayInt
                  ) -> Tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """World-frame poses of the vehicles ``rows`` (``[n]``) at every step of ``trace``.

    Returns:
        position ``[n, T, 2]`` metres, heading ``[n, T]`` radians, velocity ``[n, T, 2]`` m/s.
        Values where the vehicle is not active are meaningless.
    """
    lane = trace.lane[rows]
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


# --------------------------------------------------------------------------------------------
# Pedestrians and cyclists
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WalkerTrace:
    """Pedestrians or cyclists: ``[n, T, 2]`` positions, ``[n, T]`` headings, ``[n, T, 2]``
    velocities, ``[n, 3]`` sizes."""

    position_m: NDArrayFloat
    heading_rad: NDArrayFloat
    velocity_mps: NDArrayFloat
    size_m: NDArrayFloat

    @property
    def count(self) -> int:
        return int(self.size_m.shape[0])


def simulate_walkers(paths: PolylineSet, per_km: float, speed_mps: Tuple[float, float],
                     size_m: Tuple[float, float, float], decel_mps2: float,
                     rng: np.random.Generator, times_s: NDArrayFloat,
                     standing_fraction: float = 0.0) -> WalkerTrace:
    """Agents on ``paths`` at a constant speed, braking at ``decel_mps2`` to stop 1 m before
    the end of their path (closed form, all agents and steps at once)."""
    t = np.asarray(times_s, float) - float(times_s[0])
    total_km = paths.length_m.sum() / 1000.0 if paths.num_polylines else 0.0
    count = int(rng.poisson(per_km * total_km)) if total_km > 0 else 0
    if count == 0:
        z = np.zeros((0, t.shape[0]))
        return WalkerTrace(np.zeros((0, t.shape[0], 2)), z, np.zeros((0, t.shape[0], 2)),
                           np.zeros((0, 3)))
    k = rng.choice(paths.num_polylines, count, p=paths.length_m / paths.length_m.sum())
    plen = paths.length_m[k]
    s_start = rng.uniform(1.0, np.maximum(plen - 1.0, 1.0))
    forward = rng.random(count) < 0.5
    speed = rng.uniform(*speed_mps, count) * (rng.random(count) >= standing_fraction)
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
    sz = np.asarray(size_m, float)
    size = np.tile(sz, (count, 1)) * rng.uniform(0.9, 1.1, (count, 1))
    return WalkerTrace(xy, heading, vel, size)


# --------------------------------------------------------------------------------------------
# Observation
# --------------------------------------------------------------------------------------------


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
            falling off with the square of the distance (0 at the ego).
        map_radius_m: map features with a point within this distance of the ego at the current
            step are kept.
    """

    position_std_m: float = 0.1
    ego_position_std_m: float = 0.02
    heading_std_rad: float = 0.02
    velocity_source: str = "state"
    velocity_std_mps: float = 0.15
    sensor_range_m: float = 70.0
    dropout_at_range: float = 0.05
    map_radius_m: float = 150.0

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
    p_drop = sensor.dropout_at_range * np.clip(dist / sensor.sensor_range_m, 0.0, 1.0) ** 2
    valid &= rng.random((a, t)) >= p_drop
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
