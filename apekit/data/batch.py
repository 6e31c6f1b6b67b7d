"""The UniTraj batch format as data: :data:`BATCH_SPEC` and :func:`validate_batch`.

Symbols: B batch, N ``max_num_agents``, T ``past_len``, F ``future_len``, R ``max_num_roads``,
P points per polyline. ``collate`` returns ``{"batch_size": B, "input_dict": {...}}``.
"""

from __future__ import annotations

from typing import Dict, Tuple

import torch

from apekit.data.config import BuilderConfig
from apekit.errors import InvalidValueError

#: key → (dtype or "list", shape with symbols). From ``unitraj-batch.md``.
BATCH_SPEC: Dict[str, Tuple[object, Tuple[str, ...]]] = {
    "obj_trajs": (torch.float32, ("B", "N", "T", "18+T")),
    "obj_trajs_mask": (torch.bool, ("B", "N", "T")),
    "obj_trajs_pos": (torch.float32, ("B", "N", "T", "3")),
    "obj_trajs_last_pos": (torch.float32, ("B", "N", "3")),
    "track_index_to_predict": (torch.int64, ("B",)),
    "center_objects_world": (torch.float32, ("B", "10")),
    "center_objects_id": ("list", ("B",)),
    "center_objects_type": (torch.int64, ("B",)),
    "map_center": (torch.float32, ("B", "3")),
    "obj_trajs_future_state": (torch.float32, ("B", "N", "F", "4")),
    "obj_trajs_future_mask": (torch.bool, ("B", "N", "F")),
    "center_gt_trajs": (torch.float32, ("B", "F", "4")),
    "center_gt_trajs_mask": (torch.bool, ("B", "F")),
    "center_gt_final_valid_idx": (torch.float32, ("B",)),
    "center_gt_trajs_src": (torch.float32, ("B", "T+F", "10")),
    "map_polylines": (torch.float32, ("B", "R", "P", "29")),
    "map_polylines_mask": (torch.bool, ("B", "R", "P")),
    "map_polylines_center": (torch.float32, ("B", "R", "3")),
    "scenario_id": ("list", ("B",)),
    "dataset_name": ("list", ("B",)),
    "kalman_difficulty": (torch.float32, ("B", "3")),
    "trajectory_type": (torch.int64, ("B",)),
    "dt_s": (torch.float32, ("B",)),
}


def _resolve(sym: str, env: Dict[str, int]) -> int:
    if sym.isdigit():
        return int(sym)
    if "+" in sym:
        a, b = sym.split("+")
        return _resolve(a, env) + _resolve(b, env)
    return env[sym]


def validate_batch(batch: dict, cfg: BuilderConfig) -> None:
    """Check every key, dtype and shape against :data:`BATCH_SPEC`, and that no float is
    NaN/inf. Raises :class:`~apekit.errors.InvalidValueError` naming the key."""
    d = batch["input_dict"]
    B = int(batch["batch_size"])
    env = {"B": B, "N": cfg.max_num_agents, "T": cfg.past_len, "F": cfg.future_len,
           "R": cfg.max_num_roads, "P": cfg.num_points_per_polyline}
    for key, (dtype, shape) in BATCH_SPEC.items():
        if key not in d:
            raise InvalidValueError(f"batch lacks key {key!r}", field=key)
        v = d[key]
        want = tuple(_resolve(s, env) for s in shape)
        if dtype == "list":
            if not isinstance(v, list) or len(v) != B:
                raise InvalidValueError(f"{key} must be a list of {B} strings", field=key)
            continue
        if not isinstance(v, torch.Tensor) or v.dtype != dtype or tuple(v.shape) != want:
            got = (getattr(v, "dtype", type(v)), tuple(getattr(v, "shape", ())))
            raise InvalidValueError(f"{key} is {got}, expected ({dtype}, {want})", field=key)
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise InvalidValueError(f"{key} contains NaN or inf", field=key)
