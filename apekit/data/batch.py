"""The UniTraj batch format as data: :data:`BATCH_SPEC` and :func:`validate_batch`.

Symbols: B batch, N ``max_num_agents``, T ``past_len``, F ``future_len``, R ``max_num_roads``,
P points per polyline. ``collate`` returns ``{"batch_size": B, "input_dict": {...}}``.

The spec, the column layout and the batch geometry live in :mod:`apekit.data.layout`;
:data:`BATCH_SPEC` is re-exported here.
"""

from __future__ import annotations

from typing import Union

import torch

from apekit.data.config import BuilderConfig
from apekit.data.geometry import BATCH_SPEC, BatchGeometry
from apekit.errors import InvalidValueError

__all__ = ["BATCH_SPEC", "validate_batch"]


def validate_batch(batch: dict, cfg: Union[BuilderConfig, BatchGeometry]) -> None:
    """Check every key, dtype and shape against :data:`BATCH_SPEC` (shapes from the geometry of
    ``cfg``, a :class:`BuilderConfig` or a :class:`BatchGeometry`), and that no float is
    NaN/inf. Raises :class:`~apekit.errors.InvalidValueError` naming the key."""
    d = batch["input_dict"]
    B = int(batch["batch_size"])
    geometry = BatchGeometry.coerce(cfg)
    for key, (dtype, _) in BATCH_SPEC.items():
        if key not in d:
            raise InvalidValueError(f"batch lacks key {key!r}", field=key)
        v = d[key]
        want = geometry.shape(key, B)
        if dtype == "list":
            if not isinstance(v, list) or len(v) != B:
                raise InvalidValueError(f"{key} must be a list of {B} strings", field=key)
            continue
        if not isinstance(v, torch.Tensor) or v.dtype != dtype or tuple(v.shape) != want:
            got = (getattr(v, "dtype", type(v)), tuple(getattr(v, "shape", ())))
            raise InvalidValueError(f"{key} is {got}, expected ({dtype}, {want})", field=key)
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise InvalidValueError(f"{key} contains NaN or inf", field=key)
