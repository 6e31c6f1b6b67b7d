"""MTR's scene encoder: polyline encoders → local-attention transformer → dense future
prediction of every agent, fused back into the agent tokens.

Input is a UniTraj batch's ``input_dict`` (centre-agent frame, metres). Shapes: B batch,
N agents, T past steps, R map polylines, P points per polyline, F future steps, D width.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from apekit.data.layout import XY, agent_columns, agent_feature_dim, dt_s
from apekit.data.map_encoding import MAP_TYPE_KEY

from .layers import (
    LocalAttentionPattern,
    PolylineEncoder,
    build_mlp,
    knn_neighbors,
    local_attention,
    local_attention_pattern,
    sine_position_embedding,
)

__all__ = ["EncodedScene", "LocalEncoderLayer", "MTREncoder", "constant_velocity_rollout"]


def constant_velocity_rollout(
    d: Mapping[str, Any], agent_pos: torch.Tensor, agent_valid: torch.Tensor, future_len: int
) -> torch.Tensor:
    """[B, N, F, 4] x, y, vx, vy of every agent moving on at its last observed velocity.

    The velocity is ``obj_trajs``' velocity columns (:class:`apekit.data.layout.AgentColumns`)
    at the agent's last valid step (used only when ``obj_trajs`` has 18 + T columns; otherwise
    the velocity is zero); the step length is :func:`apekit.data.layout.dt_s` (the batch's
    ``dt_s`` [B], 0.1 s without it). Invalid agents get zeros. This is the prior the dense-future
    head predicts a residual from.
    """
    obj = d["obj_trajs"]
    mask = d["obj_trajs_mask"].bool()
    B, N, T, C = obj.shape
    vel = obj.new_zeros(B, N, 2)
    if C == agent_feature_dim(T):
        steps = torch.arange(1, T + 1, device=obj.device)
        last = (mask.long() * steps).argmax(dim=-1)  # [B, N]
        vel = obj[..., agent_columns(T).velocity].gather(2, last[:, :, None, None].expand(B, N, 1, 2)).squeeze(2)
    vel = torch.where(agent_valid[..., None], vel, 0.0)
    dt = dt_s(d, dtype=obj.dtype, device=obj.device)
    t = torch.arange(1, future_len + 1, device=obj.device, dtype=obj.dtype)[None, :] * dt.reshape(-1, 1)  # [B, F]
    xy = torch.where(agent_valid[..., None], agent_pos, 0.0)[:, :, None, :] + vel[:, :, None, :] * t[:, None, :, None]
    return torch.cat([xy, vel[:, :, None, :].expand(B, N, future_len, 2)], dim=-1)


@dataclass
class EncodedScene:
    """What :class:`MTREncoder` returns.

    Attributes:
        agent_tokens: [B, N, D] agent features after the transformer and dense-future fusion.
        agent_valid: [B, N] bool, agents with at least one valid past step.
        agent_pos: [B, N, 2] agents' last observed x, y (metres).
        map_tokens: [B, R, D] polyline features after the transformer.
        map_valid: [B, R] bool, polylines with at least one valid point.
        map_pos: [B, R, 2] polyline centres (metres).
        center: [B, D] the centre agent's token (``agent_tokens`` at ``track_index_to_predict``).
        dense_future: [B, N, F, 4] predicted future x, y (metres), vx, vy (m/s) of every agent.
    """

    agent_tokens: torch.Tensor
    agent_valid: torch.Tensor
    agent_pos: torch.Tensor
    map_tokens: torch.Tensor
    map_valid: torch.Tensor
    map_pos: torch.Tensor
    center: torch.Tensor
    dense_future: torch.Tensor


class LocalEncoderLayer(nn.Module):
    """One post-norm transformer layer whose self-attention is restricted to each token's K
    nearest tokens: ``x = LN(x + Attn_kNN(x + pe, x + pe, x)); x = LN(x + FFN(x))``."""

    def __init__(self, d_model: int, num_heads: int, dropout: float, activation_checkpointing: bool) -> None:
        super().__init__()
        if d_model % num_heads != 0:
            raise ValueError(f"d_model={d_model} is not divisible by num_attn_heads={num_heads}")
        self.num_heads = num_heads
        self.activation_checkpointing = activation_checkpointing
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(nn.Linear(d_model, 4 * d_model), nn.ReLU(), nn.Linear(4 * d_model, d_model))
        self.dropout = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, pos_embed: torch.Tensor, valid: torch.Tensor, pattern: LocalAttentionPattern
    ) -> torch.Tensor:
        """``x``, ``pos_embed`` [B, S, D]; ``valid`` [B, S]; ``pattern`` the kNN graph
        (:func:`local_attention_pattern`) → [B, S, D] (invalid tokens zero)."""
        if self.activation_checkpointing and torch.is_grad_enabled():
            # Only the layer's input is kept; its activations ([B, S, 4D] FFN ones included) are
            # recomputed in backward (dropout masks replayed from the saved RNG state).
            return checkpoint(self._forward, x, pos_embed, valid, pattern, use_reentrant=False)
        return self._forward(x, pos_embed, valid, pattern)

    def _forward(self, x, pos_embed, valid, pattern):
        xp = x + pos_embed
        q, k, v = self.q_proj(xp), self.k_proj(xp), self.v_proj(x)
        attn = local_attention(q, k, v, pattern)
        x = self.norm1(x + self.dropout(self.out_proj(attn)))
        x = self.norm2(x + self.dropout(self.ffn(x)))
        return x * valid[..., None].to(x.dtype)


class MTREncoder(nn.Module):
    """Agents and map polylines → tokens, local attention over both, dense future of agents.

    Args:
        num_input_attr_agent: channels of ``obj_trajs`` (18 + T); the validity mask is appended.
        num_input_attr_map: channels of ``map_polylines`` (29).
        d_model: D.
        num_layers: transformer layers.
        num_heads: attention heads.
        num_neighbors: K of the local attention.
        future_len: F of the dense future prediction.
        agent_mlp_channels / agent_mlp_layers: agent polyline encoder (1 layer before pooling).
        map_mlp_channels / map_mlp_layers / map_pre_mlp_layers: map polyline encoder.
        dropout: dropout rate.
        activation_checkpointing: recompute polyline-encoder and transformer-layer activations in
            backward instead of storing them (MTR's paper size then trains in < 8 GiB).
    """

    def __init__(
        self,
        *,
        num_input_attr_agent: int,
        num_input_attr_map: int,
        d_model: int,
        num_layers: int,
        num_heads: int,
        num_neighbors: int,
        future_len: int,
        agent_mlp_channels: int,
        agent_mlp_layers: int,
        map_mlp_channels: int,
        map_mlp_layers: int,
        map_pre_mlp_layers: int,
        dropout: float,
        activation_checkpointing: bool,
    ) -> None:
        super().__init__()
        self.d_model = d_model
        self.num_heads = num_heads
        self.num_neighbors = num_neighbors
        self.future_len = future_len
        self.agent_encoder = PolylineEncoder(
            num_input_attr_agent + 1, agent_mlp_channels, agent_mlp_layers, 1, d_model, activation_checkpointing
        )
        self.map_encoder = PolylineEncoder(
            num_input_attr_map, map_mlp_channels, map_mlp_layers, map_pre_mlp_layers, d_model, activation_checkpointing
        )
        self.layers = nn.ModuleList(
            LocalEncoderLayer(d_model, num_heads, dropout, activation_checkpointing) for _ in range(num_layers)
        )
        self.dense_pos_mlp = build_mlp(d_model, d_model, d_model, 2)
        self.dense_future_head = build_mlp(2 * d_model, d_model, future_len * 4, 3)
        self.future_encoder = build_mlp(future_len * 4, d_model, d_model, 2)
        self.future_fusion = build_mlp(2 * d_model, d_model, d_model, 2)
        self.future_norm = nn.LayerNorm(d_model)

    def _transformer(self, x: torch.Tensor, pos: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """The local-attention layers over tokens ``x`` [B, S, D] at ``pos`` [B, S, 2] (``valid``
        [B, S]) → [B, S, D], invalid tokens zero.

        Valid tokens are first packed to the front of each sample (stable order) and the batch is
        cut to the largest valid count S' ≤ S, so padding slots cost nothing; results per token
        are the same as without packing (padding is masked everywhere and never attended to).
        """
        B, S, D = x.shape
        order = torch.sort((~valid).to(torch.uint8), dim=1, stable=True).indices
        packed = max(1, int(valid.sum(dim=1).max()))
        keep = order[:, :packed]  # [B, S'] original slots of the packed tokens
        xc = x.gather(1, keep[..., None].expand(-1, -1, D))
        pc = pos.gather(1, keep[..., None].expand(-1, -1, 2))
        vc = valid.gather(1, keep)
        pos_embed = sine_position_embedding(pc, self.d_model)
        index, neighbor_valid = knn_neighbors(pc, vc, self.num_neighbors)  # once, reused by every layer
        pattern = local_attention_pattern(index, neighbor_valid, self.num_heads)
        for layer in self.layers:
            xc = layer(xc, pos_embed, vc, pattern)
        return torch.zeros_like(x).scatter(1, keep[..., None].expand(-1, -1, D), xc)

    def forward(self, d: Mapping[str, Any]) -> EncodedScene:
        """Encode one batch's ``input_dict`` ``d`` (keys as in the UniTraj batch spec)."""
        obj = d["obj_trajs"]
        obj_mask = d["obj_trajs_mask"].bool()
        roads = d["map_polylines"]
        road_mask = d["map_polylines_mask"].bool()
        B, N = obj.shape[:2]

        agent_in = torch.cat([obj, obj_mask[..., None].to(obj.dtype)], dim=-1)
        agent_tok, agent_valid = self.agent_encoder(agent_in, obj_mask)
        # a type_index map (apekit.data.map_encoding) is expanded for its non-empty polylines only
        map_tok, map_valid = self.map_encoder(roads, road_mask, types=d.get(MAP_TYPE_KEY))
        # Positions of padding slots may be anything (even NaN): pin them to the origin.
        agent_pos = torch.where(agent_valid[..., None], d["obj_trajs_last_pos"][..., XY].to(obj.dtype), 0.0)
        map_pos = torch.where(map_valid[..., None], d["map_polylines_center"][..., XY].to(obj.dtype), 0.0)

        x = torch.cat([agent_tok, map_tok], dim=1)  # [B, S, D]
        pos = torch.cat([agent_pos, map_pos], dim=1)
        valid = torch.cat([agent_valid, map_valid], dim=1)
        x = self._transformer(x, pos, valid)
        agent_tok, map_tok = x[:, :N], x[:, N:]
        pos_embed = sine_position_embedding(agent_pos, self.d_model)

        # Dense future of every agent (offsets from its constant-velocity rollout), encoded and
        # fused back into the agent tokens.
        dense_in = torch.cat([agent_tok, self.dense_pos_mlp(pos_embed)], dim=-1)
        raw = self.dense_future_head(dense_in).view(B, N, self.future_len, 4)
        dense_future = raw + constant_velocity_rollout(d, agent_pos, agent_valid, self.future_len)
        future_feat = self.future_encoder(dense_future.flatten(2))
        fused = self.future_fusion(torch.cat([agent_tok, future_feat], dim=-1))
        agent_tok = self.future_norm(agent_tok + fused) * agent_valid[..., None].to(x.dtype)

        center_index = d["track_index_to_predict"].long().to(obj.device)
        center = agent_tok[torch.arange(B, device=obj.device), center_index]
        return EncodedScene(
            agent_tokens=agent_tok,
            agent_valid=agent_valid,
            agent_pos=agent_pos,
            map_tokens=map_tok,
            map_valid=map_valid,
            map_pos=map_pos,
            center=center,
            dense_future=dense_future,
        )
