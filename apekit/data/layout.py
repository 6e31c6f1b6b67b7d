"""The UniTraj batch layout in one place: named columns, shapes, geometry and the accessors
every expert, router and metric reads a batch through.

Symbols: B batch, N ``max_num_agents``, T ``past_len``, F ``future_len``, R ``max_num_roads``,
P points per polyline (``../shared/specs/unitraj-batch.md``). Nothing else in apekit should
write a column number of ``obj_trajs`` or ``map_polylines``: the collate step writes through these
names and the experts read through them.

Columns (an ``int`` names one column, a ``slice`` a range; index the last dimension):

- :func:`agent_columns` ``(T)`` → :class:`AgentColumns`, the ``18 + T`` columns of ``obj_trajs``
  ``[B, N, T, 18 + T]``: ``position`` 0:3 (``xy`` 0:2, ``z`` 2) · ``size`` 3:6 (l, w, h) ·
  ``type_onehot`` 6:9 (``vehicle`` 6, ``pedestrian`` 7, ``cyclist`` 8) · ``is_centre`` 9 ·
  ``is_sdc`` 10 · ``time_onehot`` 11:11+T · ``timestamp`` 11+T (s) · ``heading_sin`` 12+T,
  ``heading_cos`` 13+T (``heading_sincos`` 12+T:14+T) · ``velocity`` 14+T:16+T (``vx``, ``vy``) ·
  ``acceleration`` 16+T:18+T (``ax``, ``ay``). ``static`` = (0:11, 11+T:18+T), the 18 columns
  besides the time one-hot. :func:`agent_feature_dim` ``(T) = 18 + T``.
- :data:`MAP` (:class:`MapColumns`), the 29 columns of ``map_polylines`` ``[B, R, P, 29]``:
  ``position`` 0:3 · ``direction`` 3:6 (unit) · ``prev_position`` 6:9 · ``type_onehot`` 9:29
  (column ``type_offset + code``, 20 :class:`~apekit.data.schema.MapFeatureType` codes).
- :data:`WORLD` (:class:`WorldStateColumns`), the 10 columns of ``center_objects_world``
  ``[B, 10]``, ``center_gt_trajs_src`` ``[B, T+F, 10]`` and the stored track states:
  ``position`` 0:3 · ``size`` 3:6 · ``heading`` 6 · ``velocity`` 7:9 · ``valid`` 9.
- :data:`FUTURE` (:class:`FutureStateColumns`), the 4 columns of ``center_gt_trajs``
  ``[B, F, 4]`` and ``obj_trajs_future_state`` ``[B, N, F, 4]``: ``xy`` 0:2 · ``velocity`` 2:4.

Accessors (each takes a collated batch ``{"batch_size", "input_dict"}`` or its ``input_dict``):

- :func:`ground_truth` → ``(xy [B, F, 2], valid [B, F] bool)``, the centre agent's future
  (the canonical one; ``apekit.routing.ranking.ground_truth`` is to delegate here).
- :func:`centre_state` → :class:`CentreState`, the centre agent's last observed (or current)
  state in the centre frame.
- :func:`dt_s` → ``[B]`` step length (s) from the ``dt_s`` key; a batch without the key (a batch
  from UniTraj's own pipeline) gets :data:`DEFAULT_DT_S` = 0.1 s, UniTraj's fixed 10 Hz, unless
  ``default=None`` is passed, which makes the missing key an error naming it.

Geometry: :class:`BatchGeometry` (sizes of a batch; ``from_builder``, ``from_batch``) and
:data:`BATCH_SPEC` (key → dtype and shape in named dimensions, resolved by
:meth:`BatchGeometry.dims`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar, Dict, Mapping, Optional, Tuple, Union

import numpy as np
import torch

from apekit.data.schema import NUM_MAP_FEATURE_TYPES
from apekit.errors import InvalidValueError, MissingFieldError

__all__ = [
    "AGENT_STATIC_DIM", "MAP_FEATURE_DIM", "WORLD_STATE_DIM", "FUTURE_STATE_DIM", "DEFAULT_DT_S",
    "XY", "AgentColumns", "MapColumns", "WorldStateColumns", "FutureStateColumns", "MAP", "WORLD", "FUTURE",
    "agent_columns", "agent_columns_of", "agent_feature_dim", "past_len_from_agent_feature_dim",
    "CentreState", "centre_state", "ground_truth", "dt_s", "BatchGeometry", "BATCH_SPEC",
    "apply_geometry", "expert_past_len",
]

#: Columns of ``obj_trajs`` besides the ``T`` time-step one-hot.
AGENT_STATIC_DIM = 18
#: Step length (s) assumed for a batch without a ``dt_s`` key: UniTraj's 10 Hz.
DEFAULT_DT_S = 0.1


# --------------------------------------------------------------------------- columns
@dataclass(frozen=True)
class AgentColumns:
    """The ``18 + T`` columns of ``obj_trajs`` for ``past_len`` T (module docstring)."""

    past_len: int

    position: ClassVar[slice] = slice(0, 3)
    xy: ClassVar[slice] = slice(0, 2)
    x: ClassVar[int] = 0
    y: ClassVar[int] = 1
    z: ClassVar[int] = 2
    size: ClassVar[slice] = slice(3, 6)
    type_onehot: ClassVar[slice] = slice(6, 9)
    vehicle: ClassVar[int] = 6
    pedestrian: ClassVar[int] = 7
    cyclist: ClassVar[int] = 8
    is_centre: ClassVar[int] = 9
    is_sdc: ClassVar[int] = 10
    #: First column of the time-step one-hot (everything before it is T-independent).
    time_onehot_start: ClassVar[int] = 11

    def __post_init__(self) -> None:
        if isinstance(self.past_len, bool) or int(self.past_len) != self.past_len or self.past_len < 1:
            raise ValueError(f"past_len must be a positive integer, got {self.past_len!r}")
        object.__setattr__(self, "past_len", int(self.past_len))

    @classmethod
    def of(cls, obj_trajs: Any) -> "AgentColumns":
        """The layout of an ``obj_trajs`` ``[..., T, 18 + T]`` (T from its shape).

        Raises:
            InvalidValueError: the last dimension is not ``18 + T`` (names ``obj_trajs``).
        """
        shape = tuple(obj_trajs.shape)
        if len(shape) < 2 or shape[-1] != agent_feature_dim(shape[-2]):
            raise InvalidValueError(
                f"obj_trajs has shape {list(shape)}; its last dimension must be 18 + T (T = past_len = "
                f"shape[-2])", field="obj_trajs")
        return agent_columns(shape[-2])

    @property
    def dim(self) -> int:
        """``18 + T``."""
        return AGENT_STATIC_DIM + self.past_len

    @property
    def time_onehot(self) -> slice:
        return slice(11, 11 + self.past_len)

    @property
    def timestamp(self) -> int:
        return 11 + self.past_len

    @property
    def heading_sin(self) -> int:
        return 12 + self.past_len

    @property
    def heading_cos(self) -> int:
        return 13 + self.past_len

    @property
    def heading_sincos(self) -> slice:
        """sin, cos of the heading relative to the centre agent's current heading."""
        return slice(12 + self.past_len, 14 + self.past_len)

    @property
    def velocity(self) -> slice:
        return slice(14 + self.past_len, 16 + self.past_len)

    @property
    def vx(self) -> int:
        return 14 + self.past_len

    @property
    def vy(self) -> int:
        return 15 + self.past_len

    @property
    def acceleration(self) -> slice:
        return slice(16 + self.past_len, 18 + self.past_len)

    @property
    def ax(self) -> int:
        return 16 + self.past_len

    @property
    def ay(self) -> int:
        return 17 + self.past_len

    @property
    def static(self) -> Tuple[slice, slice]:
        """The two ranges around the time one-hot, ``(0:11, 11+T:18+T)``: 18 columns together."""
        return slice(0, self.time_onehot_start), slice(self.timestamp, self.dim)


@lru_cache(maxsize=None)
def agent_columns(past_len: int) -> AgentColumns:
    """The :class:`AgentColumns` of ``past_len`` T."""
    return AgentColumns(int(past_len))


def agent_columns_of(obj_trajs: Any) -> AgentColumns:
    """:meth:`AgentColumns.of`: the layout of a ``[..., T, 18 + T]`` tensor (checked)."""
    return AgentColumns.of(obj_trajs)


def agent_feature_dim(past_len: int) -> int:
    """Columns of ``obj_trajs`` for ``past_len`` T: ``18 + T`` (UniTraj's ``num_input_attr_agent``)."""
    return AGENT_STATIC_DIM + int(past_len)


def past_len_from_agent_feature_dim(dim: int) -> int:
    """The inverse of :func:`agent_feature_dim`: ``dim − 18``."""
    return int(dim) - AGENT_STATIC_DIM


class MapColumns:
    """The 29 columns of ``map_polylines`` (module docstring); use the instance :data:`MAP`."""

    __slots__ = ()
    position: ClassVar[slice] = slice(0, 3)
    xy: ClassVar[slice] = slice(0, 2)
    x: ClassVar[int] = 0
    y: ClassVar[int] = 1
    z: ClassVar[int] = 2
    direction: ClassVar[slice] = slice(3, 6)
    direction_x: ClassVar[int] = 3
    direction_y: ClassVar[int] = 4
    prev_position: ClassVar[slice] = slice(6, 9)
    prev_x: ClassVar[int] = 6
    prev_y: ClassVar[int] = 7
    #: Column of type code 0; code c is column ``type_offset + c``.
    type_offset: ClassVar[int] = 9
    type_onehot: ClassVar[slice] = slice(9, 9 + NUM_MAP_FEATURE_TYPES)
    dim: ClassVar[int] = 9 + NUM_MAP_FEATURE_TYPES

    def type_column(self, code: int) -> int:
        """The one-hot column of map feature type ``code``."""
        return self.type_offset + int(code)


class WorldStateColumns:
    """The 10 world-frame state columns x, y, z, l, w, h, heading, vx, vy, valid; use :data:`WORLD`."""

    __slots__ = ()
    position: ClassVar[slice] = slice(0, 3)
    xy: ClassVar[slice] = slice(0, 2)
    x: ClassVar[int] = 0
    y: ClassVar[int] = 1
    z: ClassVar[int] = 2
    size: ClassVar[slice] = slice(3, 6)
    heading: ClassVar[int] = 6
    velocity: ClassVar[slice] = slice(7, 9)
    vx: ClassVar[int] = 7
    vy: ClassVar[int] = 8
    valid: ClassVar[int] = 9
    dim: ClassVar[int] = 10


class FutureStateColumns:
    """The 4 future-state columns x, y, vx, vy (centre frame); use :data:`FUTURE`."""

    __slots__ = ()
    xy: ClassVar[slice] = slice(0, 2)
    x: ClassVar[int] = 0
    y: ClassVar[int] = 1
    velocity: ClassVar[slice] = slice(2, 4)
    vx: ClassVar[int] = 2
    vy: ClassVar[int] = 3
    dim: ClassVar[int] = 4


#: x, y of any x, y, z vector (``obj_trajs_pos``, ``obj_trajs_last_pos``, ``map_polylines_center``,
#: ``map_center``).
XY = slice(0, 2)

MAP = MapColumns()
WORLD = WorldStateColumns()
FUTURE = FutureStateColumns()
MAP_FEATURE_DIM = MAP.dim
WORLD_STATE_DIM = WORLD.dim
FUTURE_STATE_DIM = FUTURE.dim


# --------------------------------------------------------------------------- accessors
def _input_dict(batch: Mapping[str, Any]) -> Mapping[str, Any]:
    if not isinstance(batch, Mapping):
        raise MissingFieldError("not a UniTraj batch (expected a dict)", field="input_dict")
    return batch["input_dict"] if "input_dict" in batch else batch


def _get(d: Mapping[str, Any], key: str) -> Any:
    try:
        return d[key]
    except KeyError:
        raise MissingFieldError("batch lacks this key", field=f"input_dict.{key}") from None


def ground_truth(batch: Mapping[str, Any]) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(xy [B, F, 2], valid [B, F] bool)``: the centre agent's future x, y (metres, centre
    frame) from ``center_gt_trajs`` and its validity from ``center_gt_trajs_mask``. ``xy`` is a
    view of the batch's tensor (no copy). This is apekit's canonical ground-truth accessor."""
    d = _input_dict(batch)
    return _get(d, "center_gt_trajs")[..., FUTURE.xy], _get(d, "center_gt_trajs_mask").bool()


def dt_s(batch: Mapping[str, Any], *, default: Optional[float] = DEFAULT_DT_S,
         dtype: Optional[torch.dtype] = None, device: Optional[Union[str, torch.device]] = None) -> torch.Tensor:
    """``[B]`` step length of each sample in seconds, from the batch's ``dt_s`` key.

    A batch without ``dt_s`` (UniTraj's own batches have none) gets ``default`` for every sample
    (:data:`DEFAULT_DT_S` = 0.1 s, UniTraj's 10 Hz); ``default=None`` makes the missing key a
    :class:`~apekit.errors.MissingFieldError` naming ``input_dict.dt_s``. ``dtype`` and ``device``
    default to those of ``obj_trajs`` (float32 and CPU when the batch has none).
    """
    d = _input_dict(batch)
    ref = d.get("obj_trajs")
    dtype = dtype if dtype is not None else (ref.dtype if isinstance(ref, torch.Tensor) else torch.float32)
    device = device if device is not None else (ref.device if isinstance(ref, torch.Tensor) else None)
    B = _batch_size(batch, d)
    if "dt_s" not in d:
        if default is None:
            raise MissingFieldError("batch has no step length (dt_s) and no default was given",
                                    field="input_dict.dt_s")
        return torch.full((B,), float(default), dtype=dtype, device=device)
    dt = torch.as_tensor(d["dt_s"], dtype=dtype, device=device)
    if dt.numel() == 1 and B != 1:
        return dt.reshape(1).expand(B)
    if dt.numel() != B:
        raise InvalidValueError(f"dt_s has {dt.numel()} values for a batch of {B}", field="input_dict.dt_s")
    return dt.reshape(B)


def _batch_size(batch: Mapping[str, Any], d: Mapping[str, Any]) -> int:
    if "input_dict" in batch and "batch_size" in batch:
        return int(batch["batch_size"])
    for key in ("obj_trajs", "center_gt_trajs", "track_index_to_predict"):
        if isinstance(d.get(key), torch.Tensor):
            return int(d[key].shape[0])
    raise MissingFieldError("cannot tell the batch size", field="batch_size")


@dataclass(frozen=True)
class CentreState:
    """The centre agent's observed state at one history step (centre-agent frame).

    Attributes:
        index: ``[B]`` int64 row of the centre agent in ``obj_trajs`` (``track_index_to_predict``).
        step: ``[B]`` int64 history step the state is taken at (0..T−1; 0 where ``valid`` is False).
        valid: ``[B]`` bool, the state is real (False: every field below is zero).
        gap: ``[B]`` int64 steps between ``step`` and the current step T−1 (0 where not valid).
        position: ``[B, 2]`` x, y (m).
        velocity: ``[B, 2]`` vx, vy (m/s).
        acceleration: ``[B, 2]`` ax, ay (m/s²).
        heading: ``[B]`` rad, ``atan2(sin, cos)`` of the heading columns (relative heading).
        step_valid: ``[B, T]`` bool, the centre agent's validity at every history step.
        features: ``[B, 18 + T]`` the full ``obj_trajs`` row at ``step`` (not zeroed).
    """

    index: torch.Tensor
    step: torch.Tensor
    valid: torch.Tensor
    gap: torch.Tensor
    position: torch.Tensor
    velocity: torch.Tensor
    acceleration: torch.Tensor
    heading: torch.Tensor
    step_valid: torch.Tensor
    features: torch.Tensor


def centre_state(batch: Mapping[str, Any], *, at: str = "last_valid") -> CentreState:
    """The centre agent's state from ``obj_trajs`` at ``track_index_to_predict``.

    ``at="last_valid"`` (default): its last valid history step (``obj_trajs_mask``), the
    current one when valid; ``at="current"``: the current step T−1, whether valid or not. Fields
    of a sample with no such valid step are zero (``valid`` False). Only the needed rows of
    ``obj_trajs`` are gathered (no copy of the whole tensor).
    """
    if at not in ("last_valid", "current"):
        raise ValueError(f"at must be 'last_valid' or 'current', not {at!r}")
    d = _input_dict(batch)
    obj = _get(d, "obj_trajs")
    cols = AgentColumns.of(obj)
    B, T = obj.shape[0], obj.shape[2]
    ar = torch.arange(B, device=obj.device)
    idx = _get(d, "track_index_to_predict").long().to(obj.device)
    step_valid = _get(d, "obj_trajs_mask")[ar, idx].bool()  # [B, T]
    if at == "last_valid":
        steps = torch.arange(T, device=obj.device)
        last = torch.where(step_valid, steps, -1).max(dim=1).values
        valid = last >= 0
        step = last.clamp(min=0)
    else:
        step = torch.full((B,), T - 1, dtype=torch.long, device=obj.device)
        valid = step_valid[:, T - 1]
    row = obj[ar, idx, step]  # [B, 18 + T]
    zero = ~valid
    return CentreState(
        index=idx,
        step=step,
        valid=valid,
        gap=(T - 1 - step).masked_fill(zero, 0),
        position=row[:, cols.xy].masked_fill(zero[:, None], 0.0),
        velocity=row[:, cols.velocity].masked_fill(zero[:, None], 0.0),
        acceleration=row[:, cols.acceleration].masked_fill(zero[:, None], 0.0),
        heading=torch.atan2(row[:, cols.heading_sin], row[:, cols.heading_cos]).masked_fill(zero, 0.0),
        step_valid=step_valid,
        features=row,
    )


# --------------------------------------------------------------------------- geometry
_GEOMETRY_INTS = ("past_len", "future_len", "max_num_agents", "max_num_roads", "num_points_per_polyline")


@dataclass(frozen=True)
class BatchGeometry:
    """The sizes of a batch: what an expert's architecture depends on.

    Attributes:
        past_len: T, history steps (the current one included).
        future_len: F, future steps.
        max_num_agents: N, agent slots.
        max_num_roads: R, map polyline slots.
        num_points_per_polyline: P, points per polyline.
        dt_s: step length in seconds.

    Derived: :attr:`agent_feature_dim` ``18 + T``, :attr:`map_feature_dim` 29,
    :attr:`agent_columns`. :meth:`to_dict` gives plain ints (and the float ``dt_s``), which is
    what experts keep in their config; ``BatchGeometry(**d)`` / :meth:`coerce` read it back.
    """

    past_len: int
    future_len: int
    max_num_agents: int
    max_num_roads: int
    num_points_per_polyline: int
    dt_s: float = DEFAULT_DT_S

    def __post_init__(self) -> None:
        for name in _GEOMETRY_INTS:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v or int(v) < 1:
                raise ValueError(f"BatchGeometry.{name} must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        dt = float(self.dt_s)
        if not dt > 0.0 or dt == float("inf"):
            raise ValueError(f"BatchGeometry.dt_s must be a positive number of seconds, got {self.dt_s!r}")
        object.__setattr__(self, "dt_s", dt)

    @classmethod
    def from_builder(cls, builder_config: Any) -> "BatchGeometry":
        """The geometry of the batches an :class:`apekit.data.config.BuilderConfig` produces."""
        c = builder_config
        return cls(c.past_len, c.future_len, c.max_num_agents, c.max_num_roads, c.num_points_per_polyline,
                   c.dt_s)

    @classmethod
    def from_batch(cls, batch: Mapping[str, Any]) -> "BatchGeometry":
        """The geometry read off a batch's shapes (and its ``dt_s``; :data:`DEFAULT_DT_S` without it).

        Raises:
            InvalidValueError: ``obj_trajs`` is not ``[B, N, T, 18 + T]``, or ``dt_s`` differs
                between samples.
            MissingFieldError: a key the shapes come from is missing.
        """
        d = _input_dict(batch)
        obj = _get(d, "obj_trajs")
        if obj.dim() != 4:
            raise InvalidValueError(f"obj_trajs must be [B, N, T, 18 + T], got {list(obj.shape)}", field="obj_trajs")
        AgentColumns.of(obj)
        gt = _get(d, "center_gt_trajs")
        roads = _get(d, "map_polylines")
        if roads.dim() != 4:
            raise InvalidValueError(f"map_polylines must be [B, R, P, 29], got {list(roads.shape)}",
                                    field="map_polylines")
        dt = DEFAULT_DT_S
        if "dt_s" in d:
            values = np.unique(np.asarray(torch.as_tensor(d["dt_s"]).detach().cpu()).reshape(-1))
            if values.size != 1:
                raise InvalidValueError(f"samples of one batch have different dt_s: {values.tolist()}",
                                        field="input_dict.dt_s")
            # float32 → the shortest decimal that round-trips (0.1, not 0.10000000149).
            dt = float(str(values[0])) if values.dtype == np.float32 else float(values[0])
        return cls(int(obj.shape[2]), int(gt.shape[-2]), int(obj.shape[1]), int(roads.shape[1]),
                   int(roads.shape[2]), dt)

    @classmethod
    def coerce(cls, value: Union["BatchGeometry", Mapping[str, Any], None]) -> Optional["BatchGeometry"]:
        """``None``, a :class:`BatchGeometry` or its :meth:`to_dict` (e.g. from a stored config),
        or anything with a BuilderConfig's fields → a :class:`BatchGeometry` (or None)."""
        if value is None or isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            unknown = set(value) - {f.name for f in dataclasses.fields(cls)}
            if unknown:
                raise ValueError(f"unknown BatchGeometry field(s): {sorted(unknown)}")
            return cls(**value)
        if all(hasattr(value, name) for name in _GEOMETRY_INTS):
            return cls.from_builder(value)
        raise TypeError(f"expected a BatchGeometry, its dict or a BuilderConfig, got {type(value).__name__}")

    def to_dict(self) -> Dict[str, Any]:
        """Plain ints (and the float ``dt_s``): JSON-able, ``torch.load(weights_only=True)``-safe."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> "BatchGeometry":
        return dataclasses.replace(self, **changes)

    @property
    def agent_feature_dim(self) -> int:
        """``18 + past_len``: columns of ``obj_trajs`` (UniTraj's ``num_input_attr_agent``)."""
        return agent_feature_dim(self.past_len)

    @property
    def map_feature_dim(self) -> int:
        """29: columns of ``map_polylines``."""
        return MAP_FEATURE_DIM

    @property
    def agent_columns(self) -> AgentColumns:
        return agent_columns(self.past_len)

    def dims(self, batch_size: int) -> Dict[str, int]:
        """The value of every dimension name used in :data:`BATCH_SPEC`."""
        T, F = self.past_len, self.future_len
        return {
            "B": int(batch_size), "N": self.max_num_agents, "T": T, "F": F, "T+F": T + F,
            "R": self.max_num_roads, "P": self.num_points_per_polyline,
            "agent_feature_dim": self.agent_feature_dim, "map_feature_dim": self.map_feature_dim,
            "world_state_dim": WORLD_STATE_DIM, "future_state_dim": FUTURE_STATE_DIM,
            "xyz": 3, "difficulty_horizons": 3,
        }

    def shape(self, key: str, batch_size: int) -> Tuple[int, ...]:
        """The shape of batch key ``key`` (:data:`BATCH_SPEC`) for ``batch_size`` samples."""
        env = self.dims(batch_size)
        return tuple(env[s] for s in BATCH_SPEC[key][1])


#: key → (torch dtype, or ``"list"`` for a list of B strings; shape in dimension names of
#: :meth:`BatchGeometry.dims`). From ``unitraj-batch.md`` (``dt_s`` is an apekit addition).
BATCH_SPEC: Dict[str, Tuple[object, Tuple[str, ...]]] = {
    "obj_trajs": (torch.float32, ("B", "N", "T", "agent_feature_dim")),
    "obj_trajs_mask": (torch.bool, ("B", "N", "T")),
    "obj_trajs_pos": (torch.float32, ("B", "N", "T", "xyz")),
    "obj_trajs_last_pos": (torch.float32, ("B", "N", "xyz")),
    "track_index_to_predict": (torch.int64, ("B",)),
    "center_objects_world": (torch.float32, ("B", "world_state_dim")),
    "center_objects_id": ("list", ("B",)),
    "center_objects_type": (torch.int64, ("B",)),
    "map_center": (torch.float32, ("B", "xyz")),
    "obj_trajs_future_state": (torch.float32, ("B", "N", "F", "future_state_dim")),
    "obj_trajs_future_mask": (torch.bool, ("B", "N", "F")),
    "center_gt_trajs": (torch.float32, ("B", "F", "future_state_dim")),
    "center_gt_trajs_mask": (torch.bool, ("B", "F")),
    "center_gt_final_valid_idx": (torch.float32, ("B",)),
    "center_gt_trajs_src": (torch.float32, ("B", "T+F", "world_state_dim")),
    "map_polylines": (torch.float32, ("B", "R", "P", "map_feature_dim")),
    "map_polylines_mask": (torch.bool, ("B", "R", "P")),
    "map_polylines_center": (torch.float32, ("B", "R", "xyz")),
    "scenario_id": ("list", ("B",)),
    "dataset_name": ("list", ("B",)),
    "kalman_difficulty": (torch.float32, ("B", "difficulty_horizons")),
    "trajectory_type": (torch.int64, ("B",)),
    "dt_s": (torch.float32, ("B",)),
}


# --------------------------------------------------------------------------- experts
def apply_geometry(overrides: Mapping[str, Any], derived: Mapping[str, Any], *, owner: str) -> Dict[str, Any]:
    """``overrides`` with the geometry-``derived`` keyword values added.

    A keyword given both ways must agree; otherwise ``ValueError`` naming the key, both values
    and ``owner`` (e.g. ``"MTR"``).
    """
    out = dict(overrides)
    for key, value in derived.items():
        if key in out and out[key] != value:
            raise ValueError(f"{owner}: {key}={out[key]!r} contradicts the geometry ({key}={value!r}); "
                             f"drop one of them")
        out[key] = value
    return out


def expert_past_len(expert_or_config: Any) -> Optional[int]:
    """The history length T an expert was built for, from its config: ``geometry.past_len``,
    else ``past_len``, else ``num_input_attr_agent − 18`` (UniTraj's key); None if it has none."""
    cfg = expert_or_config
    if not isinstance(cfg, Mapping):
        cfg = getattr(expert_or_config, "config", None) or {}
    geometry = cfg.get("geometry")
    if isinstance(geometry, Mapping) and "past_len" in geometry:
        return int(geometry["past_len"])
    if isinstance(geometry, BatchGeometry):
        return geometry.past_len
    if "past_len" in cfg:
        return int(cfg["past_len"])
    if "num_input_attr_agent" in cfg:
        return past_len_from_agent_feature_dim(cfg["num_input_attr_agent"])
    return None
