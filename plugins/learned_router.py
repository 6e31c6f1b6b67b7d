"""The learned concurrent router (plugin ``learned``), the APE paper's routing function.

A head on the deep expert's shared scene encoder (``SceneFeatures.center`` ``[B, D]``, detached)
and a candidate encoder over each candidate's K modes (``[F, 2]`` trajectories and their
probabilities), then 3 dense layers of width ``width`` (the paper's 256; 128 for a small
expert: :func:`default_width`) to a scalar score per candidate.
Objectives: ``"bradley_terry"`` (:func:`bradley_terry_loss`, logistic sigmoid over pairs
ranked by the footprints' ranking error, minADE_K by default; ``pair_weighting="uniform"`` or
``"regret"``) or ``"regression"``.
Details: ``docs/routing.md`` (The learned router).
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from apekit.hookspecs import hookimpl
from apekit.interfaces import SceneFeatures
from apekit.routing.base import Candidates, Router
from apekit.routing.ranking import preference_pairs
from apekit.typing import Batch


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.LayerNorm(h), nn.ReLU(), nn.Linear(h, o))


def _param(layer: nn.Module, name: str) -> Optional[torch.Tensor]:
    """``layer.<name>`` without ``nn.Module.__getattr__`` for a plain registered parameter."""
    p = layer._parameters.get(name, _MISSING)
    return getattr(layer, name) if p is _MISSING else p


_MISSING = object()


def _run(seq: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``seq(x)`` with its Linear / LayerNorm / ReLU layers called as the functional ops they
    wrap (the same kernels, so bit-identical results) instead of through ``nn.Module.__call__``;
    ReLU runs in place on the previous layer's fresh output (neither a Linear's nor a
    LayerNorm's backward reads its output). At batch 1 the router is a chain of ~20 tiny ops, so
    per-call module dispatch is a visible share of its latency. Any other layer, or a layer with
    hooks, is called as is.
    """
    fresh = False  # x is an intermediate this function allocated (safe to overwrite)
    for layer in seq._modules.values():
        kind = type(layer)
        if layer._forward_hooks or layer._forward_pre_hooks:
            x, fresh = layer(x), False
        elif kind is nn.Linear:
            x, fresh = F.linear(x, _param(layer, "weight"), _param(layer, "bias")), True
        elif kind is nn.LayerNorm:
            x = F.layer_norm(x, layer.normalized_shape, _param(layer, "weight"), _param(layer, "bias"), layer.eps)
            fresh = True
        elif kind is nn.ReLU:
            x = torch.relu_(x) if fresh else torch.relu(x)
        else:
            x, fresh = layer(x), False
    return x


#: The paper's width of the dense layers.
PAPER_WIDTH = 256
#: The width for a small deep expert: one whose scene embedding has at most
#: :data:`SMALL_EMBEDDING_DIM` dimensions (the ``small`` MTR and Wayformer variants). Chosen on
#: the development shifts (README, "Development protocol", item 22); it halves the router's
#: share of batch-1 latency.
SMALL_EXPERT_WIDTH = 128
SMALL_EMBEDDING_DIM = 64


def default_width(embedding_dim: int) -> int:
    """The learned router's default width for a deep expert's embedding of ``embedding_dim``:
    :data:`SMALL_EXPERT_WIDTH` up to :data:`SMALL_EMBEDDING_DIM`, else :data:`PAPER_WIDTH`."""
    return SMALL_EXPERT_WIDTH if int(embedding_dim) <= SMALL_EMBEDDING_DIM else PAPER_WIDTH


OBJECTIVES = ("bradley_terry", "regression")
PAIR_WEIGHTINGS = ("uniform", "regret")


def bradley_terry_loss(scores: torch.Tensor, ade: torch.Tensor, pair_weighting: str = "uniform") -> torch.Tensor:
    """``−log σ(s_chosen − s_rejected)`` over all candidate pairs, averaged uniformly or with
    weights ``|ade_chosen − ade_rejected|`` (``pair_weighting="regret"``). ``scores``, ``ade``:
    ``[B, E]`` (metres)."""
    b, chosen, rejected = preference_pairs(ade)
    if b.numel() == 0:
        return scores.sum() * 0.0
    margin = scores[b, chosen] - scores[b, rejected]
    per_pair = F.softplus(-margin)  # = −log σ(margin), numerically stable
    if pair_weighting == "uniform":
        return per_pair.mean()
    if pair_weighting == "regret":
        w = (ade[b, chosen] - ade[b, rejected]).abs().detach()
        return (w * per_pair).sum() / w.sum().clamp(min=1e-6)
    raise ValueError(f"pair_weighting must be one of {PAIR_WEIGHTINGS}, not {pair_weighting!r}")


def regression_loss(scores: torch.Tensor, ade: torch.Tensor) -> torch.Tensor:
    """Mean squared error of ``scores`` ``[B, E]`` against ``−log(1 + ade)``."""
    return F.mse_loss(scores, -torch.log1p(ade.clamp(min=0.0)))


class LearnedRouter(Router):
    """Scores each candidate given the scene embedding.

    Args:
        embedding_dim: D of the deep expert's ``SceneFeatures.center``.
        compare_candidates: add each candidate's encoding relative to the others (see above).
        future_len: F of the candidates.
        num_modes: K of the candidates (max over experts).
        num_experts: E, for the slot embedding.
        width: width of the dense layers; None (default): :func:`default_width` — the paper's
            256, or 128 for a small expert (embedding of at most 64 dimensions).
        num_traj_points: points kept per mode trajectory (evenly spaced, the last included).
        use_expert_embedding: add a learned embedding of the candidate slot.
        objective: ``"bradley_terry"`` or ``"regression"`` (module docstring).
        pair_weighting: ``"uniform"`` (the paper) or ``"regret"`` (Bradley–Terry only).
    """

    name = "learned"
    trainable = True

    def __init__(self, *, embedding_dim: int, future_len: int, num_modes: int = 6, num_experts: int = 2,
                 width: Optional[int] = None, num_traj_points: int = 16, use_expert_embedding: bool = True,
                 compare_candidates: bool = False, objective: str = "bradley_terry",
                 pair_weighting: str = "uniform") -> None:
        super().__init__()
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, not {objective!r}")
        if pair_weighting not in PAIR_WEIGHTINGS:
            raise ValueError(f"pair_weighting must be one of {PAIR_WEIGHTINGS}, not {pair_weighting!r}")
        width = default_width(embedding_dim) if width is None else int(width)
        self.config = dict(embedding_dim=int(embedding_dim), future_len=int(future_len), num_modes=int(num_modes),
                           num_experts=int(num_experts), width=int(width), num_traj_points=int(num_traj_points),
                           use_expert_embedding=bool(use_expert_embedding),
                           compare_candidates=bool(compare_candidates), objective=objective,
                           pair_weighting=pair_weighting)
        n_pts = min(int(num_traj_points), int(future_len))
        idx = torch.linspace(0, future_len - 1, n_pts).round().long()
        self.register_buffer("point_index", idx, persistent=False)
        self.scene_proj = _mlp(embedding_dim, width, width)
        self.mode_enc = _mlp(n_pts * 2 + 1, width, width)
        self.expert_embed = nn.Embedding(num_experts, width) if use_expert_embedding else None
        #: With slot embeddings the router scores at most ``num_experts`` candidates.
        self.max_experts = int(num_experts) if use_expert_embedding else None
        self.head = nn.Sequential(
            nn.Linear((4 if compare_candidates else 3) * width + (width if use_expert_embedding else 0), width),
            nn.ReLU(),
            nn.Linear(width, width), nn.ReLU(),
            nn.Linear(width, width), nn.ReLU(),
            nn.Linear(width, 1),
        )

    def score_from_embedding(self, center: torch.Tensor, trajectories: torch.Tensor,
                             probabilities: torch.Tensor) -> torch.Tensor:
        """Scores ``[B, E]`` from ``center`` ``[B, D]``, ``trajectories`` ``[B, E, K, F, 2]``,
        ``probabilities`` ``[B, E, K]``."""
        B, E, K = probabilities.shape
        if self.expert_embed is not None and E > self.expert_embed.num_embeddings:
            raise ValueError(f"router built for {self.expert_embed.num_embeddings} experts got {E}")
        # decametres keep inputs O(1)
        pts = torch.index_select(trajectories, trajectories.dim() - 2, self.point_index) / 10.0
        mode_in = torch.cat([pts.flatten(-2), probabilities[..., None]], dim=-1)  # [B, E, K, 2n+1]
        # the MLPs run on 2-D views (rows are independent): one addmm per Linear, no reshapes
        modes = _run(self.mode_enc, mode_in.view(B * E * K, mode_in.shape[-1]))
        modes = modes.view(B, E, K, modes.shape[-1])  # [B, E, K, W]
        # max(dim=2), not amax: their values agree, but amax's backward splits the gradient
        # among tied modes (a rule expert's padded copies), which changes training's numbers
        pooled_max = modes.max(dim=2).values
        pooled_avg = (modes * probabilities[..., None]).sum(dim=2)
        scene = _run(self.scene_proj, center.detach())[:, None].expand(B, E, -1)
        parts = [scene, pooled_max, pooled_avg]
        if self.config["compare_candidates"]:
            others = (pooled_avg.sum(dim=1, keepdim=True) - pooled_avg) / max(E - 1, 1)
            parts.append(pooled_avg - others)
        if self.expert_embed is not None:
            parts.append(self.expert_embed.weight[:E][None].expand(B, E, -1))
        joint = torch.cat(parts, dim=-1)
        return _run(self.head, joint.view(B * E, joint.shape[-1])).view(B, E)

    def score(self, features: Optional[SceneFeatures], batch: Batch, candidates: Candidates) -> torch.Tensor:
        if features is None:
            raise ValueError("the learned router needs the deep expert's SceneFeatures")
        return self.score_from_embedding(features.center, candidates.trajectories, candidates.probabilities)

    def loss(self, center: torch.Tensor, trajectories: torch.Tensor, probabilities: torch.Tensor,
             rank_error: torch.Tensor) -> torch.Tensor:
        """The configured objective on one (replayed) minibatch (module docstring)."""
        scores = self.score_from_embedding(center, trajectories, probabilities)
        if self.config["objective"] == "regression":
            return regression_loss(scores, rank_error)
        return bradley_terry_loss(scores, rank_error, self.config["pair_weighting"])


@hookimpl
def apekit_register_routers(registry) -> None:
    registry.register_router("learned", LearnedRouter,
                             description="learned concurrent router on the deep expert's encoder (APE)")
