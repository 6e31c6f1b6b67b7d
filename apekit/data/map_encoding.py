"""Three encodings of the map polylines in a batch (``BuilderConfig.map_encoding``).

- ``"onehot"`` (default, UniTraj's layout): ``map_polylines`` ``[B, R, P, 29]`` float32, the
  feature type as a 20-column one-hot (columns 9:29, :data:`apekit.data.layout.MAP`).
- ``"type_index"`` (opt-in, for throughput): ``map_polylines`` ``[B, R, P, 9]`` float32 (position,
  direction, previous position: the first 9 columns of the one-hot layout, the same values) and
  ``map_polylines_type`` ``[B, R, P]`` int8, the :class:`~apekit.data.schema.MapFeatureType` code
  of each point, −1 where ``map_polylines_mask`` is false. 69% of the one-hot layout's bytes are
  the one-hot; the compact batch is a third of the size and is assembled without writing it.
- ``"point_index"`` (opt-in, for throughput): no ``map_polylines``; a table of the world-frame
  points the batch's polylines use and ``[B, R, P]`` indices into it, gathered and turned into
  the agent frame on the model's device (:mod:`apekit.data.map_points`,
  :func:`~apekit.data.map_points.gathered_map` gives the ``type_index`` form).

:func:`with_dense_map` turns a ``type_index`` or ``point_index`` batch into the one-hot layout
(bit-identical on the CPU to the batch the ``onehot`` encoding assembles; a ``onehot`` batch is
returned as it is). The built-in experts expand only what they gather (MTR its non-empty
polylines, the Wayformer its real points: :func:`expand_map_polylines` on the gathered rows),
after gathering a ``point_index`` map. Every encoding trains and predicts the same numbers
(tested); a model of one's own that reads ``map_polylines`` calls :func:`with_dense_map` first
(on the device, where the one-hot costs least).
"""

from __future__ import annotations

from typing import Any, Dict, Mapping

import torch

from apekit.data.config import MAP_ENCODINGS
from apekit.data.layout import MAP
from apekit.data.map_points import gathered_map, is_point_index
from apekit.data.schema import NUM_MAP_FEATURE_TYPES
from apekit.errors import InvalidValueError

#: Key of the per-point type codes in a ``type_index`` batch.
MAP_TYPE_KEY = "map_polylines_type"

#: Columns of ``map_polylines`` in a ``type_index`` batch: position, direction, previous position.
COMPACT_MAP_DIM = MAP.prev_position.stop


def is_compact(input_dict: Mapping[str, Any]) -> bool:
    """The batch's map is ``type_index``-encoded (it holds :data:`MAP_TYPE_KEY`)."""
    return MAP_TYPE_KEY in input_dict


def map_input_width(input_dict: Mapping[str, Any], model_width: int, *, field: str = "map_polylines") -> int:
    """The last dimension ``map_polylines`` must have for a model built for ``model_width``
    columns: ``model_width`` for a one-hot map, :data:`COMPACT_MAP_DIM` for a ``type_index``
    one (which expands to the 29 columns only).

    Raises:
        InvalidValueError: a ``type_index`` map for a model not built for 29 columns (names
            ``field``).
    """
    if not is_compact(input_dict):
        return int(model_width)
    if int(model_width) != MAP.dim:
        raise InvalidValueError(f"a type_index map expands to {MAP.dim} columns; the model was built for "
                                f"{model_width}", field=field)
    return COMPACT_MAP_DIM


def expand_map_polylines(compact: torch.Tensor, types: torch.Tensor) -> torch.Tensor:
    """The one-hot layout ``[..., 29]`` of ``compact`` ``[..., 9]`` and ``types`` ``[...]``
    (int, −1 for no point): the 9 columns copied, 1.0 in column ``9 + code`` of every point
    with a code, zeros elsewhere.

    Raises:
        InvalidValueError: shapes that do not match, or a code outside −1 … 19 (names
            ``map_polylines`` / ``map_polylines_type``).
    """
    if compact.shape[-1:] != (COMPACT_MAP_DIM,) or tuple(types.shape) != tuple(compact.shape[:-1]):
        raise InvalidValueError(
            f"a type_index map needs map_polylines [..., {COMPACT_MAP_DIM}] and {MAP_TYPE_KEY} of its leading "
            f"shape, got {list(compact.shape)} and {list(types.shape)}", field=MAP_TYPE_KEY)
    codes = types.to(device=compact.device, dtype=torch.long)
    if codes.numel():
        lo, hi = (int(v) for v in torch.aminmax(codes))
        if lo < -1 or hi >= NUM_MAP_FEATURE_TYPES:
            raise InvalidValueError(
                f"{MAP_TYPE_KEY} holds codes in [{lo}, {hi}]; valid are -1 (no point) and 0..{NUM_MAP_FEATURE_TYPES - 1}",
                field=MAP_TYPE_KEY)
    dense = compact.new_zeros(tuple(compact.shape[:-1]) + (MAP.dim,))
    dense[..., :COMPACT_MAP_DIM] = compact
    has_type = codes >= 0
    # a point without a code writes 0.0 over the (zero) first type column: one scatter, no compaction
    column = (codes.clamp(min=0) + MAP.type_offset).unsqueeze(-1)
    dense.scatter_(-1, column, has_type.unsqueeze(-1).to(dense.dtype))
    return dense


def dense_input_dict(input_dict: Mapping[str, Any]) -> Mapping[str, Any]:
    """``input_dict`` itself for a one-hot map; for a ``type_index`` or ``point_index`` one, a
    shallow copy with ``map_polylines`` ``[B, R, P, 29]`` and without :data:`MAP_TYPE_KEY` (or
    the point-index keys)."""
    input_dict = gathered_map(input_dict)
    if not is_compact(input_dict):
        return input_dict
    out: Dict[str, Any] = {k: v for k, v in input_dict.items() if k != MAP_TYPE_KEY}
    if "map_polylines" not in input_dict:
        raise InvalidValueError(f"batch has {MAP_TYPE_KEY} but no map_polylines", field="map_polylines")
    out["map_polylines"] = expand_map_polylines(input_dict["map_polylines"], input_dict[MAP_TYPE_KEY])
    return out


def with_dense_map(batch: Mapping[str, Any]) -> Mapping[str, Any]:
    """A collated batch (``{"batch_size", "input_dict"}``) or its ``input_dict`` with the map in
    the one-hot layout (:func:`dense_input_dict`); returned as it is when it already is."""
    if isinstance(batch, Mapping) and "input_dict" in batch:
        d = batch["input_dict"]
        if not isinstance(d, Mapping) or not (is_compact(d) or is_point_index(d)):
            return batch
        return {**batch, "input_dict": dense_input_dict(d)}
    return dense_input_dict(batch)
