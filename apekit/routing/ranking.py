"""Ranking candidates against the ground truth (torch, differentiable-free, batched).

A candidate's quality is its minADE_K: the smallest, over its K modes, of the mean L2 error
over the valid ground-truth steps (UniTraj's training-log convention). Exact ties are broken
towards the *later* candidate, where apekit puts rule experts (APE orders candidates deep
first, rules after), as ``../shared/specs/ape-method.md`` settles.
"""

from __future__ import annotations

from typing import Tuple

import torch

from apekit.routing.base import Candidates
from apekit.typing import Batch


def candidate_min_ade(candidates: Candidates, gt_xy: torch.Tensor, gt_valid: torch.Tensor) -> torch.Tensor:
    """``[B, E]`` minADE_K (metres) of each candidate.

    Args:
        gt_xy: ``[B, F, 2]`` ground-truth future, centre-agent frame.
        gt_valid: ``[B, F]`` bool. A sample with no valid step gets 0 for every candidate.
    """
    err = (candidates.trajectories - gt_xy[:, None, None]).norm(dim=-1)  # [B, E, K, F]
    w = gt_valid[:, None, None].to(err.dtype)
    ade = (err * w).sum(-1) / w.sum(-1).clamp(min=1.0)  # [B, E, K]
    return ade.min(dim=-1).values


def ground_truth(batch: Batch) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(gt_xy [B, F, 2], gt_valid [B, F])`` from a UniTraj batch."""
    d = batch["input_dict"]
    return d["center_gt_trajs"][..., :2], d["center_gt_trajs_mask"].bool()


def oracle_choice(ade: torch.Tensor) -> torch.Tensor:
    """``[B]`` index of the best candidate; ties go to the later candidate."""
    E = ade.shape[1]
    flipped = torch.flip(ade, dims=[1]).argmin(dim=1)
    return E - 1 - flipped


def preference_pairs(ade: torch.Tensor, valid_sample: torch.Tensor | None = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All ordered pairs per sample: ``(sample [P], chosen [P], rejected [P])``.

    For every unordered pair (i < j) the lower minADE is chosen; on exact ties the later
    candidate j (the rule expert) is chosen.
    """
    B, E = ade.shape
    ii, jj = torch.triu_indices(E, E, offset=1, device=ade.device)
    a_i, a_j = ade[:, ii], ade[:, jj]  # [B, npairs]
    i_better = a_i < a_j
    chosen = torch.where(i_better, ii, jj)
    rejected = torch.where(i_better, jj, ii)
    samples = torch.arange(B, device=ade.device)[:, None].expand_as(chosen)
    keep = torch.ones_like(chosen, dtype=torch.bool)
    if valid_sample is not None:
        keep &= valid_sample[:, None]
    return samples[keep], chosen[keep], rejected[keep]
