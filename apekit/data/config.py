"""Configuration of the sample builder (what UniTraj keeps in ``config.yaml`` + method YAMLs).

Named presets mirror UniTraj's defaults and the APE paper's horizon:

- ``unitraj-mtr``: UniTraj's ``MTR.yaml``: past 21 / future 60 steps at 10 Hz, 64 agents, 768
  polylines × 20 points, map built by UniTraj's ``manually_split_lane: True`` rule
  (``map_selection="unitraj_split"``).
- ``unitraj-wayformer``: UniTraj's ``wayformer.yaml``: past 21 / future 60, 32 agents, 384
  polylines × 30 points, map built by UniTraj's ``manually_split_lane: False`` rule
  (``map_selection="unitraj_box"``, ``map_range: 100``).
- ``paper``: the APE paper's 8 s horizon: past 11 / future 80 steps, 64 agents, 768 × 20
  (apekit's own map pieces, ``map_selection="pieces"``).
- ``small``: a light setting for CPU training of the ``small`` experts: past 11 / future 80,
  32 agents, 128 polylines × 20 points (apekit's own map pieces).

The two ``unitraj-*`` presets also take UniTraj's other input rules (:data:`UNITRAJ_RULES`):
map z zeroed, ``center_objects_type`` a numpy array, UniTraj's Kalman filter for
``kalman_difficulty`` and its trajectory classifier. Where UniTraj has a defect the presets keep
apekit's documented choice and a field switches (``docs/data.md``, "UniTraj's rules").
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Any, Dict, Tuple

from apekit.data.schema import ObjectType


#: The values of ``BuilderConfig.map_encoding`` (:mod:`apekit.data.map_encoding`).
MAP_ENCODINGS: Tuple[str, ...] = ("onehot", "type_index", "point_index")

#: Allowed values of the string fields of :class:`BuilderConfig`.
_CHOICES: Dict[str, Tuple[str, ...]] = {
    "map_encoding": MAP_ENCODINGS,
    "map_selection": ("pieces", "unitraj_box", "unitraj_split"),
    "map_z": ("keep", "zero", "unitraj"),
    "kalman_difficulty": ("apekit", "unitraj"),
    "trajectory_type_rules": ("current", "legacy", "unitraj"),
}


@dataclass(frozen=True)
class BuilderConfig:
    """How scenarios become samples.

    Attributes:
        past_len: history steps T, the current step included (index T-1 of the history).
        future_len: future steps F after the current step.
        dt_s: step length of the samples in seconds; sources at another rate are resampled.
        max_num_agents: N, agents kept per sample (the centre agent first, then by distance).
        max_num_roads: R, map polyline segments kept per sample (nearest first).
        num_points_per_polyline: P, points per segment.
        point_spacing_m: map polylines are resampled to this spacing (metres) before splitting.
        map_range_m: segments farther than this from the centre agent are never kept (metres).
        object_types: centre-agent types when the source has no ``tracks_to_predict``.
        min_valid_fraction: a fallback centre agent needs this share of valid steps in its
            window (past + future).
        min_moving_distance_m: a fallback vehicle must move at least this far in its window.
        min_future_valid_steps: a centre agent needs at least this many valid future steps.
        windows: ``"auto"`` (the source's current step when it designates tracks to predict,
            sliding windows otherwise), ``"source"`` or ``"sliding"``.
        window_stride: steps between sliding windows.
        zero_masked_attributes: zero z and size in ``obj_trajs`` as UniTraj does by default
            (``masked_attributes: ['z_axis', 'size']``).
        map_selection: how map polylines are built and chosen per sample:
            ``"pieces"`` (apekit's: features resampled at ``point_spacing_m`` with their end
            point, cut into P-point pieces, the R nearest pieces within ``map_range_m`` of the
            agent); ``"unitraj_box"`` (UniTraj's ``manually_split_lane: False``: whole features,
            their stretches inside a ±``map_range_m`` box centred ``map_center_offset_m`` ahead
            of the agent, thinned to P points, the R nearest that point);
            ``"unitraj_split"`` (UniTraj's ``manually_split_lane: True``: the map's points broken
            at gaps over ``map_break_distance_m`` into P-point pieces, the R nearest the point
            ``map_center_offset_m`` ahead, all of them in map order when they are no more
            than R). Details: ``docs/data.md``.
        map_center_offset_m: the unitraj rules measure from this point ahead of the agent
            (UniTraj's ``center_offset_of_map: [30, 0]``).
        map_break_distance_m: ``"unitraj_split"`` breaks polylines where consecutive points are
            farther apart (UniTraj's ``vector_break_dist_thresh``).
        map_z: ``map_polylines`` z: ``"keep"`` (z relative to the agent in columns 2 and 8),
            ``"zero"`` (columns 2 and 8 zeroed: UniTraj's ``masked_attributes: z_axis`` applied
            to the point and to its previous point), ``"unitraj"`` (column 2 only, exactly as
            UniTraj, whose column 8 keeps the previous point's relative z).
        center_objects_type_numpy: ``center_objects_type`` is a numpy int64 array in the batch
            (UniTraj's ``collate_fn`` does this; its MTR indexes a dict with it) instead of a
            torch tensor.
        kalman_difficulty: ``"apekit"`` (a constant-velocity Kalman filter over the whole
            history, :func:`apekit.data.difficulty.kalman_difficulty`) or ``"unitraj"``
            (UniTraj's ``estimate_kalman_filter`` over the trailing valid history,
            :func:`apekit.data.difficulty.kalman_difficulty_unitraj`).
        map_encoding: ``"onehot"`` (UniTraj's ``map_polylines`` ``[B, R, P, 29]``),
            ``"type_index"`` (``map_polylines`` ``[B, R, P, 9]`` and ``map_polylines_type``
            ``[B, R, P]`` int8: a third of the bytes, faster to assemble) or ``"point_index"``
            (a table of the batch's world-frame map points and ``[B, R, P]`` indices into it,
            gathered into the agent frame on the model's device, :mod:`apekit.data.map_points`).
            The built-in experts read each; :func:`apekit.data.map_encoding.with_dense_map`
            turns either compact one into the one-hot layout. A batch-time choice: all share one
            cache.
        trajectory_type_rules: ``"current"`` or ``"legacy"`` (Waymo's thresholds on the track's
            heading, :mod:`apekit.data.trajectory_type`) or ``"unitraj"`` (the legacy thresholds
            on the heading of the last future step's displacement, as UniTraj's
            ``get_trajectory_type``).
    """

    past_len: int = 21
    future_len: int = 60
    dt_s: float = 0.1
    max_num_agents: int = 64
    max_num_roads: int = 768
    num_points_per_polyline: int = 20
    point_spacing_m: float = 0.5
    map_range_m: float = 100.0
    object_types: Tuple[str, ...] = ("VEHICLE",)
    min_valid_fraction: float = 0.5
    min_moving_distance_m: float = 2.0
    min_future_valid_steps: int = 1
    windows: str = "auto"
    window_stride: int = 10
    zero_masked_attributes: bool = True
    map_selection: str = "pieces"
    map_center_offset_m: float = 30.0
    map_break_distance_m: float = 1.0
    map_z: str = "keep"
    center_objects_type_numpy: bool = False
    kalman_difficulty: str = "apekit"
    trajectory_type_rules: str = "current"
    map_encoding: str = "onehot"

    def __post_init__(self) -> None:
        for name in ("past_len", "future_len", "max_num_agents", "max_num_roads",
                     "num_points_per_polyline", "window_stride", "min_future_valid_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"BuilderConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.num_points_per_polyline < 2:
            raise ValueError("BuilderConfig.num_points_per_polyline must be >= 2")
        if self.dt_s <= 0 or self.point_spacing_m <= 0 or self.map_range_m <= 0:
            raise ValueError("BuilderConfig.dt_s, point_spacing_m and map_range_m must be > 0")
        if self.windows not in ("auto", "source", "sliding"):
            raise ValueError(f"BuilderConfig.windows must be auto, source or sliding, not {self.windows!r}")
        for name, allowed in _CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"BuilderConfig.{name} must be one of {list(allowed)}, not {getattr(self, name)!r}")
        if not self.map_break_distance_m > 0 or not abs(self.map_center_offset_m) < 1e5:
            raise ValueError("BuilderConfig.map_break_distance_m must be > 0 and map_center_offset_m finite")
        for t in self.object_types:
            if t.upper() not in ObjectType.__members__:
                raise ValueError(f"unknown object type {t!r} in BuilderConfig.object_types")
        object.__setattr__(self, "object_types", tuple(t.upper() for t in self.object_types))

    @property
    def object_type_codes(self) -> Tuple[int, ...]:
        return tuple(int(ObjectType[t]) for t in self.object_types)

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["object_types"] = list(self.object_types)
        return d

    def fingerprint(self) -> str:
        """Stable hash of every field (part of the cache key)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    def replace(self, **changes: Any) -> "BuilderConfig":
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(f"unknown BuilderConfig field(s): {sorted(unknown)}")
        return dataclasses.replace(self, **changes)


#: UniTraj's input rules, shared by the ``unitraj-*`` presets (``docs/data.md``).
UNITRAJ_RULES: Dict[str, Any] = dict(
    map_z="zero", center_objects_type_numpy=True, kalman_difficulty="unitraj", trajectory_type_rules="unitraj",
)

PRESETS: Dict[str, BuilderConfig] = {
    "unitraj-mtr": BuilderConfig(map_selection="unitraj_split", **UNITRAJ_RULES),
    "unitraj-wayformer": BuilderConfig(max_num_agents=32, max_num_roads=384, num_points_per_polyline=30,
                                       map_selection="unitraj_box", **UNITRAJ_RULES),
    "paper": BuilderConfig(past_len=11, future_len=80),
    "small": BuilderConfig(past_len=11, future_len=80, max_num_agents=32, max_num_roads=128),
}


def builder_config(preset: str = "unitraj-mtr", **overrides: Any) -> BuilderConfig:
    """A named preset with keyword overrides; unknown presets or fields raise ``ValueError``."""
    try:
        base = PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown builder preset {preset!r}; known: {sorted(PRESETS)}") from None
    return base.replace(**overrides) if overrides else base
