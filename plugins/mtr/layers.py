"""Building blocks of the MTR expert: MLPs, the PointNet-like polyline encoder, sine position
encodings, k-nearest-neighbour search and local (kNN) attention, and a masked multi-head
attention that never returns NaN on all-masked rows.

Everything is pure PyTorch, batched, device-agnostic and deterministic on CPU. Shapes use
B batch, S tokens, R polylines, P points per polyline, C input channels, D width, H heads,
K neighbours per token. Positions are x, y in metres in the centre-agent frame.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from apekit.data.map_encoding import expand_map_polylines

__all__ = [
    "build_mlp",
    "PolylineEncoder",
    "sine_position_embedding",
    "knn_neighbors",
    "LocalAttentionPattern",
    "local_attention_pattern",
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

    def forward(self, points: torch.Tensor, mask: torch.Tensor,
                types: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """Encode ``points`` [B, R, P, C] with ``mask`` [B, R, P] (bool, True = valid) into
        tokens [B, R, D] and their validity [B, R] (True where any point is valid).

        Only polylines with a valid point are computed (padding slots, often most of MTR's 768
        map slots and 64 agent slots on real data, are gathered out and get the zero token).
        ``types`` [B, R, P]: ``points`` is a ``type_index`` map ([B, R, P, 9],
        :mod:`apekit.data.map_encoding`), expanded to the one-hot layout for the gathered
        polylines only (the same values as gathering from the one-hot batch)."""
        B, R, P, C = points.shape
        valid = mask.any(dim=-1)
        ids = valid.reshape(-1).nonzero().squeeze(1)  # [M] flat ids of non-empty polylines
        m = mask.reshape(B * R, P).index_select(0, ids)[None]  # [1, M, P]
        pts = points.reshape(B * R, P, C).index_select(0, ids)[None]  # [1, M, P, C]
        if types is not None:
            pts = expand_map_polylines(pts, types.to(pts.device).reshape(B * R, P).index_select(0, ids)[None])
        pts = torch.where(m[..., None], pts, torch.zeros_like(pts))  # padding may be non-finite
        ones = torch.ones(m.shape[:2], dtype=torch.bool, device=m.device)
        if self.activation_checkpointing and torch.is_grad_enabled():
            pooled = checkpoint(self._points, pts, m, ones, use_reentrant=False)
        else:
            pooled = self._points(pts, m, ones)
        tokens = self.out(pooled[0])  # [M, D]
        out = tokens.new_zeros(B * R, tokens.shape[-1]).index_copy(0, ids, tokens)
        return out.view(B, R, -1), valid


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


@dataclass
class LocalAttentionPattern:
    """Who attends to whom, for every head: a block-diagonal sparse [N, N] matrix, N = B·H·S
    (block b·H + h is sample b's kNN graph), with exactly K entries per row.

    Attributes:
        num_heads: H.
        shape: (B, S, K).
        crow, col: CSR structure of the pattern (columns sorted within each row), int32 when it fits.
        crow_t, col_t: CSR structure of its transpose.
        perm_t: [N·K] positions that reorder the pattern's values into the transpose's.
        keep: [N, K] bool, False for neighbours that must get zero weight.
        row_ok: [N, 1] bool, False for rows without any valid neighbour (their output is zero).
    """

    num_heads: int
    shape: Tuple[int, int, int]
    crow: torch.Tensor
    col: torch.Tensor
    crow_t: torch.Tensor
    col_t: torch.Tensor
    perm_t: torch.Tensor
    keep: torch.Tensor
    row_ok: torch.Tensor
    _zeros: dict = field(default_factory=dict, repr=False)

    def structure(self, dtype: torch.dtype) -> torch.Tensor:
        """The pattern as a CSR matrix of zeros (the ``input`` of ``sampled_addmm``; cached)."""
        if dtype not in self._zeros:
            self._zeros[dtype] = torch.zeros(self.col.numel(), dtype=dtype, device=self.col.device)
        return _csr(self.crow, self.col, self._zeros[dtype], self.crow.numel() - 1)


@torch.no_grad()
def local_attention_pattern(index: torch.Tensor, neighbor_valid: torch.Tensor, num_heads: int) -> LocalAttentionPattern:
    """Build the sparse pattern of :func:`local_attention` from :func:`knn_neighbors`' output
    (``index`` / ``neighbor_valid`` [B, S, K]); done once per forward and shared by every layer."""
    B, S, K = index.shape
    H = num_heads
    G = B * H
    N = G * S
    dev = index.device
    itype = torch.int32 if N * K < 2**31 - 1 else torch.int64
    index, order = index.sort(dim=-1)  # CSR wants sorted columns; neighbour order is irrelevant
    neighbor_valid = neighbor_valid.gather(-1, order)
    block = torch.arange(G, device=dev).view(B, H, 1, 1)
    col = (index[:, None] + block * S).reshape(-1)
    crow = torch.arange(0, N * K + 1, K, device=dev)
    # Transpose of sample b's S × S pattern, then replicated over heads with block offsets.
    flat = index.reshape(B, S * K)
    perm_b = torch.sort(flat, dim=-1, stable=True).indices  # [B, S*K] entries grouped by column
    rows_b = torch.div(perm_b, K, rounding_mode="floor")  # querying token of each entry
    counts = torch.zeros(B, S, dtype=torch.long, device=dev).scatter_add_(1, flat, torch.ones_like(flat))
    starts_b = torch.cumsum(counts, dim=1) - counts  # [B, S] offset of each transposed row
    crow_t = torch.cat([(starts_b[:, None] + block.view(B, H, 1) * (S * K)).reshape(-1), crow.new_tensor([N * K])])
    col_t = (rows_b[:, None] + block.view(B, H, 1) * S).reshape(-1)
    perm_t = (perm_b[:, None] + block.view(B, H, 1) * (S * K)).reshape(-1)
    keep = neighbor_valid[:, None].expand(B, H, S, K).reshape(N, K)
    return LocalAttentionPattern(
        num_heads=H,
        shape=(B, S, K),
        crow=crow.to(itype),
        col=col.to(itype),
        crow_t=crow_t.to(itype),
        col_t=col_t.to(itype),
        perm_t=perm_t,
        keep=keep,
        row_ok=keep.any(dim=-1, keepdim=True),
    )


def _csr(crow: torch.Tensor, col: torch.Tensor, values: torch.Tensor, n: int) -> torch.Tensor:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*[Ss]parse CSR tensor support is in beta.*")
        return torch.sparse_csr_tensor(crow, col, values, size=(n, n), check_invariants=False)


class _LocalAttention(torch.autograd.Function):
    """Local attention as sparse matrix products over the fixed kNN pattern, with a
    hand-written backward. Scores are a sampled dense-dense product (``sampled_addmm``), outputs
    and gradients sparse × dense products (CSR, and CSR of the transpose for the key/value
    gradients). Nothing of size [N, K, dh] is ever materialised; saved for backward: per-head
    q, k, v ([N, dh]) and the attention weights [N, K]. Deterministic on CPU (row-wise kernels).
    """

    @staticmethod
    def forward(ctx, q, k, v, pattern: LocalAttentionPattern):  # type: ignore[override]
        B, S, K = pattern.shape
        H = pattern.num_heads
        D = q.shape[-1]
        dh = D // H
        N = B * H * S
        scale = dh**-0.5

        def per_head(t: torch.Tensor) -> torch.Tensor:
            return t.reshape(B, S, H, dh).transpose(1, 2).reshape(N, dh)

        qh, kh, vh = per_head(q), per_head(k), per_head(v)
        structure = pattern.structure(q.dtype)
        scores = torch.sparse.sampled_addmm(structure, qh, kh.t(), beta=0.0, alpha=scale).values().view(N, K)
        scores = scores.masked_fill(~pattern.keep, torch.finfo(scores.dtype).min)
        attn = scores.softmax(dim=-1).mul_(pattern.row_ok.to(scores.dtype))
        out = _csr(pattern.crow, pattern.col, attn.reshape(-1), N) @ vh  # [N, dh]
        ctx.save_for_backward(qh, kh, vh, attn)
        ctx.pattern = pattern
        ctx.dims = (B, S, H, dh, K, scale)
        return out.view(B, H, S, dh).transpose(1, 2).reshape(B, S, D)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        qh, kh, vh, attn = ctx.saved_tensors
        p: LocalAttentionPattern = ctx.pattern
        B, S, H, dh, K, scale = ctx.dims
        N = B * H * S
        g = grad_out.reshape(B, S, H, dh).transpose(1, 2).reshape(N, dh)
        structure = p.structure(g.dtype)
        d_attn = torch.sparse.sampled_addmm(structure, g, vh.t(), beta=0.0).values().view(N, K)
        d_v = _csr(p.crow_t, p.col_t, attn.reshape(-1)[p.perm_t], N) @ g
        d_scores = (attn * (d_attn - (attn * d_attn).sum(dim=-1, keepdim=True))).mul_(scale)
        d_q = _csr(p.crow, p.col, d_scores.reshape(-1), N) @ kh
        d_k = _csr(p.crow_t, p.col_t, d_scores.reshape(-1)[p.perm_t], N) @ qh

        def back(t: torch.Tensor) -> torch.Tensor:
            return t.view(B, H, S, dh).transpose(1, 2).reshape(B, S, H * dh)

        return back(d_q), back(d_k), back(d_v), None


def local_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, pattern: LocalAttentionPattern) -> torch.Tensor:
    """Multi-head attention of every token over its K neighbours only.

    Args:
        q, k, v: [B, S, D] projected queries, keys and values (D divisible by the pattern's H).
        pattern: from :func:`local_attention_pattern` (kNN graph of :func:`knn_neighbors`).

    Returns:
        [B, S, D] attended values; rows with no valid neighbour are zero (never NaN).
        Memory O(B·S·(D + H·K)): no S × S tensor and no gathered [B, S, K, D] keys either.
    """
    return _LocalAttention.apply(q, k, v, pattern)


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
