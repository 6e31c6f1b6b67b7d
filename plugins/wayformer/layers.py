"""Building blocks of the Wayformer expert: MLPs, fused masked attention, pre-LN blocks.

Every attention goes through :func:`torch.nn.functional.scaled_dot_product_attention` with a
*key-padding* mask of shape ``[B, 1, 1, S]`` (broadcast over heads and queries), so no
``[B, H, L, S]`` score or mask tensor is ever materialised on the CPU fast path.

Masking conventions: masks are bool, **True where a token is real** (UniTraj's convention for
``obj_trajs_mask`` / ``map_polylines_mask``). A query whose keys are all padding would get a
softmax over an empty set (NaN); :func:`masked_attention` lets such rows attend to every key
(finite, meaningless numbers) and then zeroes their output, so a residual block leaves those
tokens unchanged.

Dropout is applied to the outputs of attention and feed-forward sub-layers (residual dropout),
not to the attention probabilities: SDPA's CPU kernels fall back to the unfused path as soon as
``dropout_p > 0`` (measured 0.66 s → 8.9 s for one 192 × 11 000 cross-attention at B = 32).
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn


class MLP(nn.Module):
    """``num_layers`` linear layers with GELU between them (none after the last).

    ``[..., in_dim] -> [..., out_dim]``; hidden layers have width ``out_dim``.
    ``first_bias=False`` drops the first layer's bias (for inputs that carry a one-hot, whose
    weight columns already act as a bias).
    """

    def __init__(self, in_dim: int, out_dim: int, num_layers: int = 1, *, first_bias: bool = True) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        dim = in_dim
        for i in range(num_layers):
            layers.append(nn.Linear(dim, out_dim, bias=first_bias or i > 0))
            if i < num_layers - 1:
                layers.append(nn.GELU())
            dim = out_dim
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class FeedForward(nn.Module):
    """Transformer FFN ``D -> hidden -> D`` with GELU: ``[..., D] -> [..., D]``."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


def masked_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: Optional[torch.Tensor]
) -> torch.Tensor:
    """Fused scaled dot-product attention with a key-padding mask, safe on all-padding rows.

    Args:
        q: ``[B, H, L, d]`` queries.
        k, v: ``[B, H, S, d]``.
        key_mask: ``[B, S]`` bool, True where a key is real, or None (all real).

    Returns:
        ``[B, H, L, d]``; rows whose keys are all padding are exactly zero.
    """
    if key_mask is None:
        return F.scaled_dot_product_attention(q, k, v)
    has_key = key_mask.any(dim=-1)  # [B]
    safe = key_mask | ~has_key[:, None]
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=safe[:, None, None, :])
    return out * has_key[:, None, None, None].to(out.dtype)


class MultiHeadAttention(nn.Module):
    """Multi-head attention, query from ``x_q`` and keys/values from ``x_kv``.

    q, k and v have separate projections: slicing one fused ``D -> 2D`` output into k and v
    makes autograd zero-fill and copy the whole ``[B, S, 2D]`` gradient, which costs more on a
    long key sequence than the second GEMM saves. Heads are split as strided views
    (``[B, S, D] -> [B, H, S, d]``), the layout SDPA's CPU kernel reads without a copy.

    k and v have no bias: a key bias adds the same score to every key of a query (softmax
    ignores it) and a value bias adds a constant the output projection's bias already
    provides, while on ~10^4 tokens a bias costs a full-size copy and a reduction per step.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"hidden_size={dim} is not divisible by tx_num_heads={num_heads}")
        self.dim = dim
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.out = nn.Linear(dim, dim)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, S, D] -> [B, H, S, d]`` (a view)."""
        b, s, _ = x.shape
        return x.view(b, s, self.num_heads, self.head_dim).transpose(1, 2)

    def forward(
        self,
        x_q: torch.Tensor,
        x_kv: Optional[torch.Tensor] = None,
        key_mask: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """``x_q`` ``[Bq, L, D]`` (Bq = B, or 1 for queries shared by the batch), ``x_kv``
        ``[B, S, D]`` (None: self-attention), ``key_mask`` ``[B, S]`` bool → ``[B, L, D]``."""
        if x_kv is None:
            x_kv = x_q
        q, k, v = self._heads(self.q(x_q)), self._heads(self.k(x_kv)), self._heads(self.v(x_kv))
        if q.shape[0] != k.shape[0]:
            q = q.expand(k.shape[0], -1, -1, -1)
        o = masked_attention(q, k, v, key_mask)  # [B, H, L, d]
        b, _, length, _ = o.shape
        return self.out(o.transpose(1, 2).reshape(b, length, self.dim))


class SelfAttentionBlock(nn.Module):
    """Pre-LN transformer encoder block: ``x + MHA(LN x)``, then ``x + FFN(LN x)``.

    ``x`` ``[B, S, D]``, ``mask`` ``[B, S]`` bool (True = real key) → ``[B, S, D]``.
    """

    def __init__(self, dim: int, num_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm_attn = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, num_heads)
        self.norm_ffn = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        x = x + self.drop(self.attn(self.norm_attn(x), key_mask=mask))
        return x + self.drop(self.ffn(self.norm_ffn(x)))


class CrossAttentionBlock(nn.Module):
    """Pre-LN cross-attention block (Perceiver style): queries attend to a context.

    ``x + MHA(LN_q x, LN_kv ctx)``, then ``x + FFN(LN x)``. ``x`` ``[Bq, L, D]`` with Bq = B
    or 1 (learned latents shared by the batch), ``ctx`` ``[B, S, D]``, ``ctx_mask`` ``[B, S]``
    bool → ``[B, L, D]``.
    """

    def __init__(self, dim: int, num_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, num_heads)
        self.norm_ffn = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_dim)
        self.drop = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, ctx: torch.Tensor, ctx_mask: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        x = x + self.drop(self.attn(self.norm_q(x), self.norm_kv(ctx), key_mask=ctx_mask))
        return x + self.drop(self.ffn(self.norm_ffn(x)))


class TimeAgentBlock(nn.Module):
    """Factorised attention on agent tokens: along time within each agent, then along agents
    within each time step (the Wayformer paper's factorised encoder, one block of each).

    ``x`` ``[B, N, T, D]``, ``mask`` ``[B, N, T]`` bool (True = valid step) → ``[B, N, T, D]``.
    Padding keys are excluded; a fully padded agent (or time step) is left unchanged by the
    attention and only passes through the FFN.
    """

    def __init__(self, dim: int, num_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.time = SelfAttentionBlock(dim, num_heads, ffn_dim, dropout)
        self.agent = SelfAttentionBlock(dim, num_heads, ffn_dim, dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, n, t, d = x.shape
        x = self.time(x.reshape(b * n, t, d), mask.reshape(b * n, t)).view(b, n, t, d)
        xa = x.transpose(1, 2).reshape(b * t, n, d)
        ma = mask.transpose(1, 2).reshape(b * t, n)
        return self.agent(xa, ma).view(b, t, n, d).transpose(1, 2)


def compact_valid(mask: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Indices that move the real tokens of each row to the front, in their original order.

    Args:
        mask: ``[B, S]`` bool, True where a token is real.

    Returns:
        ``index`` ``[B, L]`` int64 into the S axis and ``valid`` ``[B, L]`` bool, where
        ``L = max(1, max_b mask[b].sum())``: the real tokens of row b come first, then padding
        (``valid`` False). Gathering with ``index`` shrinks every later op from S to L tokens.
    """
    length = max(1, int(mask.sum(dim=1).max().item())) if mask.numel() else 1
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)
    index = order[:, :length]
    valid = torch.take_along_dim(mask, index, dim=1)
    return index, valid


class _ConcatLinear(torch.autograd.Function):
    """``cat([head, F.linear(x, weight, bias)], dim=1)`` computed into one buffer (CPU path of
    :func:`concat_linear`; see there)."""

    @staticmethod
    def forward(ctx, head, x, weight, bias):  # type: ignore[override]
        b, a, d = head.shape
        out = head.new_empty(b, a + x.shape[1], d)
        out[:, :a].copy_(head)
        w_t = weight.t()
        for i in range(b):  # each out[i, a:] is a contiguous [L, D] block: the GEMM writes it directly
            if bias is None:
                torch.mm(x[i], w_t, out=out[i, a:])
            else:
                torch.addmm(bias, x[i], w_t, out=out[i, a:])
        ctx.save_for_backward(x, weight)
        ctx.head_len = a
        ctx.has_bias = bias is not None
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        x, weight = ctx.saved_tensors
        a = ctx.head_len
        grad = grad.contiguous()
        g_head = grad[:, :a] if ctx.needs_input_grad[0] else None
        g_x = g_w = g_b = None
        if ctx.needs_input_grad[1]:
            g_x = x.new_empty(x.shape)
            for i in range(x.shape[0]):
                torch.mm(grad[i, a:], weight, out=g_x[i])
        if ctx.needs_input_grad[2]:  # sum over the batch of [D, L] @ [L, C]: no [B*L, D] copy of grad
            g_w = weight.new_zeros(weight.shape)
            for i in range(x.shape[0]):
                g_w.addmm_(grad[i, a:].t(), x[i])
        if ctx.has_bias and ctx.needs_input_grad[3]:
            g_b = grad[:, a:].sum(dim=(0, 1))
        return g_head, g_x, g_w, g_b


def concat_linear(
    head: torch.Tensor, x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None
) -> torch.Tensor:
    """``torch.cat([head, F.linear(x, weight, bias)], dim=1)`` without the concatenation copy.

    Args:
        head: ``[B, A, D]`` tokens that come first (e.g. the agent tokens).
        x: ``[B, L, C]`` inputs of the linear layer whose outputs follow (e.g. map points).
        weight, bias: ``[D, C]`` and ``[D]`` (or None).

    Returns:
        ``[B, A + L, D]``. On the CPU the linear layer's GEMMs write straight into the token
        buffer, one ``[L, D]`` block per sample, and the backward reads the incoming gradient in
        place; ``torch.cat`` instead copies the ``[B, L, D]`` output once forward and, because a
        slice ``[:, A:]`` of a ``[B, A + L, D]`` gradient cannot be viewed as ``[B*L, D]``,
        copies that gradient again before the weight-gradient GEMM (~10^4 map tokens per sample
        at UniTraj's size: two ~350 MB copies a step). Same result up to float summation order
        (the weight gradient is accumulated per sample). Other devices: plain ``torch.cat``.
    """
    if head.device.type != "cpu" or x.dim() != 3 or not x.is_contiguous():
        return torch.cat([head, F.linear(x, weight, bias)], dim=1)
    return _ConcatLinear.apply(head, x, weight, bias)
