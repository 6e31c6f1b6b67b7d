"""MTR's motion decoder: intention queries refined layer by layer, a GMM head after every layer,
and endpoint NMS to pick the output modes.

Shapes: B batch, Q intention queries (64), N agents, R map polylines, F future steps,
D encoder width, E decoder width, K output modes (6). Positions in metres, centre-agent frame.
"""

from __future__ import annotations

from typing import Dict, List, Tuple

import torch
from torch import nn

from .encoder import EncodedScene
from .layers import MaskedAttention, build_mlp, sine_position_embedding

__all__ = ["LOG_STD_RANGE", "RHO_LIMIT", "GMMHead", "MTRDecoderLayer", "MTRDecoder", "map_neighbor_mask", "nms_select"]

#: Clamp of log σ (σ from 0.2 m to e⁵ m), as MTR does.
LOG_STD_RANGE: Tuple[float, float] = (-1.609, 5.0)
#: |ρ| bound: ρ = RHO_LIMIT · tanh(raw), MTR clips ρ to ±0.5.
RHO_LIMIT: float = 0.5


@torch.no_grad()
def map_neighbor_mask(points: torch.Tensor, map_pos: torch.Tensor, map_valid: torch.Tensor, k: int) -> torch.Tensor:
    """For every query point, which map polylines it may attend to: the ``k`` valid ones whose
    centres are nearest to it.

    Args:
        points: [B, Q, 2] query positions (the queries' current predicted endpoints).
        map_pos: [B, R, 2] polyline centres.
        map_valid: [B, R] bool.
        k: polylines per query (clipped to R).

    Returns:
        [B, Q, R] bool, True at the (at most) ``k`` nearest valid polylines of each query.
    """
    R = map_pos.shape[1]
    k = min(int(k), R)
    dist = torch.cdist(points, map_pos, compute_mode="donot_use_mm_for_euclid_dist")
    dist.masked_fill_(~map_valid[:, None, :], float("inf"))
    near, index = dist.topk(k, dim=-1, largest=False)
    mask = torch.zeros(dist.shape, dtype=torch.bool, device=points.device)
    mask.scatter_(-1, index, torch.isfinite(near))
    return mask


def nms_select(endpoints: torch.Tensor, scores: torch.Tensor, num_modes: int, dist_thresh: float) -> torch.Tensor:
    """Greedy endpoint NMS, batched over samples.

    Repeatedly takes the highest-scoring query not yet taken or suppressed and suppresses every
    query whose endpoint lies within ``dist_thresh`` metres of the taken one. When fewer than
    ``num_modes`` queries survive, the rest are filled with the best suppressed ones (by score).

    Args:
        endpoints: [B, Q, 2] final-step positions.
        scores: [B, Q] probabilities in [0, 1].
        num_modes: K ≤ Q picks.
        dist_thresh: suppression radius in metres.

    Returns:
        [B, K] int64 indices into Q, in pick order (descending score among survivors).
    """
    endpoints = endpoints.detach()
    avail = scores.detach().clone()
    dist = torch.cdist(endpoints, endpoints, compute_mode="donot_use_mm_for_euclid_dist")  # [B, Q, Q]
    picks: List[torch.Tensor] = []
    for _ in range(num_modes):  # K picks, each batched over B
        pick = avail.argmax(dim=-1)  # [B]
        picks.append(pick)
        near = dist.gather(1, pick[:, None, None].expand(-1, 1, dist.shape[2])).squeeze(1) < dist_thresh
        # Suppressed queries drop below every unsuppressed one ([0, 1] → [-2, -1]), keeping order.
        avail = torch.where(near & (avail >= 0), avail - 2.0, avail)
        avail = avail.scatter(1, pick[:, None], float("-inf"))
    return torch.stack(picks, dim=1)


class GMMHead(nn.Module):
    """Per query: a Gaussian per future step ``[F, 5]`` (μx, μy, log σx, log σy, ρ) and a score
    logit. μ is a learned offset from the query's anchor path; log σ is clamped to
    :data:`LOG_STD_RANGE`, ρ = :data:`RHO_LIMIT` · tanh."""

    def __init__(self, dim: int, future_len: int) -> None:
        super().__init__()
        self.future_len = future_len
        self.reg = build_mlp(dim, dim, future_len * 5, 3, norm=True)
        self.cls = build_mlp(dim, dim, 1, 3, norm=True)

    def forward(self, x: torch.Tensor, anchor: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """``x`` [B, Q, E], ``anchor`` [B, Q, F, 2] (metres) → (gmm [B, Q, F, 5], logits [B, Q])."""
        B, Q, _ = x.shape
        raw = self.reg(x).view(B, Q, self.future_len, 5)
        log_std = raw[..., 2:4].clamp(*LOG_STD_RANGE)
        rho = RHO_LIMIT * torch.tanh(raw[..., 4:5])
        gmm = torch.cat([anchor + raw[..., 0:2], log_std, rho], dim=-1)
        return gmm, self.cls(x).squeeze(-1)


class MTRDecoderLayer(nn.Module):
    """One decoder layer over Q query contents [B, Q, E]:

    1. self-attention among the queries, queries and keys carrying the static intention embedding;
    2. cross-attention to the agent tokens and (at the encoder width D) to the map tokens near each
       query's current endpoint, the query carrying the dynamic searching embedding;
    3. fusion of (centre agent, agent context, map context) into the content; FFN.
    Post-norm residual blocks throughout.
    """

    def __init__(self, dim: int, map_dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = MaskedAttention(dim, dim, dim, num_heads)
        self.agent_attn = MaskedAttention(dim, dim, dim, num_heads)
        self.map_attn = MaskedAttention(dim, map_dim, map_dim, num_heads, out_dim=dim)
        self.fusion = build_mlp(3 * dim, dim, dim, 2)
        self.ffn = nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(), nn.Linear(4 * dim, dim))
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)
        self.dropout = nn.Dropout(dropout)

    def forward(
        self,
        content: torch.Tensor,
        static_embed: torch.Tensor,
        dynamic_embed: torch.Tensor,
        center: torch.Tensor,
        agent_keys: torch.Tensor,
        agent_values: torch.Tensor,
        agent_valid: torch.Tensor,
        map_keys: torch.Tensor,
        map_values: torch.Tensor,
        map_mask: torch.Tensor,
    ) -> torch.Tensor:
        """``content``/``static_embed``/``dynamic_embed`` [B, Q, E]; ``center`` [B, E];
        ``agent_keys``/``agent_values`` [B, N, E], ``agent_valid`` [B, N]; ``map_keys``/
        ``map_values`` [B, R, D], ``map_mask`` [B, Q, R] → new content [B, Q, E]."""
        qs = content + static_embed
        content = self.norm1(content + self.dropout(self.self_attn(qs, qs, content)))
        qd = content + dynamic_embed
        agent_ctx = self.agent_attn(qd, agent_keys, agent_values, agent_valid)
        map_ctx = self.map_attn(qd, map_keys, map_values, map_mask)
        center_q = center[:, None, :].expand_as(content)
        fused = self.fusion(torch.cat([center_q, agent_ctx, map_ctx], dim=-1))
        content = self.norm2(content + self.dropout(fused))
        return self.norm3(content + self.dropout(self.ffn(content)))


class MTRDecoder(nn.Module):
    """Intention queries → ``num_layers`` decoder layers, each followed by its own GMM head.

    Static intention query of query q: MLP(sine(intention point q)). Dynamic searching query:
    MLP(sine(current endpoint)), the endpoint starting at the intention point and then taken
    (detached) from the previous layer's prediction; it also picks the ``num_map_neighbors``
    polylines each query may attend to.

    Each query's μ is regressed as an offset from its anchor path, the constant-speed straight
    line from the origin to its intention point (``anchor_t = (t + 1) / F · intention``). MTR
    regresses μ directly; with the offset, the queries that are not the positive one of a sample
    still point towards their own intention (distinct modes from the start of training) and the
    initial NLL is far smaller.

    Map attention is computed densely over the R polylines with a per-query mask of the nearest
    ``num_map_neighbors`` (exactly equivalent to gathering them, and cheaper here because the
    [B, H, Q, R] score tensor is smaller than gathered [B, Q, k, D] keys and values).
    """

    def __init__(
        self,
        *,
        d_model: int,
        decoder_d_model: int,
        num_layers: int,
        num_heads: int,
        num_map_neighbors: int,
        future_len: int,
        dropout: float,
    ) -> None:
        super().__init__()
        E = decoder_d_model
        self.dim = E
        self.map_dim = d_model
        self.num_map_neighbors = num_map_neighbors
        self.center_proj = nn.Linear(d_model, E)
        self.agent_proj = nn.Linear(d_model, E)
        self.static_query_mlp = build_mlp(E, E, E, 2)
        self.dynamic_query_mlp = build_mlp(E, E, E, 2)
        self.layers = nn.ModuleList(MTRDecoderLayer(E, d_model, num_heads, dropout) for _ in range(num_layers))
        self.heads = nn.ModuleList(GMMHead(E, future_len) for _ in range(num_layers))
        self.future_len = future_len

    def forward(self, scene: EncodedScene, intention_points: torch.Tensor) -> List[Dict[str, torch.Tensor]]:
        """``scene`` from the encoder, ``intention_points`` [Q, 2] → one dict per layer with
        ``"gmm"`` [B, Q, F, 5] and ``"logits"`` [B, Q]."""
        B = scene.center.shape[0]
        dtype = scene.center.dtype
        intention = intention_points.to(dtype)[None].expand(B, -1, -1)  # [B, Q, 2]
        static_embed = self.static_query_mlp(sine_position_embedding(intention, self.dim))
        center = self.center_proj(scene.center)
        # Each query's content starts as centre agent + its own intention embedding, so queries
        # differ from the first layer on (with MTR's zero start they differ only through attention
        # weights, which left them nearly identical after init in our small CPU configurations).
        content = center[:, None, :] + static_embed

        agent_values = self.agent_proj(scene.agent_tokens)
        agent_keys = agent_values + sine_position_embedding(scene.agent_pos, self.dim)
        map_values = scene.map_tokens
        map_keys = map_values + sine_position_embedding(scene.map_pos, self.map_dim)

        frac = torch.arange(1, self.future_len + 1, device=intention.device, dtype=dtype) / self.future_len
        anchor = intention[:, :, None, :] * frac[:, None]  # [B, Q, F, 2]
        endpoint = intention
        outputs: List[Dict[str, torch.Tensor]] = []
        for layer, head in zip(self.layers, self.heads):
            dynamic_embed = self.dynamic_query_mlp(sine_position_embedding(endpoint, self.dim))
            map_mask = map_neighbor_mask(endpoint, scene.map_pos, scene.map_valid, self.num_map_neighbors)
            content = layer(
                content, static_embed, dynamic_embed, center,
                agent_keys, agent_values, scene.agent_valid, map_keys, map_values, map_mask,
            )
            gmm, logits = head(content, anchor)
            outputs.append({"gmm": gmm, "logits": logits})
            endpoint = gmm[:, :, -1, 0:2].detach()
        return outputs
