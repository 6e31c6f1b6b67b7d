"""The UniTraj batch format as data: :data:`BATCH_SPEC` and :func:`validate_batch`.

Symbols: B batch, N ``max_num_agents``, T ``past_len``, F ``future_len``, R ``max_num_roads``,
P points per polyline. ``collate`` returns ``{"batch_size": B, "input_dict": {...}}``.

The spec, the column layout and the batch geometry live in :mod:`apekit.data.layout`;
:data:`BATCH_SPEC` is re-exported here.

Loader guard: with the environment variable ``APEKIT_CHECK_BATCHES=1`` (also ``true``, ``yes``,
``on``), :func:`apekit.data.collate.assemble_batch` checks every float array it assembles with
:func:`check_batch_finite` and raises :class:`~apekit.errors.InvalidValueError` naming the key,
the scenario and the centre track of the first sample holding NaN/inf. Off by default (it
costs one pass over the batch); :func:`validate_batch` always checks.
"""

from __future__ import annotations

import os
from typing import Any, Mapping, Union

import numpy as np
import torch

from apekit.data.config import BuilderConfig
from apekit.data.geometry import BATCH_SPEC, BatchGeometry
from apekit.data.map_encoding import COMPACT_MAP_DIM, MAP_TYPE_KEY, is_compact
from apekit.data.map_points import MAP_POINTS_KEY, gathered_map
from apekit.errors import InvalidValueError

__all__ = ["BATCH_SPEC", "validate_batch", "check_batch_finite", "batch_checks_enabled", "CHECK_BATCHES_ENV"]

#: Keys that may be a numpy array of the spec's dtype instead of a tensor (UniTraj's
#: ``collate_fn`` makes ``center_objects_type`` numpy; the ``unitraj-*`` presets do too).
NUMPY_OK = ("center_objects_type",)

#: Environment variable that turns on the loader guard.
CHECK_BATCHES_ENV = "APEKIT_CHECK_BATCHES"


def batch_checks_enabled() -> bool:
    """True when ``APEKIT_CHECK_BATCHES`` is set to 1 / true / yes / on."""
    return os.environ.get(CHECK_BATCHES_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def check_batch_finite(input_dict: Mapping[str, Any]) -> None:
    """Raise :class:`InvalidValueError` naming the key, the scenario and the centre track of the
    first sample whose float array (numpy or torch, batch-first) holds NaN or inf."""
    for key, v in input_dict.items():
        if isinstance(v, torch.Tensor):
            if not v.is_floating_point() or bool(torch.isfinite(v).all()):
                continue
            bad = ~torch.isfinite(v.detach()).cpu().numpy()
        elif isinstance(v, np.ndarray):
            if v.dtype.kind not in "fc" or np.isfinite(v).all():
                continue
            bad = ~np.isfinite(v)
        else:
            continue
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        if key == MAP_POINTS_KEY:  # a point_index table [6, M] is not batch-first
            raise InvalidValueError(f"{key} has {int(bad.sum())} NaN/inf value(s), first in table row "
                                    f"{first[1]} (component {first[0]})", field=key)
        b = first[0] if first else 0
        scenarios, centres = input_dict.get("scenario_id"), input_dict.get("center_objects_id")
        record = scenarios[b] if isinstance(scenarios, list) and b < len(scenarios) else None
        centre = centres[b] if isinstance(centres, list) and b < len(centres) else None
        where = f"sample {b}" + (f" (centre track {centre!r})" if centre is not None else "")
        raise InvalidValueError(
            f"{key} has {int(bad.sum())} NaN/inf value(s), first at {list(first)} in {where}",
            record=record, field=key,
        )


def validate_batch(batch: dict, cfg: Union[BuilderConfig, BatchGeometry]) -> None:
    """Check every key, dtype and shape against :data:`BATCH_SPEC` (shapes from the geometry of
    ``cfg``, a :class:`BuilderConfig` or a :class:`BatchGeometry`; a ``type_index`` map, one
    holding ``map_polylines_type``, as :mod:`apekit.data.map_encoding` says; a ``point_index``
    map in the ``type_index`` form it gathers to), and that no float is
    NaN/inf. ``center_objects_type`` may also be a numpy int64 array (:data:`NUMPY_OK`). Raises
    :class:`~apekit.errors.InvalidValueError` naming the key."""
    d = gathered_map(batch["input_dict"])  # a point_index map is checked in its type_index form
    B = int(batch["batch_size"])
    geometry = BatchGeometry.coerce(cfg)
    spec = dict(BATCH_SPEC)
    compact = is_compact(d)
    if compact:  # BuilderConfig.map_encoding == "type_index"
        spec[MAP_TYPE_KEY] = (torch.int8, None)
    for key, (dtype, _) in spec.items():
        if key not in d:
            raise InvalidValueError(f"batch lacks key {key!r}", field=key)
        v = d[key]
        if key == MAP_TYPE_KEY:
            want = geometry.shape("map_polylines_mask", B)
        elif key == "map_polylines" and compact:
            want = geometry.shape("map_polylines_mask", B) + (COMPACT_MAP_DIM,)
        else:
            want = geometry.shape(key, B)
        if dtype == "list":
            if not isinstance(v, list) or len(v) != B:
                raise InvalidValueError(f"{key} must be a list of {B} strings", field=key)
            continue
        if key in NUMPY_OK and isinstance(v, np.ndarray):  # UniTraj's batches hold it as numpy
            if v.dtype != torch.empty(0, dtype=dtype).numpy().dtype or tuple(v.shape) != want:
                raise InvalidValueError(f"{key} is ({v.dtype}, {tuple(v.shape)}), expected ({dtype}, {want})", field=key)
            continue
        if not isinstance(v, torch.Tensor) or v.dtype != dtype or tuple(v.shape) != want:
            got = (getattr(v, "dtype", type(v)), tuple(getattr(v, "shape", ())))
            raise InvalidValueError(f"{key} is {got}, expected ({dtype}, {want})", field=key)
    check_batch_finite(d)
