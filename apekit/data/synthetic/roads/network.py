"""The road network: lane graph, map furniture and fixed-time signal plan."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Optional, Sequence, Tuple

import numpy as np

from apekit.data.schema import MapFeatures, MapFeatureType
from apekit.data.synthetic.roads.polylines import PolylineSet
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


class TurnKind(IntEnum):
    """What a lane does, for routing: ordinary road lanes are ``ROAD``."""

    ROAD = 0
    STRAIGHT = 1  # straight junction connector
    LEFT = 2  # left-turn junction connector
    RIGHT = 3  # right-turn junction connector
    RAMP_ON = 4  # on-ramp feeding an auxiliary lane
    RAMP_OFF = 5  # off-ramp diverging from a kerb lane

    @property
    def is_turn(self) -> bool:
        return self in (TurnKind.LEFT, TurnKind.RIGHT, TurnKind.RAMP_OFF)


class SignalState(IntEnum):
    """Signal state codes, numbered as Waymo's ``TrafficSignalLaneState``."""

    UNKNOWN = 0
    STOP = 4
    CAUTION = 5
    GO = 6


@dataclass(frozen=True)
class SignalPlan:
    """Fixed-time two-phase signals.

    Phase group 0 gets ``green_s[j, 0]`` of green, then ``yellow_s`` of caution and
    ``all_red_s`` of all-red; then group 1 the same. ``offset_s`` shifts each junction's cycle.

    Attributes:
        lane: ``[C]`` controlled lanes (lane rows of the network; the lanes entering a
            junction, stopped at their end point).
        junction: ``[C]`` junction of each controlled lane.
        group: ``[C]`` phase group (0 or 1) of each controlled lane.
        green_s: ``[J, 2]`` green time of each group, seconds.
        offset_s: ``[J]`` cycle offset, seconds.
        yellow_s, all_red_s: seconds.
    """

    lane: NDArrayInt
    junction: NDArrayInt
    group: NDArrayInt
    green_s: NDArrayFloat
    offset_s: NDArrayFloat
    yellow_s: float = 3.0
    all_red_s: float = 1.0

    def _timing(self) -> Tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """``[C]`` cycle length, start of the lane's green in the cycle, and its green time."""
        g = self.green_s[self.junction]  # [C, 2]
        y, r = self.yellow_s, self.all_red_s
        cycle = g.sum(axis=1) + 2 * (y + r)
        start = np.where(self.group == 0, 0.0, g[:, 0] + y + r)
        return cycle, start, g[np.arange(len(self.group)), self.group]

    def states(self, times_s: NDArrayFloat) -> NDArrayInt:
        """``[C, T]`` int8 :class:`SignalState` codes at ``times_s`` (``[T]`` seconds)."""
        cycle, start, green = self._timing()
        tau = (np.asarray(times_s)[None, :] + self.offset_s[self.junction][:, None]) % cycle[:, None]
        rel = (tau - start[:, None]) % cycle[:, None]
        out = np.full(tau.shape, SignalState.STOP, np.int8)
        out[rel < green[:, None] + self.yellow_s] = SignalState.CAUTION
        out[rel < green[:, None]] = SignalState.GO
        return out

    def red_elapsed_s(self, time_s: float) -> NDArrayFloat:
        """``[C]`` seconds since each controlled lane's green ended (0 while green)."""
        cycle, start, green = self._timing()
        rel = (time_s + self.offset_s[self.junction] - start) % cycle
        return np.maximum(rel - green, 0.0)


@dataclass(frozen=True)
class RoadNetwork:
    """A lane graph with its map furniture.

    Shapes: ``L`` lanes, ``S`` max successors, ``F`` non-lane map features.

    Attributes:
        kind: ``"urban_grid"`` or ``"highway"``.
        lanes: the lane centre lines (:class:`PolylineSet` of ``L`` polylines).
        lane_type: ``[L]`` :class:`MapFeatureType` codes.
        lane_width_m: ``[L]`` lane widths.
        turn: ``[L]`` :class:`TurnKind` codes.
        is_junction: ``[L]`` lane lies inside a junction (connector lanes).
        successors: ``[L, S]`` successor lanes, ``-1`` padded.
        left_neighbor, right_neighbor: ``[L]`` same-direction neighbour lanes sharing the
            sampling, ``-1`` if none.
        lane_ends: ``[L]`` the lane ends in a merge taper: vehicles on it must change to the
            left neighbour and treat the end as an obstacle.
        opposing: ``[L, 2]`` for lanes entering a junction: the lanes entering it from the
            opposite side (what a permissive left turn yields to), ``-1`` padded.
        features: the non-lane map features (road lines, edges, crosswalks), ``F`` polylines.
        feature_type: ``[F]`` :class:`MapFeatureType` codes.
        bike_lanes: cyclist paths (also exported as ``LANE_BIKE_LANE`` map features).
        walkways: pedestrian paths along sidewalks (not map features).
        signals: the signal plan, or ``None``.
        focus_m: ``[2]`` where the ego vehicle should start (a junction approach or a point on
            the main carriageway).
        left_hand_traffic: vehicles keep left (a :meth:`mirrored` network).
    """

    kind: str
    lanes: PolylineSet
    lane_type: NDArrayInt
    lane_width_m: NDArrayFloat
    turn: NDArrayInt
    is_junction: NDArrayBool
    successors: NDArrayInt
    left_neighbor: NDArrayInt
    right_neighbor: NDArrayInt
    lane_ends: NDArrayBool
    opposing: NDArrayInt
    features: PolylineSet
    feature_type: NDArrayInt
    bike_lanes: PolylineSet
    walkways: PolylineSet
    signals: Optional[SignalPlan]
    focus_m: NDArrayFloat
    left_hand_traffic: bool = False

    @property
    def num_lanes(self) -> int:
        return self.lanes.num_polylines

    @property
    def crossing_turn(self) -> TurnKind:
        """The turn that crosses opposing traffic (left when driving on the right)."""
        return TurnKind.RIGHT if self.left_hand_traffic else TurnKind.LEFT

    def predecessor_count(self) -> NDArrayInt:
        """``[L]`` number of lanes listing each lane as a successor."""
        s = self.successors[self.successors >= 0]
        return np.bincount(s, minlength=self.num_lanes)

    def map_features(self, near_m: Optional[NDArrayFloat] = None,
                     radius_m: float = np.inf) -> Tuple[MapFeatures, NDArrayBool]:
        """Map features: lanes (ids ``0..L-1``), bike lanes, then road lines / edges /
        crosswalks (ids continue), z = 0.

        With ``near_m`` (``[2]``), only the features with a point within ``radius_m`` of it.
        Returns the features and a mask over all feature ids (``True`` for the ones kept).
        """
        sets = [self.lanes, self.bike_lanes, self.features]
        types = np.concatenate([
            self.lane_type.astype(np.int8),
            np.full(self.bike_lanes.num_polylines, MapFeatureType.LANE_BIKE_LANE, np.int8),
            self.feature_type.astype(np.int8),
        ])
        pts = np.concatenate([s.points_m for s in sets], axis=0)
        counts = np.concatenate([s.counts for s in sets])
        if near_m is None:
            keep = np.ones(types.shape[0], bool)
        else:
            d2 = (pts[:, 0] - near_m[0]) ** 2 + (pts[:, 1] - near_m[1]) ** 2
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            keep = np.logical_or.reduceat(d2 <= radius_m**2, starts)
            pts = pts[np.repeat(keep, counts)]
            counts = counts[keep]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        pts3 = np.zeros((pts.shape[0], 3))
        pts3[:, :2] = pts
        ids = tuple(str(int(i)) for i in np.flatnonzero(keep))
        return MapFeatures(ids, types[keep], pts3, offsets), keep

    def mirrored(self) -> "RoadNetwork":
        """The mirror image across the x axis: right-hand traffic becomes left-hand traffic
        (a right turn becomes a left turn and neighbours swap sides)."""
        turn = self.turn.copy()
        turn[self.turn == TurnKind.LEFT] = TurnKind.RIGHT
        turn[self.turn == TurnKind.RIGHT] = TurnKind.LEFT
        return RoadNetwork(
            self.kind, self.lanes.mirrored(), self.lane_type, self.lane_width_m, turn,
            self.is_junction, self.successors, self.right_neighbor, self.left_neighbor,
            self.lane_ends, self.opposing, self.features.mirrored(), self.feature_type,
            self.bike_lanes.mirrored(), self.walkways.mirrored(), self.signals,
            self.focus_m * np.array([1.0, -1.0]), not self.left_hand_traffic,
        )


def successor_table(pairs: Sequence[Tuple[int, int]], num_lanes: int) -> NDArrayInt:
    """``[L, S]`` successor table (``-1`` padded, sorted) from ``(lane, successor)`` pairs."""
    if not pairs:
        return np.full((num_lanes, 1), -1, np.int64)
    arr = np.asarray(pairs, np.int64).reshape(-1, 2)
    order = np.lexsort((arr[:, 1], arr[:, 0]))
    arr = arr[order]
    cnt = np.bincount(arr[:, 0], minlength=num_lanes)
    width = max(int(cnt.max()), 1)
    table = np.full((num_lanes, width), -1, np.int64)
    first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    slot = np.arange(arr.shape[0]) - first[arr[:, 0]]
    table[arr[:, 0], slot] = arr[:, 1]
    return table
