"""Building blocks of the MTR expert: MLPs, the PointNet-like polyline encoder, sine position
encodings, k-nearest-neighbour search and local (kNN) attention, and a masked multi-head
attention that never returns NaN on all-masked rows.

Everything is pure PyTorch, batched, device-agnostic and deterministic on CPU. Shapes use
B batch, S tokens, R polylines, P points per polyline, C input channels, D width, H heads,
K neighbours per token. Positions are x, y in metres in the centre-agent frame.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "build_mlp",
    "PolylineEncoder",
    "sine_position_embedding",
    "knn_neighbors",
    "local_attention",
    "MaskedAttention",
]


def build_mlp(in_dim: int, hidden_dim: int, out_dim: int, num_layers: int, *, norm: bool = False) -> nn.Sequential:
    """``num_layers`` linear layers ``in_dim → hidden_dim → … → out_dim`` with ReLU between them
    (and LayerNorm before each ReLU when ``norm``); the last layer is linear only."""
    if num_layers < 1:
        raise ValueError(f"an MLP needs at least one layer, got num_layers={num_layers}")
    layers: list[nn.Module] = []
    dims = [in_dim] + [hidden_dim] * (num_layers - 1) + [out_dim]
    for i in range(num_layers):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < num_layers - 1:
            if norm:
                layers.append(nn.LayerNorm(dims[i + 1]))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _point_mlp(in_dim: int, hidden_dim: int, num_layers: int) -> nn.Sequential:
    """``num_layers`` × (Linear, LayerNorm, ReLU): the per-point MLP of the polyline encoder.
    LayerNorm (not MTR's BatchNorm) keeps a sample's features independent of its batch."""
    layers: list[nn.Module] = []
    dim = in_dim
    for _ in range(num_layers):
        layers += [nn.Linear(dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU()]
        dim = hidden_dim
    return nn.Sequential(*layers)


class PolylineEncoder(nn.Module):
    """PointNet-like encoder: a set of points → one token.

    Per valid point: ``num_pre_layers`` point-MLP layers → max-pool over the polyline's valid
    points → the pooled feature is concatenated to every point → the remaining
    ``num_layers - num_pre_layers`` layers → max-pool → a 2-layer output MLP to ``out_dim``.
    Only valid points are computed; masked points never reach a max-pool, and a polyline with no
    valid point gets the zero token.

    Args:
        in_dim: C, channels per point.
        hidden_dim: width of the point MLPs.
        num_layers: total point-MLP layers (``NUM_LAYER_IN_MLP_*`` in UniTraj).
        num_pre_layers: layers before the first pooling (``NUM_LAYER_IN_PRE_MLP_MAP``).
        out_dim: D, width of the token.
    """

    def __init__(self, in_dim: int, hidden_dim: int, num_layers: int, num_pre_layers: int, out_dim: int) -> None:
        super().__init__()
        if not 1 <= num_pre_layers < num_layers:
            raise ValueError(
                f"polyline encoder needs 1 <= num_pre_layers < num_layers, got {num_pre_layers} and {num_layers}"
            )
        self.pre = _point_mlp(in_dim, hidden_dim, num_pre_layers)
        self.post = _point_mlp(2 * hidden_dim, hidden_dim, num_layers - num_pre_layers)
        self.out = build_mlp(hidden_dim, hidden_dim, out_dim, 2)

    @staticmethod
    def _max_pool(h: torch.Tensor, index: torch.Tensor, num_points: int, num_sets: int) -> torch.Tensor:
        """Max over the valid points of each set: ``h`` [M, C] at flat point ``index`` [M] →
        [num_sets, C]; sets with no point give -inf (replaced by the caller)."""
        dense = h.new_full((num_sets * num_points, h.shape[1]), float("-inf"))
        dense = dense.index_copy(0, index, h)
        return dense.view(num_sets, num_points, -1).amax(dim=1)

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Encode ``points`` [B, R, P, C] with ``mask`` [B, R, P] (bool, True = valid) into
        tokens [B, R, D] and their validity [B, R] (True where any point is valid)."""
        B, R, P, C = points.shape
        flat_index = mask.reshape(-1).nonzero().squeeze(1)  # [M] flat point ids
        set_index = torch.div(flat_index, P, rounding_mode="floor")  # [M] polyline id in [0, B*R)
        valid = mask.any(dim=-1).reshape(B * R)

        x = points.reshape(B * R * P, C).index_select(0, flat_index)
        h = self.pre(x)
        pooled = self._max_pool(h, flat_index, P, B * R)
        pooled = torch.where(valid[:, None], pooled, torch.zeros_like(pooled))
        h = self.post(torch.cat([h, pooled.index_select(0, set_index)], dim=-1))
        pooled = self._max_pool(h, flat_index, P, B * R)
        pooled = torch.where(valid[:, None], pooled, torch.zeros_like(pooled))
        tokens = self.out(pooled) * valid[:, None].to(pooled.dtype)
        return tokens.view(B, R, -1), valid.view(B, R)


def sine_position_embedding(
    xy: torch.Tensor, dim: int, *, min_wavelength_m: float = 1.0, max_wavelength_m: float = 2000.0
) -> torch.Tensor:
    """Sine/cosine encoding of positions: ``xy`` [..., 2] metres → [..., dim].

    Each coordinate gets ``dim / 4`` frequencies with wavelengths spaced geometrically from
    ``min_wavelength_m`` to ``max_wavelength_m``; the output is (sin x, cos x, sin y, cos y).
    ``dim`` must be divisible by 4.
    """
    if dim % 4 != 0:
        raise ValueError(f"sine position embedding needs dim divisible by 4, got {dim}")
    n = dim // 4
    exponents = torch.arange(n, device=xy.device, dtype=xy.dtype) / max(n - 1, 1)
    wavelengths = min_wavelength_m * (max_wavelength_m / min_wavelength_m) ** exponents
    freqs = (2.0 * math.pi) / wavelengths  # [n] rad / m
    ax = xy[..., 0:1] * freqs
    ay = xy[..., 1:2] * freqs
    return torch.cat([ax.sin(), ax.cos(), ay.sin(), ay.cos()], dim=-1)


@torch.no_grad()
def knn_neighbors(positions: torch.Tensor, valid: torch.Tensor, k: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest valid tokens of every token.

    Args:
        positions: [B, S, 2] token positions (metres).
        valid: [B, S] bool, True where a token is real.
        k: neighbours per token (clipped to S).

    Returns:
        ``(index, neighbor_valid)``: [B, S, k] int64 indices into S, nearest first, and [B, S, k]
        bool, True where the neighbour is a valid token and the querying token is valid. A valid
        token is its own nearest neighbour (distance 0). Memory: one [B, S, S] distance matrix.
    """
    S = positions.shape[1]
    k = min(int(k), S)
    dist = torch.cdist(positions, positions, compute_mode="donot_use_mm_for_euclid_dist")  # [B, S, S]
    dist.masked_fill_(~valid[:, None, :], float("inf"))
    near, index = dist.topk(k, dim=-1, largest=False, sorted=True)
    neighbor_valid = torch.isfinite(near) & valid[:, :, None]
    return index, neighbor_valid


class _RowGather(torch.autograd.Function):
    """``src.index_select(0, index)`` whose backward is a ``scatter_add`` (faster on CPU than the
    default ``index_add`` for millions of short rows; deterministic on CPU)."""

    @staticmethod
    def forward(ctx, src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(index)
        ctx.num_rows = src.shape[0]
        return src.index_select(0, index)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        (index,) = ctx.saved_tensors
        grad = grad.contiguous()
        out = grad.new_zeros(ctx.num_rows, grad.shape[1])
        out.scatter_add_(0, index[:, None].expand(-1, grad.shape[1]), grad)
        return out, None


def local_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, index: torch.Tensor, neighbor_valid: torch.Tensor, num_heads: int
) -> torch.Tensor:
    """Multi-head attention of every token over its K neighbours only.

    Args:
        q, k, v: [B, S, D] projected queries, keys and values.
        index: [B, S, K] neighbour indices (from :func:`knn_neighbors`).
        neighbor_valid: [B, S, K] bool, False for neighbours to ignore.
        num_heads: H (D divisible by H).

    Returns:
        [B, S, D] attended values; rows with no valid neighbour are zero (never NaN).
        Memory O(B·S·K·D): the neighbours' keys and values are gathered, no S × S tensor.
    """
    B, S, D = q.shape
    K = index.shape[-1]
    H = num_heads
    dh = D // H
    # Per-head rows [B*H*S, 2*dh] so one gather fetches a neighbour's key and value together.
    kv = torch.cat([k.view(B, S, H, dh), v.view(B, S, H, dh)], dim=-1).transpose(1, 2).reshape(B * H * S, 2 * dh)
    offsets = (torch.arange(B * H, device=q.device) * S).view(B, H, 1, 1)
    rows = (index[:, None] + offsets).reshape(-1)  # [B*H*S*K]
    kv_nb = _RowGather.apply(kv, rows).view(B, H, S, K, 2 * dh)
    k_nb, v_nb = kv_nb[..., :dh], kv_nb[..., dh:]
    qh = q.view(B, S, H, dh).transpose(1, 2).unsqueeze(-2)  # [B, H, S, 1, dh]
    scores = (qh @ k_nb.transpose(-1, -2)).squeeze(-2) * (dh**-0.5)  # [B, H, S, K]
    keep = neighbor_valid[:, None]  # [B, 1, S, K]
    scores = scores.masked_fill(~keep, torch.finfo(scores.dtype).min)
    attn = scores.softmax(dim=-1) * keep.any(dim=-1, keepdim=True).to(scores.dtype)
    out = (attn.unsqueeze(-2) @ v_nb).squeeze(-2)  # [B, H, S, dh]
    return out.transpose(1, 2).reshape(B, S, D)


class MaskedAttention(nn.Module):
    """Multi-head attention ``queries [B, L, Dq]`` over ``keys/values [B, M, Dk]`` with a boolean
    mask (True = may attend), output width ``out_dim``.

    The inner width ``dim`` may differ from the query/key/output widths (MTR runs its map
    cross-attention at the map's width). Rows whose mask is all False return zeros.
    """

    def __init__(self, query_dim: int, key_dim: int, dim: int, num_heads: int, out_dim: Optional[int] = None) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"attention width {dim} is not divisible by num_attn_heads={num_heads}")
        self.num_heads = num_heads
        self.q_proj = nn.Linear(query_dim, dim)
        self.k_proj = nn.Linear(key_dim, dim)
        self.v_proj = nn.Linear(key_dim, dim)
        self.out_proj = nn.Linear(dim, query_dim if out_dim is None else out_dim)

    def forward(
        self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, mask: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        """``query`` [B, L, Dq], ``key``/``value`` [B, M, Dk], ``mask`` [B, L, M] or [B, M] bool
        (None = attend everywhere) → [B, L, out_dim]."""
        B, L, _ = query.shape
        M = key.shape[1]
        H = self.num_heads
        q = self.q_proj(query).view(B, L, H, -1).transpose(1, 2)
        k = self.k_proj(key).view(B, M, H, -1).transpose(1, 2)
        v = self.v_proj(value).view(B, M, H, -1).transpose(1, 2)
        row_ok = None
        if mask is not None:
            if mask.dim() == 2:
                mask = mask[:, None, :].expand(B, L, M)
            row_ok = mask.any(dim=-1)  # [B, L]
            # All-masked rows attend everywhere (finite) and are zeroed below.
            mask = mask | ~row_ok[:, :, None]
            mask = mask[:, None]  # [B, 1, L, M]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        out = self.out_proj(out.transpose(1, 2).reshape(B, L, -1))
        if row_ok is not None:
            out = out * row_ok[:, :, None].to(out.dtype)
        return out
