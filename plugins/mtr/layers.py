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
from torch.utils.checkpoint import checkpoint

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

    Per point: ``num_pre_layers`` point-MLP layers → max-pool over the polyline's valid points →
    the pooled feature is concatenated to every point → the remaining
    ``num_layers - num_pre_layers`` layers → max-pool → a 2-layer output MLP to ``out_dim``.
    Masked points never reach a max-pool (their features are computed but excluded), and a
    polyline with no valid point gets the zero token.

    Args:
        in_dim: C, channels per point.
        hidden_dim: width of the point MLPs.
        num_layers: total point-MLP layers (``NUM_LAYER_IN_MLP_*`` in UniTraj).
        num_pre_layers: layers before the first pooling (``NUM_LAYER_IN_PRE_MLP_MAP``).
        out_dim: D, width of the token.
        activation_checkpointing: recompute the point MLPs in backward instead of storing their
            [B, R, P, hidden] activations (the largest tensors of MTR's map encoder).
    """

    def __init__(
        self,
        in_dim: int,
        hidden_dim: int,
        num_layers: int,
        num_pre_layers: int,
        out_dim: int,
        activation_checkpointing: bool = False,
    ) -> None:
        super().__init__()
        if not 1 <= num_pre_layers < num_layers:
            raise ValueError(
                f"polyline encoder needs 1 <= num_pre_layers < num_layers, got {num_pre_layers} and {num_layers}"
            )
        self.pre = _point_mlp(in_dim, hidden_dim, num_pre_layers)
        self.post = _point_mlp(2 * hidden_dim, hidden_dim, num_layers - num_pre_layers)
        self.out = build_mlp(hidden_dim, hidden_dim, out_dim, 2)
        self.activation_checkpointing = activation_checkpointing

    @staticmethod
    def _max_pool(h: torch.Tensor, mask: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Max of ``h`` [B, R, P, C] over valid points (``mask`` [B, R, P]) → [B, R, C]; zero
        where ``valid`` [B, R] is False."""
        pooled = h.masked_fill(~mask[..., None], float("-inf")).amax(dim=2)
        return torch.where(valid[..., None], pooled, torch.zeros_like(pooled))

    def _points(self, points: torch.Tensor, mask: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        h = self.pre(points)
        pooled = self._max_pool(h, mask, valid)
        # First post layer on cat([point, pooled]) without materialising the concatenation:
        # W · [h; g] + b = W_h · h + (W_g · g + b), the second term once per polyline.
        first = self.post[0]
        H = h.shape[-1]
        h = F.linear(h, first.weight[:, :H]) + F.linear(pooled, first.weight[:, H:], first.bias)[:, :, None, :]
        h = self.post[1:](h)
        return self._max_pool(h, mask, valid)

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Encode ``points`` [B, R, P, C] with ``mask`` [B, R, P] (bool, True = valid) into
        tokens [B, R, D] and their validity [B, R] (True where any point is valid)."""
        valid = mask.any(dim=-1)
        points = torch.where(mask[..., None], points, torch.zeros_like(points))  # padding may be non-finite
        if self.activation_checkpointing and torch.is_grad_enabled():
            pooled = checkpoint(self._points, points, mask, valid, use_reentrant=False)
        else:
            pooled = self._points(points, mask, valid)
        return self.out(pooled) * valid[..., None].to(pooled.dtype), valid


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


#: Bytes of gathered neighbour keys (or values) per block of :class:`_LocalAttention`. Blocks
#: this small are served from the allocator's free lists; one [B·H·S, K, dh] tensor at MTR's size
#: (436 MB at B = 32) is a fresh mmap each time, and its page faults cost more than the maths.
LOCAL_ATTENTION_BLOCK_BYTES = 8 * 2**20


class _LocalAttention(torch.autograd.Function):
    """Local attention over gathered neighbours with a hand-written backward.

    Works on per-head rows (``[B·H·S, dh]``) in blocks of rows, so the gathered neighbour
    keys/values ``[rows, K, dh]`` exist one block at a time (blocking only bounds temporaries; every
    block is one batched gather + ``bmm``). Saved for backward: per-head q, k, v, the gather rows
    and the attention weights ``[B·H·S, K]``; neighbours are gathered again in backward.
    Gradients of the gathers are ``index_add_`` (deterministic on CPU).
    """

    @staticmethod
    def forward(ctx, q, k, v, index, neighbor_valid, num_heads):  # type: ignore[override]
        B, S, D = q.shape
        K = index.shape[-1]
        H = num_heads
        dh = D // H
        N = B * H * S
        scale = dh**-0.5

        def per_head(t: torch.Tensor) -> torch.Tensor:
            return t.reshape(B, S, H, dh).transpose(1, 2).reshape(N, dh)

        qh, kh, vh = per_head(q), per_head(k), per_head(v)
        offsets = (torch.arange(B * H, device=q.device) * S).view(B, H, 1, 1)
        rows = (index[:, None] + offsets).reshape(N, K)  # rows of kh / vh
        keep = neighbor_valid[:, None].expand(B, H, S, K).reshape(N, K)
        scores = torch.empty(N, K, dtype=q.dtype, device=q.device)
        out = torch.empty(N, dh, dtype=q.dtype, device=q.device)
        step = max(1, LOCAL_ATTENTION_BLOCK_BYTES // (K * dh * q.element_size()))
        for a in range(0, N, step):  # blocks of rows, not of agents/polylines
            r = rows[a : a + step].reshape(-1)
            k_nb = kh.index_select(0, r).view(-1, K, dh)
            scores[a : a + step] = torch.bmm(k_nb, qh[a : a + step].unsqueeze(-1)).squeeze(-1)
        scores.mul_(scale).masked_fill_(~keep, torch.finfo(scores.dtype).min)
        attn = scores.softmax(dim=-1).mul_(keep.any(dim=-1, keepdim=True).to(scores.dtype))
        for a in range(0, N, step):
            r = rows[a : a + step].reshape(-1)
            v_nb = vh.index_select(0, r).view(-1, K, dh)
            out[a : a + step] = torch.bmm(attn[a : a + step].unsqueeze(1), v_nb).squeeze(1)
        ctx.save_for_backward(qh, kh, vh, rows, attn)
        ctx.dims = (B, S, H, dh, K, scale, step)
        return out.view(B, H, S, dh).transpose(1, 2).reshape(B, S, D)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        qh, kh, vh, rows, attn = ctx.saved_tensors
        B, S, H, dh, K, scale, step = ctx.dims
        N = B * H * S
        g = grad_out.reshape(B, S, H, dh).transpose(1, 2).reshape(N, dh)
        d_attn = torch.empty_like(attn)
        d_v = torch.zeros_like(vh)
        for a in range(0, N, step):
            r = rows[a : a + step].reshape(-1)
            v_nb = vh.index_select(0, r).view(-1, K, dh)
            g_blk = g[a : a + step]
            d_attn[a : a + step] = torch.bmm(v_nb, g_blk.unsqueeze(-1)).squeeze(-1)
            d_v.index_add_(0, r, (attn[a : a + step].unsqueeze(-1) * g_blk.unsqueeze(1)).view(-1, dh))
        d_scores = attn * (d_attn - (attn * d_attn).sum(dim=-1, keepdim=True)) * scale
        d_q = torch.empty_like(qh)
        d_k = torch.zeros_like(kh)
        for a in range(0, N, step):
            r = rows[a : a + step].reshape(-1)
            k_nb = kh.index_select(0, r).view(-1, K, dh)
            ds_blk = d_scores[a : a + step]
            d_q[a : a + step] = torch.bmm(ds_blk.unsqueeze(1), k_nb).squeeze(1)
            d_k.index_add_(0, r, (ds_blk.unsqueeze(-1) * qh[a : a + step].unsqueeze(1)).view(-1, dh))

        def back(t: torch.Tensor) -> torch.Tensor:
            return t.view(B, H, S, dh).transpose(1, 2).reshape(B, S, H * dh)

        return back(d_q), back(d_k), back(d_v), None, None, None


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
        Memory O(B·S·K·D): the neighbours' keys and values are gathered (no S × S tensor), and
        only O(B·S·(D + H·K)) is kept for backward.
    """
    return _LocalAttention.apply(q, k, v, index, neighbor_valid, num_heads)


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
