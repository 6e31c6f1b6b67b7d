"""The map polylines in the agent frame, built from world-frame points by torch on any device.

Every batch's map goes through :func:`local_map_planes`: the ``onehot`` and ``type_index``
encodings call it on the CPU while the batch is assembled, and the ``point_index`` encoding
(``BuilderConfig.map_encoding = "point_index"``, opt-in) leaves the call to the model's device:
the batch then holds a table of the world-frame points its polylines use (each segment's points
once) and ``[B, R, P]`` indices into it, and :func:`gathered_map` turns it into the
``type_index`` form (bit-identical on the CPU to the batch the ``type_index`` encoding
assembles; on a GPU within float32 rounding of it).

Keys of a ``point_index`` batch beside the UniTraj ones (no ``map_polylines``):

- ``map_points`` ``[6, M]`` float32, component-major: world-frame x, y, z (metres) and the
  stored unit direction x, y, z of each point of the table (rows are components, so one gather
  along the points gives the long component planes the rotation reads);
- ``map_points_type`` ``[M]`` int8: its :class:`~apekit.data.schema.MapFeatureType` code;
- ``map_point_index`` ``[B, R, P]`` int32: the table row of each polyline point (0 where
  ``map_polylines_mask`` is false);
- ``map_to_local`` ``[B, 3, 3]`` float32: the rotation by −heading of the centre agent, as a
  matrix acting on column vectors (the origin is ``center_objects_world[:, 0:3]``);
- ``map_polylines_prev_xyz`` ``[B, R, 3]`` float32: the world-frame point before each
  polyline's first point (``map_selection="pieces"``; zeros for the UniTraj rules, which do not
  read it);
- ``map_rules`` ``[2]`` int8: the map selection (0 ``pieces``, 1 a UniTraj rule) and ``map_z``
  (0 ``keep``, 1 ``zero``, 2 ``unitraj``) the points were selected under.

``map_polylines_mask`` and ``map_polylines_center`` are as in the other encodings.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional

import torch

from apekit.errors import InvalidValueError

#: Keys only a ``point_index`` batch holds.
MAP_POINTS_KEY = "map_points"
MAP_POINTS_TYPE_KEY = "map_points_type"
MAP_POINT_INDEX_KEY = "map_point_index"
MAP_TO_LOCAL_KEY = "map_to_local"
MAP_PREV_KEY = "map_polylines_prev_xyz"
MAP_RULES_KEY = "map_rules"
POINT_INDEX_KEYS = (MAP_POINTS_KEY, MAP_POINTS_TYPE_KEY, MAP_POINT_INDEX_KEY, MAP_TO_LOCAL_KEY, MAP_PREV_KEY,
                    MAP_RULES_KEY)

#: ``map_rules[0]``: how the polylines were selected (the previous point and the direction follow it).
SELECTION_CODES = {"pieces": 0, "unitraj_box": 1, "unitraj_split": 1}
#: ``map_rules[1]``: ``BuilderConfig.map_z``.
Z_CODES = {"keep": 0, "zero": 1, "unitraj": 2}

#: Columns of a table row: world position, then stored direction.
POINT_DIM = 6


def is_point_index(input_dict: Mapping[str, Any]) -> bool:
    """The batch's map is ``point_index``-encoded (it holds :data:`MAP_POINT_INDEX_KEY`)."""
    return MAP_POINT_INDEX_KEY in input_dict


def map_rules(map_selection: str, map_z: str) -> torch.Tensor:
    """The ``[2]`` int8 :data:`MAP_RULES_KEY` of a builder's ``map_selection`` and ``map_z``."""
    return torch.tensor([SELECTION_CODES[map_selection], Z_CODES[map_z]], dtype=torch.int8)


def local_map_planes(world_xyz: torch.Tensor, world_dir: Optional[torch.Tensor], mask: torch.Tensor,
                     to_local: torch.Tensor, origin: torch.Tensor, prev_xyz: Optional[torch.Tensor], *,
                     pieces: bool, map_z: int) -> torch.Tensor:
    """The first 9 map columns in the agent frame, component-major: ``[B, 9, R, P]`` float32
    (position, direction, previous position; metres, unit vectors).

    Args:
        world_xyz: ``[3, B·R·P]`` the world-frame points (metres), component-major; any value
            where ``mask`` is false.
        world_dir: ``[3, B·R·P]`` their stored unit directions (read by the UniTraj rules only).
        mask: ``[B, R, P]`` bool, the real points.
        to_local: ``[B, 3, 3]`` the rotation by −heading acting on column vectors.
        origin: ``[B, 3]`` the centre agent's world position (metres).
        prev_xyz: ``[B, R, 3]`` the world-frame point before each polyline (``pieces`` only).
        pieces: apekit's pieces (the previous point is the real one before a piece, the
            direction the unit step from it) or the UniTraj rules (a piece's first point is its
            own previous point; the direction is the stored one, rotated).
        map_z: 0 keep z, 1 zero it in the position and the previous position, 2 zero it in the
            position only (UniTraj), after the previous points are taken.

    Points are rotated as long component planes (``[B, 3, R·P]``, one batched ``matmul``), the
    same operations in the same order as every encoding has always computed them.
    """
    B, R, P = mask.shape
    RP = R * P
    planes = torch.empty((B, 9, R, P), dtype=torch.float32, device=world_xyz.device)
    flat_planes = planes.view(B, 9, RP)
    rel = world_xyz.view(3, B, RP) - origin.t()[:, :, None]
    flat_planes[:, 0:3] = torch.bmm(to_local, rel.permute(1, 0, 2))
    valid = mask[:, None].to(torch.float32)  # [B, 1, R, P]
    local, direction, prev = planes[:, 0:3], planes[:, 3:6], planes[:, 6:9]
    local *= valid
    prev[..., 1:] = local[..., :-1]
    if pieces:
        if prev_xyz is None:
            raise InvalidValueError("the pieces rule needs the point before each polyline", field=MAP_PREV_KEY)
        first = torch.bmm(prev_xyz - origin[:, None, :], to_local.transpose(1, 2).contiguous())  # [B, R, 3]
        prev[..., 0] = first.transpose(1, 2)
        prev *= valid
        torch.sub(local, prev, out=direction)
        dx, dy, dz = direction[:, 0], direction[:, 1], direction[:, 2]
        # the square root in float64, rounded once: correctly rounded, as numpy's float32 one
        # (torch's float32 CPU kernel is not, by an ulp)
        norm = torch.sqrt((dx * dx + dy * dy + dz * dz).double()).float()[:, None]
        direction /= torch.where(norm > 1e-6, norm, torch.full_like(norm, float("inf")))
    else:
        prev[..., 0] = local[..., 0]
        prev *= valid
        if world_dir is None:
            raise InvalidValueError("the UniTraj rules need the stored point directions", field=MAP_POINTS_KEY)
        flat_planes[:, 3:6] = torch.bmm(to_local, world_dir.view(3, B, RP).permute(1, 0, 2))
        direction *= valid
    if map_z != 0:
        local[:, 2] = 0.0
        if map_z == 1:
            prev[:, 2] = 0.0
    return planes


def _field(d: Mapping[str, Any], key: str) -> torch.Tensor:
    if key not in d:
        raise InvalidValueError(f"a point_index batch needs {key}", field=key)
    v = d[key]
    if not torch.is_tensor(v):
        raise InvalidValueError(f"{key} must be a tensor, got {type(v).__name__}", field=key)
    return v


def gathered_map(input_dict: Mapping[str, Any]) -> Mapping[str, Any]:
    """``input_dict`` itself unless it is ``point_index``-encoded; then a shallow copy in the
    ``type_index`` form — ``map_polylines`` ``[B, R, P, 9]`` float32 and ``map_polylines_type``
    ``[B, R, P]`` int8 (−1: no point) — computed on the device the table lies on, without the
    point-index keys.

    Raises:
        InvalidValueError: a missing key, shapes that do not match, an index outside the table
            or a code outside the rules (names the key).
    """
    if not is_point_index(input_dict):
        return input_dict
    from apekit.data.map_encoding import MAP_TYPE_KEY  # the type_index key; that module imports this one

    d = input_dict
    table, types = _field(d, MAP_POINTS_KEY), _field(d, MAP_POINTS_TYPE_KEY)
    index, mask = _field(d, MAP_POINT_INDEX_KEY), _field(d, "map_polylines_mask")
    to_local, world = _field(d, MAP_TO_LOCAL_KEY), _field(d, "center_objects_world")
    rules = _field(d, MAP_RULES_KEY)
    if table.dim() != 2 or table.shape[0] != POINT_DIM or table.dtype != torch.float32:
        raise InvalidValueError(f"{MAP_POINTS_KEY} must be float32 [{POINT_DIM}, M], got {table.dtype} "
                                f"{list(table.shape)}", field=MAP_POINTS_KEY)
    M = table.shape[1]
    if tuple(types.shape) != (M,):
        raise InvalidValueError(f"{MAP_POINTS_TYPE_KEY} must be [M={M}], got {list(types.shape)}",
                                field=MAP_POINTS_TYPE_KEY)
    if index.dim() != 3 or tuple(index.shape) != tuple(mask.shape):
        raise InvalidValueError(f"{MAP_POINT_INDEX_KEY} must have map_polylines_mask's shape {list(mask.shape)}, "
                                f"got {list(index.shape)}", field=MAP_POINT_INDEX_KEY)
    B, R, P = index.shape
    if tuple(to_local.shape) != (B, 3, 3):
        raise InvalidValueError(f"{MAP_TO_LOCAL_KEY} must be [{B}, 3, 3], got {list(to_local.shape)}",
                                field=MAP_TO_LOCAL_KEY)
    if rules.numel() != 2 or int(rules[0]) not in (0, 1) or int(rules[1]) not in (0, 1, 2):
        raise InvalidValueError(f"{MAP_RULES_KEY} must be [selection 0|1, z 0|1|2], got {rules.tolist()}",
                                field=MAP_RULES_KEY)
    device = table.device
    mask = mask.to(device=device, dtype=torch.bool)
    flat = index.to(device=device, dtype=torch.long).reshape(-1)
    if flat.numel():
        lo, hi = (int(v) for v in torch.aminmax(flat))
        if lo < 0 or hi >= M:
            raise InvalidValueError(f"{MAP_POINT_INDEX_KEY} holds rows in [{lo}, {hi}]; the table has {M}",
                                    field=MAP_POINT_INDEX_KEY)
    pieces, map_z = int(rules[0]) == 0, int(rules[1])
    prev = None
    if pieces:
        prev = _field(d, MAP_PREV_KEY).to(device)
        if tuple(prev.shape) != (B, R, 3):
            raise InvalidValueError(f"{MAP_PREV_KEY} must be [{B}, {R}, 3], got {list(prev.shape)}", field=MAP_PREV_KEY)
    # [3 or 6, B·R·P]: the pieces rule reads no stored direction
    points = (table[0:3] if pieces else table).index_select(1, flat)
    planes = local_map_planes(points[0:3], None if pieces else points[3:6], mask, to_local.to(device),
                              world.to(device)[:, 0:3].contiguous(), prev, pieces=pieces, map_z=map_z)
    # a 3-d transpose of [B, 9, R·P]: torch copies it ~3x faster than the 4-d permute
    compact = planes.view(B, 9, R * P).transpose(1, 2).contiguous().view(B, R, P, 9)
    codes = torch.where(mask, types.to(device).index_select(0, flat).view(B, R, P),
                        torch.full((), -1, dtype=torch.int8, device=device))
    out: Dict[str, Any] = {k: v for k, v in d.items() if k not in POINT_INDEX_KEYS}
    out["map_polylines"] = compact
    out[MAP_TYPE_KEY] = codes
    return out


def gathered_batch(batch: Mapping[str, Any]) -> Mapping[str, Any]:
    """A collated batch ``{"batch_size", "input_dict"}`` with its map gathered
    (:func:`gathered_map`); the batch itself unless it is ``point_index``-encoded."""
    d = batch["input_dict"]
    return {**batch, "input_dict": gathered_map(d)} if is_point_index(d) else batch
