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
  ``position`` 0:3 · ``direction`` 3:6 (unit; zero at a feature's first point under the unitraj
  map rules) · ``prev_position`` 6:9 · ``type_onehot`` 9:29
  (column ``type_offset + code``, 20 :class:`~apekit.data.schema.MapFeatureType` codes).
- :data:`WORLD` (:class:`WorldStateColumns`), the 10 columns of ``center_objects_world``
  ``[B, 10]``, ``center_gt_trajs_src`` ``[B, T+F, 10]`` and the stored track states:
  ``position`` 0:3 · ``size`` 3:6 · ``heading`` 6 · ``velocity`` 7:9 · ``valid`` 9.
- :data:`FUTURE` (:class:`FutureStateColumns`), the 4 columns of ``center_gt_trajs``
  ``[B, F, 4]`` and ``obj_trajs_future_state`` ``[B, N, F, 4]``: ``xy`` 0:2 · ``velocity`` 2:4.

Accessors (each takes a collated batch ``{"batch_size", "input_dict"}`` or its ``input_dict``):

- :func:`ground_truth` → ``(xy [B, F, 2], valid [B, F] bool)``, the centre agent's future
  (the one accessor; ``apekit.routing.ranking`` re-exports it).
- :func:`centre_state` → :class:`CentreState`, the centre agent's last observed (or current)
  state in the centre frame.
- :func:`dt_s` → ``[B]`` step length (s) from the ``dt_s`` key; a batch without the key (a batch
  from UniTraj's own pipeline) gets :data:`DEFAULT_DT_S` = 0.1 s, UniTraj's fixed 10 Hz, unless
  ``default=None`` is passed, which makes the missing key an error naming it.

Geometry: :class:`apekit.data.geometry.BatchGeometry` (sizes of a batch; ``from_builder``, ``from_batch``) and
:data:`apekit.data.geometry.BATCH_SPEC` (key → dtype and shape in named dimensions, resolved by
:meth:`BatchGeometry.dims`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar, Mapping, Optional, Tuple, Union

import torch

from apekit.data.schema import NUM_MAP_FEATURE_TYPES
from apekit.errors import InvalidValueError, MissingFieldError

__all__ = [
    "AGENT_STATIC_DIM", "MAP_FEATURE_DIM", "WORLD_STATE_DIM", "FUTURE_STATE_DIM", "DEFAULT_DT_S",
    "XY", "AgentColumns", "MapColumns", "WorldStateColumns", "FutureStateColumns", "MAP", "WORLD", "FUTURE",
    "agent_columns", "agent_columns_of", "agent_feature_dim", "past_len_from_agent_feature_dim",
    "CentreState", "centre_state", "ground_truth", "dt_s",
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
def input_dict_of(batch: Mapping[str, Any]) -> Mapping[str, Any]:
    """``batch["input_dict"]`` (or ``batch`` itself when it is one already); a
    :class:`MissingFieldError` for anything that is not a mapping."""
    if type(batch) is dict:  # the usual case, without typing.Mapping's slower isinstance
        return batch["input_dict"] if "input_dict" in batch else batch
    if not isinstance(batch, Mapping):
        raise MissingFieldError("not a UniTraj batch (expected a dict)", field="input_dict")
    return batch["input_dict"] if "input_dict" in batch else batch


def input_field(d: Mapping[str, Any], key: str) -> Any:
    """``d[key]`` of an input dict; a :class:`MissingFieldError` naming ``input_dict.<key>``."""
    try:
        return d[key]
    except KeyError:
        raise MissingFieldError("batch lacks this key", field=f"input_dict.{key}") from None


_input_dict, _get = input_dict_of, input_field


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
