"""Beyond argmax (the paper's future work): compose the K output modes from every candidate's
modes, weighting each expert by the router's softmax score.

Joint weight of mode k of expert e: ``softmax(scores / temperature)_e · p_{e,k}``; the K modes
with the largest joint weights are kept (ties: lower expert index, then lower mode index) and
their weights renormalised to sum to 1.
"""

from __future__ import annotations

import torch

from apekit.interfaces import Prediction
from apekit.routing.base import Candidates


def mix_candidates(candidates: Candidates, scores: torch.Tensor, k: int, *, temperature: float = 1.0) -> Prediction:
    """The mixed prediction: ``trajectories`` ``[B, k, F, 2]`` (metres), ``probabilities`` ``[B, k]``.

    Args:
        candidates: ``[B, E, K, F, 2]`` / ``[B, E, K]``.
        scores: ``[B, E]`` router scores (higher = more reliable).
        k: modes to output (≤ E·K).
        temperature: softmax temperature of the expert weights (> 0).
    """
    B, E, K = candidates.probabilities.shape
    if not 1 <= k <= E * K:
        raise ValueError(f"k must be in [1, {E * K}], got {k}")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    expert_w = torch.softmax(scores.float() / temperature, dim=1)  # [B, E]
    probs = candidates.probabilities / candidates.probabilities.sum(dim=2, keepdim=True).clamp(min=1e-12)
    joint = (expert_w[:, :, None] * probs).reshape(B, E * K)
    # a stable descending sort: equal joint weights keep the lower expert, then mode, index first
    top = torch.sort(joint, dim=1, descending=True, stable=True).indices[:, :k]  # [B, k]
    traj = candidates.trajectories.reshape(B, E * K, *candidates.trajectories.shape[3:])
    ar = torch.arange(B, device=top.device)[:, None]
    w = joint[ar, top]
    return Prediction(trajectories=traj[ar, top], probabilities=w / w.sum(dim=1, keepdim=True).clamp(min=1e-12),
                      expert="ape:mix")
