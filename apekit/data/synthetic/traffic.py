"""Lane-following traffic on a :class:`~apekit.data.synthetic.roads.RoadNetwork`, and its
observation by a noisy sensor. Metres, seconds, m/s throughout.

Vehicles (:func:`simulate_vehicles`):

- state: current lane, arc length ``s`` along it, speed, lateral offset from the lane centre
  line (left positive) and a route horizon of the next two lanes. All per-step work is
  vectorised over vehicles (one ``argsort`` along a global lane axis finds every vehicle's
  leader); the Python loop is over time steps only;
- placement: free flow at ``density_veh_per_km`` on every road lane (bumper gaps of at least a
  standstill gap plus ~0.6 s at the mean speed, the rest exponential); lanes held at a red light
  start with the queue that ``inflow_veh_per_h`` built over the red time so far. New vehicles
  enter at the lanes where the network begins (a Poisson stream, 1 s minimum headway; on-ramps
  a fraction ``ramp_inflow_fraction`` of it) and leave at dead ends. ``burn_in_s`` seconds are
  simulated (in steps of <= 0.8 s) before the first recorded step;
- longitudinal control: the Intelligent Driver Model (Treiber, Hennecke and Helbing 2000) with
  per-vehicle desired speed, time headway, minimum gap, acceleration and comfortable
  deceleration. The leader is the next vehicle on the lane, else the first one on the next two
  lanes of the route (or, at a fork, one that just took another branch). A standing obstacle
  at the lane end (a yellow or red signal, the end of a merge lane, a permissive crossing turn
  with oncoming traffic closer than ``left_turn_gap_s`` or already in the junction, a junction
  exit with no room) is braked for at the deceleration that stops before it, unless the vehicle
  can no longer stop at 1.5x its comfortable deceleration (it then goes on). Vehicles about to
  merge into a lane that several lanes feed yield to whoever is nearer the merge point. The
  desired speed is capped by curvature (``sqrt(lateral_accel_mps2 / curvature)``) on the
  current lane and, within a comfortable braking distance, on the next one;
- routing: at a fork each turning successor (left, right, off-ramp) is taken with probability
  ``turn_probability`` shared out among them, the straight one otherwise;
- lane changes at ``lane_change_rate_per_min`` (5x while stuck behind a leader more than
  3 m/s below the desired speed), only with room ahead and behind on the target lane, never
  onto a junction connector or into the first 30 m of a lane that junction connectors or
  several lanes feed; mandatory off a merge lane. The vehicle switches lane at once and its
  lateral offset decays as ``1 - (3u^2 - 2u^3)`` over ``lane_change_duration_s``;
- time: the dynamics advance in 0.3 s steps over the recorded window (IDM with a ballistic
  update); the 0.1 s states between them are the exact interpolation of those constant-
  acceleration steps along the lane.

Pedestrians and cyclists (:func:`simulate_walkers`) move at a constant speed along sidewalks and
bike lanes and brake to a halt 1 m before the end of their path; they do not interact with
vehicles.

The sensor (:func:`observe`) sees tracks within ``sensor_range_m`` of the ego vehicle, drops
single observations with a probability growing with the fourth power of the distance, adds
Gaussian noise to positions and headings and reports velocity either as central differences of
the noisy positions or as the true velocity plus noise.

Known simplifications: no conflict handling between crossing paths other than the signals and
the permissive-turn rule (a vehicle that runs a yellow light is not yielded to); merging at
junction exits only looks one lane back; walkers ignore vehicles.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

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
        return int(self.lane.shape[0])


# --------------------------------------------------------------------------------------------
# Lane tables (one sentinel row ``L`` meaning "no lane")
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Lanes:
    """Per-lane arrays of ``L + 1`` rows; row ``L`` is a sentinel "no lane" (``-1`` in the
    network's tables becomes ``L`` here), so look-ups need no masking."""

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


def _lane_tables(net: RoadNetwork, p: TrafficParams) -> _Lanes:
    L = net.num_lanes
    succ = net.successors
    has = succ >= 0
    n_succ = has.sum(axis=1)
    # Successor choice: each turning successor with probability turn_probability shared out,
    # the straight ones with the rest.
    turning = has & np.isin(net.turn[np.maximum(succ, 0)],
                            [TurnKind.LEFT, TurnKind.RIGHT, TurnKind.RAMP_OFF])
    straight = has & ~turning
    n_turn = turning.sum(axis=1, keepdims=True)
    n_straight = straight.sum(axis=1, keepdims=True)
    p_turn = np.where(n_straight > 0, p.turn_probability, 1.0) * (n_turn > 0)
    w = (np.where(turning, p_turn / np.maximum(n_turn, 1), 0.0)
         + np.where(straight, (1.0 - p_turn) / np.maximum(n_straight, 1), 0.0))
    cdf = np.cumsum(w, axis=1)
    cdf[:, -1] = np.where(n_succ > 0, 2.0, 0.0)
    succ_s = np.where(has, succ, L)
    # Predecessors: [L, G] table and the single predecessor of each lane.
    rows, cols = np.nonzero(has)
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
    only = np.where(n_succ == 1, succ[:, 0], -1)
    merging = (only >= 0) & (n_pred[np.maximum(only, 0)] >= 2)
    sib = np.where(merging[:, None], preds[np.maximum(only, 0)], L)
    sib = np.where(sib == np.arange(L)[:, None], L, sib)
    crossing = net.turn == net.crossing_turn
    opp = np.where(net.opposing >= 0, net.opposing, L)
    opp_conn = np.where((net.opposing >= 0)[:, :, None], succ_s[np.maximum(net.opposing, 0)], L)
    opp_conn = opp_conn.reshape(L, -1)
    opp_conn = np.where(crossing[np.minimum(opp_conn, L - 1)] & (opp_conn < L), L, opp_conn)
    kappa = net.lanes.max_curvature()
    v_curve = np.maximum(np.sqrt(p.lateral_accel_mps2 / np.maximum(kappa, 1e-5)), 3.0)
    source = np.flatnonzero((n_pred == 0) & ~net.is_junction)
    is_source = np.zeros(L + 1, bool)
    is_source[source] = True
    into_j = (has & net.is_junction[np.maximum(succ, 0)]).any(axis=1)
    # Lanes fed by several lanes, or by a junction connector: vehicles arriving there are not
    # found by the follower search of a lane change, so none ends in their first 30 m.
    from_junction = np.zeros(L, bool)
    from_junction[to[net.is_junction[rows]]] = True
    merged_start = np.where((n_pred >= 2) | from_junction, 30.0, 0.0)
    return _Lanes(
        L=L,
        length=_pad(net.lanes.length_m, 1e9, L),
        base=_pad(net.lanes.base_m, 0.0, L),
        v_curve=_pad(v_curve, 1e3, L),
        succ=_pad(succ_s, L, L),
        cdf=_pad(cdf, 2.0, L),
        left=_pad(np.where(net.left_neighbor >= 0, net.left_neighbor, L), L, L),
        right=_pad(np.where(net.right_neighbor >= 0, net.right_neighbor, L), L, L),
        width=_pad(net.lane_width_m, 3.5, L),
        ends=_pad(net.lane_ends, False, L),
        junction=_pad(net.is_junction, False, L),
        into_junction=_pad(into_j, False, L),
        merged_start=_pad(merged_start, 0.0, L),
        crossing=_pad(crossing, False, L),
        siblings=_pad(sib, L, L),
        has_sib=_pad((sib < L).any(axis=1), False, L),
        single_pred=_pad(single_pred, L, L),
        opposing=_pad(opp, L, L),
        opp_conn=_pad(opp_conn, L, L),
        source=source,
        is_source=is_source,
    )


def _choose(lt: _Lanes, lane: NDArrayInt, u: NDArrayFloat) -> NDArrayInt:
    """A successor of each lane (``L`` at a dead end) for uniforms ``u`` in [0, 1)."""
    cdf = lt.cdf[lane]
    slot = np.zeros(lane.shape[0], np.int64)
    for c in range(cdf.shape[1] - 1):  # a handful of successors at most
        slot += u >= cdf[:, c]
    return lt.succ[lane, slot]


# --------------------------------------------------------------------------------------------
# Initial placement
# --------------------------------------------------------------------------------------------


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


def _spawn(net: RoadNetwork, p: TrafficParams, rng: np.random.Generator, t0_s: float):
    """Initial vehicles on the non-junction lanes: lanes, arc positions, lengths, trucks.

    Free flow at ``density_veh_per_km``; lanes held at a red light start with the queue that
    built up since their green ended (Poisson(inflow x red time) vehicles nose to tail at the
    stop line, replacing the free-flow draws over that stretch).
    """
    road = np.flatnonzero(~net.is_junction & (net.turn != TurnKind.RAMP_OFF))
    lengths = net.lanes.length_m[road]
    mean_gap, min_bumper = _spacing(p)
    kmax = int(np.ceil(lengths.max() / (4.6 + min_bumper))) + 1
    shape = (road.shape[0], kmax)
    length, truck = _draw_sizes(p, rng, shape)
    prev = np.concatenate([np.zeros((shape[0], 1)), length[:, :-1]], axis=1)
    gaps = (min_bumper * rng.uniform(1.0, 1.3, shape)
            + rng.exponential(max(mean_gap - 4.6 - min_bumper, 1.0), shape))
    pos = np.cumsum(0.5 * (length + prev) + gaps, axis=1) - rng.uniform(0.0, mean_gap, (shape[0], 1))
    # Keep half the minimum gap free at both lane ends so vehicles on consecutive lanes do
    # not start on top of each other.
    margin = 0.5 * length + 0.5 * min_bumper
    keep = (pos > margin) & (pos < lengths[:, None] - margin)
    if net.signals is not None and net.signals.lane.size:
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
    lane = np.broadcast_to(road[:, None], shape)[keep]
    return lane, pos[keep], length[keep], truck[keep]


# --------------------------------------------------------------------------------------------
# The simulation
# --------------------------------------------------------------------------------------------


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
    lt = _lane_tables(net, p)
    L = lt.L
    h_rec = dt_s * substeps
    n_rec = (num_steps - 1 + substeps - 1) // substeps + 1  # recorded sim states
    n_burn = int(np.ceil(max(p.burn_in_s, 0.0) / burn_in_step_s - 1e-9))
    t_start = t0_s - max(p.burn_in_s, 0.0)
    times = np.concatenate([t_start + (t0_s - t_start) * np.arange(n_burn) / max(n_burn, 1),
                            t0_s + h_rec * np.arange(n_rec)])
    steps = np.diff(times)
    n_sim = times.shape[0]

    lane0, s_init, len0, truck0 = _spawn(net, p, rng, t_start)
    n_init = lane0.shape[0]
    # Inflow pool: vehicles enter at the source lanes as a Poisson stream of
    # inflow_veh_per_h per lane (a fraction of it on on-ramps) with a 1 s minimum headway,
    # each waiting until there is room behind the last vehicle in.
    src = lt.source
    mean_headway = 3600.0 / max(p.inflow_veh_per_h, 1e-6)
    src_headway = mean_headway / np.where(net.turn[src] == TurnKind.RAMP_ON, p.ramp_inflow_fraction, 1.0)
    span = times[-1] - times[0]
    expected = float((span / src_headway).sum()) if src.size and p.inflow_veh_per_h > 0 else 0.0
    n_pool = int(np.ceil(1.5 * expected)) + 8 if expected > 0 else 0
    pool_len, pool_truck = _draw_sizes(p, rng, n_pool)
    n = n_init + n_pool
    N = n + 1  # row n is a sentinel "no vehicle", far ahead of everyone
    lane = np.concatenate([lane0, np.full(n_pool + 1, L)])
    s = np.concatenate([s_init, np.zeros(n_pool), [1e12]])
    length = np.concatenate([len0, pool_len, [0.0]])
    truck = np.concatenate([truck0, pool_truck, [False]])
    half = 0.5 * length
    width = np.where(truck, rng.uniform(2.4, 2.6, N), np.clip(rng.normal(1.85, 0.08, N), 1.6, 2.1))
    height = np.where(truck, rng.uniform(3.0, 4.0, N), np.clip(rng.normal(1.55, 0.12, N), 1.3, 2.0))
    v0 = np.clip(rng.normal(p.speed_mean_mps, p.speed_std_mps, N), *p.speed_range_mps)
    v0 = np.where(truck, v0 * p.truck_speed_factor, v0)
    T_h = rng.uniform(*p.time_headway_s, N)
    s0 = rng.uniform(*p.min_gap_m, N)
    a_max = rng.uniform(*p.max_accel_mps2, N) * np.where(truck, 0.6, 1.0)
    b_c = rng.uniform(*p.comfort_decel_mps2, N)
    sqrt_ab = 2.0 * np.sqrt(a_max * b_c)
    lc_dur = rng.uniform(*p.lane_change_duration_s, N)
    two_b_stop = 3.0 * b_c  # stopping is possible at 1.5 x the comfortable deceleration
    active = np.arange(N) < n_init
    pool_next = n_init
    spawn_room = float(length[n_init:n].max(initial=0.0)) + p.min_gap_m[1] + 0.5  # any pool vehicle fits
    next_spawn = t_start + rng.uniform(0.0, 1.0, src.size) * (
        1.0 + rng.exponential(1.0, src.size) * np.maximum(src_headway - 1.0, 0.1))

    # Signals at every sim step: [K, L + 1] "lane end is not green" (and merge lane ends).
    block = np.zeros((n_sim, L + 1), bool)
    green = np.ones((n_sim, L + 1), bool)
    if net.signals is not None and net.signals.lane.size:
        st = net.signals.states(times).T  # [K, C]
        block[:, net.signals.lane] = st != SignalState.GO
        green[:, net.signals.lane] = st == SignalState.GO
    block |= lt.ends[None, :]

    nxt = _choose(lt, lane, rng.random(N))
    nxt2 = _choose(lt, nxt, rng.random(N))

    big = 1e9
    ld = _find_leaders(lt, lane, s, half, active, nxt, nxt2)
    # Initial speeds: desired speed, capped by curvature, by the equilibrium speed for the gap
    # ahead, by a stop at a red light and (a few passes along each queue) by what lets a
    # vehicle stop behind its leader.
    room = np.maximum(ld.gap - s0, 0.0)
    v = np.minimum(np.minimum(v0, lt.v_curve[lane]), room / T_h)
    to_line = np.maximum(lt.length[lane] - s - half - 1.0, 0.0)
    v = np.where(block[0][lane], np.minimum(v, np.sqrt(2.0 * b_c * to_line)), v)
    for _ in range(4):
        v = np.minimum(v, np.sqrt(v[ld.ahead] ** 2 + 2.0 * b_c * room))
    v[n] = 0.0
    d = np.zeros(N)
    d_rate = np.zeros(N)
    d0 = np.zeros(N)
    progress = np.ones(N)

    rows = n_rec * substeps
    out_lane = np.zeros((rows, N), np.int64)
    out_s = np.zeros((rows, N))
    out_d = np.zeros((rows, N))
    out_dr = np.zeros((rows, N))
    out_v = np.zeros((rows, N))
    out_active = np.zeros((rows, N), bool)
    out_lc = np.zeros((rows, N), bool)
    rate_lc = p.lane_change_rate_per_min / 60.0 * 2.0  # per s; each direction every other step
    fracs = (np.arange(1, substeps) / substeps)[:, None]

    for k in range(n_sim):
        recording = k >= n_burn
        r = (k - n_burn) * substeps
        if recording:
            out_lane[r], out_s[r], out_d[r], out_dr[r], out_v[r] = lane, s, d, d_rate, v
            out_active[r] = active
            out_lc[r] = progress < 1.0
        if k == n_sim - 1:
            break
        h = steps[k]
        if k > 0:
            ld = _find_leaders(lt, lane, s, half, active, nxt, nxt2)
        lead, ahead, gap = ld.lead, ld.ahead, ld.gap
        v_lead = v[ahead]
        lane_len = lt.length[lane]
        remaining = lane_len - s
        stop_gap = remaining - half

        # --- standing obstacles at the lane end ----------------------------------------------
        must_stop = block[k][lane]
        # A permissive crossing turn yields to oncoming vehicles about to arrive or already in
        # the junction.
        ti = (lt.crossing[nxt] & (remaining < 40.0) & active).nonzero()[0]
        if ti.size:
            opp = lt.opposing[lane[ti]]  # [m, 2]
            fv = ld.last_on[opp]
            d_o = lt.length[opp] - s[fv]
            v_o = v[fv]
            will_go = green[k][opp] | (d_o * two_b_stop[fv] < v_o * v_o)
            conflict = ((fv < n) & ~lt.crossing[nxt[fv]] & will_go
                        & (d_o < p.left_turn_gap_s * np.maximum(v_o, 1.0)))
            oc = lt.opp_conn[lane[ti]]  # [m, K]
            cv = ld.last_on[oc]
            inside = (cv < n) & (s[cv] < lt.length[oc] - 3.0)
            must_stop[ti] |= conflict.any(axis=1) | inside.any(axis=1)
        # Do not enter a junction whose exit has no room for this vehicle.
        beyond = gap - remaining - lt.length[nxt]
        must_stop |= (lt.junction[nxt] & (lead == n) & (beyond < length + 3.0) & (v_lead < 3.0))
        obstacle = must_stop & active & (lt.ends[lane] | (stop_gap * two_b_stop > v * v))

        # --- merging: yield to whoever is nearer the merge point on a sibling lane (or about
        # to enter one and not held at its end), as if it were a leader on the merged lane ---
        here = lt.has_sib[lane]
        mi = ((here | (lt.has_sib[nxt] & (remaining < 40.0))) & active).nonzero()[0]
        if mi.size:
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
            g = np.where((j < n) & (r_j < r_i[:, None]) & (j != mi[:, None]), g, big)
            best = np.argmin(g, axis=1)
            pick = np.arange(mi.size)
            gm = g[pick, best]
            closer = gm < gap[mi]
            mc = mi[closer]
            gap[mc] = gm[closer]
            v_lead[mc] = v[j[pick, best][closer]]

        # --- desired speed: curvature limits here and on the next lane ----------------------
        v_des = np.minimum(np.minimum(v0, lt.v_curve[lane]),
                           np.sqrt(lt.v_curve[nxt] ** 2 + 2.0 * b_c * np.maximum(remaining, 0.0)))
        v_des = np.maximum(v_des, 0.5)

        # --- IDM behind the leading vehicle; a standing obstacle brakes at the deceleration
        # that stops just before it (IDM over-reacts to an obstacle that appears at a short
        # distance, such as a signal turning yellow) ---------------------------------------
        free = 1.0 - (v / v_des) ** 4
        s_star = s0 + np.maximum(0.0, v * T_h + v * (v - v_lead) / sqrt_ab)
        acc = a_max * (free - (s_star / np.maximum(gap, 0.1)) ** 2)
        oi = obstacle.nonzero()[0]
        if oi.size:
            vo, sg = v[oi], stop_gap[oi]
            b_req = vo * vo / (2.0 * np.maximum(sg - 1.0, 0.05))
            s_star_o = s0[oi] + vo * T_h[oi] + vo * vo / sqrt_ab[oi]
            a_idm_o = a_max[oi] * (free[oi] - (s_star_o / np.maximum(sg, 0.1)) ** 2)
            a_obs = np.where(b_req > 0.3 * b_c[oi], -1.05 * b_req, a_idm_o)
            acc[oi] = np.minimum(acc[oi], a_obs)
        acc = np.clip(acc, -p.max_decel_mps2, a_max)
        v_new = np.maximum(v + acc * h, 0.0)
        v_new[n] = 0.0
        # Exact constant-acceleration step (the acceleration a stopping vehicle actually had).
        ds = 0.5 * (v + v_new) * h

        # --- lateral motion of lane changes in progress --------------------------------------
        d_old = d
        if (progress < 1.0).any():
            progress = np.minimum(progress + h / lc_dur * np.clip(v / 3.0, 0.2, 1.0), 1.0)
            u = progress
            d = d0 * (1.0 - u * u * (3.0 - 2.0 * u))
            d_rate = np.where(u < 1.0, -d0 * 6.0 * u * (1.0 - u) / lc_dur, 0.0)

        # --- the states between this step and the next, on the current lane ------------------
        if recording and substeps > 1:
            sl = slice(r + 1, r + substeps)
            s_f = s + h * fracs * (v + 0.5 * fracs * (v_new - v))  # [substeps - 1, N]
            over = s_f >= lane_len
            ln_f = np.where(over, nxt, lane)
            out_lane[sl] = ln_f
            out_s[sl] = np.where(over, s_f - lane_len, s_f)
            out_d[sl] = d_old + fracs * (d - d_old)
            out_dr[sl] = d_rate
            out_v[sl] = v + fracs * (v_new - v)
            out_active[sl] = active & (ln_f < L)
            out_lc[sl] = progress < 1.0
        s_prev = s
        s = s + ds
        v = v_new

        # --- new lane changes: left on even steps, right on odd steps ------------------------
        go_left = k % 2 == 0
        # Draw for everyone, then look closer only at those whose draw could succeed.
        u_lc = rng.random(N)
        ci = (((u_lc < 5.0 * rate_lc * h) | (lt.ends[lane] & go_left)) & active
              & (progress >= 1.0)).nonzero()[0]
        if ci.size:
            lc_lane = lane[ci]
            tgt_ci = (lt.left if go_left else lt.right)[lc_lane]
            n_avail = (lt.left[lc_lane] < L).astype(float) + (lt.right[lc_lane] < L)
            slow_leader = (lead[ci] < n) & (gap[ci] < 50.0) & (v_lead[ci] < v0[ci] - 3.0)
            p_try = rate_lc * h / np.maximum(n_avail, 1.0) * np.where(slow_leader, 5.0, 1.0)
            mandatory_ci = lt.ends[lc_lane] & go_left
            want = (tgt_ci < L) & (mandatory_ci | ((u_lc[ci] < p_try) & (v[ci] > 3.0)))
            ci = ci[want]
        if ci.size:
            tg = tgt_ci[want]
            mandatory_ci = mandatory_ci[want]
            st_ = net.lanes.transfer(s_prev[ci], lane[ci], tg)
            ok = ~lt.ends[tg] & (mandatory_ci | ~lt.into_junction[tg]
                                 | (lt.length[tg] - st_ > v[ci] * lc_dur[ci] + 10.0))
            key_t = lt.base[tg] + st_
            pos = np.searchsorted(ld.key_sorted, key_t)
            # New leader and follower on the target lane, else on the lane after / before it.
            la = ld.order[np.minimum(pos, n)]
            la = np.where(lane[la] == tg, la, n)
            fo = ld.order[np.maximum(pos - 1, 0)]
            fo = np.where((pos > 0) & (lane[fo] == tg) & active[fo], fo, n)
            la_next = ld.first_on[lt.succ[tg, 0]]
            lead_pos = np.where(la < n, s[la], lt.length[tg] + s[la_next])
            la = np.where(la < n, la, la_next)
            fo_prev = ld.last_on[lt.single_pred[tg]]
            foll_pos = np.where(fo < n, s[fo], s[fo_prev] - lt.length[lt.single_pred[tg]])
            fo = np.where(fo < n, fo, fo_prev)
            vc = v[ci]
            st_ = st_ + ds[ci]  # where it will be, as the others already moved this step
            g_lead = lead_pos - st_ - half[la] - half[ci]
            ok &= g_lead > s0[ci] + 0.5 * vc + np.maximum(vc - v[la], 0.0) * 1.5
            vf = v[fo]
            g_foll = np.where(fo < n, st_ - foll_pos - half[fo] - half[ci], big)
            ok &= g_foll > s0[fo] + 0.8 * vf + np.maximum(vf - vc, 0.0) * 2.0
            ok &= st_ >= lt.merged_start[tg]
            ci, tg, st_ = ci[ok], tg[ok], st_[ok]
            if ci.size:
                wsum = 0.5 * (lt.width[lane[ci]] + lt.width[tg])
                d0[ci] = -wsum if go_left else wsum
                d[ci] = d0[ci]
                progress[ci] = 0.0
                lane[ci] = tg
                s[ci] = st_
                nxt[ci] = _choose(lt, tg, rng.random(ci.size))
                nxt2[ci] = _choose(lt, nxt[ci], rng.random(ci.size))

        # --- move on to the successor lane at a lane end ------------------------------------
        for _ in range(4):
            oi = (active & (s >= lt.length[lane])).nonzero()[0]
            if not oi.size:
                break
            gone = nxt[oi] == L
            active[oi[gone]] = False
            oi = oi[~gone]
            s[oi] -= lt.length[lane[oi]]
            lane[oi] = nxt[oi]
            nxt[oi] = nxt2[oi]
            nxt2[oi] = _choose(lt, nxt[oi], rng.random(oi.size))
        s[n] = 1e12

        # --- inflow at the source lanes ------------------------------------------------------
        if pool_next < n and k % 2 == 1:
            t_next = times[k + 1]
            on_src = (active & lt.is_source[lane]).nonzero()[0]
            rear = np.full(L + 1, np.inf)
            np.minimum.at(rear, lane[on_src], s[on_src] - half[on_src])
            room_in = rear[src]
            due = ((t_next >= next_spawn) & (room_in >= spawn_room)).nonzero()[0]
            due = due[: n - pool_next]
            if due.size:
                new = pool_next + np.arange(due.size)
                pool_next += due.size
                sl = src[due]
                lane[new] = sl
                s[new] = half[new] + 0.1
                v_first = v[ld.first_on[sl]]
                free_gap = np.maximum(room_in[due] - length[new] - 0.1 - s0[new], 0.0)
                v[new] = np.minimum(np.minimum(v0[new], lt.v_curve[sl]),
                                    np.minimum(np.sqrt(np.minimum(v_first, big) ** 2
                                                       + 2.0 * b_c[new] * free_gap),
                                               free_gap / T_h[new]))
                active[new] = True
                nxt[new] = _choose(lt, sl, rng.random(due.size))
                nxt2[new] = _choose(lt, nxt[new], rng.random(due.size))
                next_spawn[due] = np.maximum(next_spawn[due], t_next - 1.0) + 1.0 + (
                    rng.exponential(1.0, due.size) * np.maximum(src_headway[due] - 1.0, 0.1))

    keep = slice(0, num_steps)
    size = np.stack([length, width, height], axis=1)[:n]
    return VehicleTrace(
        lane=np.where(out_active[keep, :n].T, out_lane[keep, :n].T, -1),
        s_m=np.ascontiguousarray(out_s[keep, :n].T),
        offset_m=np.ascontiguousarray(out_d[keep, :n].T),
        offset_rate_mps=np.ascontiguousarray(out_dr[keep, :n].T),
        speed_mps=np.ascontiguousarray(out_v[keep, :n].T),
        active=np.ascontiguousarray(out_active[keep, :n].T),
        changing_lane=np.ascontiguousarray(out_lc[keep, :n].T) & np.ascontiguousarray(out_active[keep, :n].T),
        size_m=size,
        is_truck=truck[:n],
    )


@dataclass
class _Leaders:
    """Who is ahead of whom, from one sort of all vehicles along the global lane axis.

    Vehicle index ``n`` (the sentinel row) means "none"."""

    key_sorted: NDArrayFloat  # [N] sorted positions on the global axis (inf: inactive)
    order: NDArrayInt  # [N] vehicles in that order
    lead: NDArrayInt  # [N] next vehicle on the same lane
    first_on: NDArrayInt  # [L + 1] vehicle nearest the start of each lane
    last_on: NDArrayInt  # [L + 1] vehicle nearest the end of each lane
    ahead: NDArrayInt  # [N] leader on this lane or on the next two lanes of the route
    gap: NDArrayFloat  # [N] bumper-to-bumper gap to ``ahead`` (huge if none)


def _find_leaders(lt: _Lanes, lane, s, half, active, nxt, nxt2) -> _Leaders:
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
    return _Leaders(key[order], order, lead, first_on, last_on, ahead, gap)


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
            falling off with the fourth power of the distance (0 at the ego).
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
    p_drop = sensor.dropout_at_range * np.clip(dist / sensor.sensor_range_m, 0.0, 1.0) ** 4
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
