"""Batch geometry: the sizes of a UniTraj batch (:class:`BatchGeometry`, from a builder config
or a batch), :data:`BATCH_SPEC` (key → dtype and shape in named dimensions) and the helpers
experts use to take their geometry-dependent arguments from it (:func:`apply_geometry`,
:func:`expert_past_len`). Column layout: :mod:`apekit.data.layout`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import numpy as np
import torch

from apekit.data.layout import (DEFAULT_DT_S, FUTURE_STATE_DIM, MAP_FEATURE_DIM, WORLD_STATE_DIM, AgentColumns,
                                _get, _input_dict, agent_columns, agent_feature_dim, dt_s,
                                past_len_from_agent_feature_dim)
from apekit.errors import InvalidValueError, MissingFieldError

__all__ = ["BatchGeometry", "BATCH_SPEC", "apply_geometry", "expert_past_len"]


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
