"""Ranking candidates against the ground truth (torch, batched, no gradient needed).

A candidate's quality is its minADE_K (or minFDE_K): the smallest over its K modes, computed by
:mod:`apekit.metrics.torch_displacement` (definitions there: errors over the valid ground-truth
steps, FDE at the last valid step, **NaN for a sample with no valid step**). Candidates are
ranked by :mod:`apekit.metrics.ties`: strictly lower wins, exact ties go to the *later*
candidate, where apekit puts rule experts (``../shared/specs/ape-method.md``), NaN is worst.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch

from apekit.data.layout import ground_truth  # noqa: F401 - re-exported: routing's ground-truth accessor
from apekit.metrics import torch_displacement as tdisp
from apekit.metrics.ties import beats, best_index
from apekit.routing.base import Candidates


def candidate_min_ade(candidates: Candidates, gt_xy: torch.Tensor, gt_valid: torch.Tensor) -> torch.Tensor:
    """``[B, E]`` minADE_K (metres) of each candidate; NaN for a sample with no valid step.

    Args:
        candidates: ``trajectories`` ``[B, E, K, F, 2]``.
        gt_xy: ``[B, F, 2]`` ground-truth future, same frame (centre-agent).
        gt_valid: ``[B, F]`` bool (or 0/1).
    """
    return tdisp.min_ade(candidates.trajectories, gt_xy[:, None], gt_valid[:, None])


def candidate_min_fde(candidates: Candidates, gt_xy: torch.Tensor, gt_valid: torch.Tensor) -> torch.Tensor:
    """``[B, E]`` minFDE_K (metres) at each sample's last valid step; NaN where there is none.

    Same arguments as :func:`candidate_min_ade`.
    """
    return tdisp.min_fde(candidates.trajectories, gt_xy[:, None], gt_valid[:, None])


#: ``TrainingConfig.rank_metric`` values: the error candidates are ranked by when the router is
#: trained (and its snapshots selected). ``"min_ade"`` is the paper's; ``"min_ade+min_fde"`` is
#: the mean of minADE_K and minFDE_K, each minimised over the modes on its own (the paper ranks
#: "by minADE / minFDE"; this reads the endpoint as well as the path).
RANK_METRICS = ("min_ade", "min_ade+min_fde")


def candidate_rank_error(candidates: Candidates, gt_xy: torch.Tensor, gt_valid: torch.Tensor,
                         metric: str = "min_ade") -> torch.Tensor:
    """``[B, E]`` the ranking error (metres) of each candidate under ``metric``
    (:data:`RANK_METRICS`); NaN for a sample with no valid step. Same arguments as
    :func:`candidate_min_ade`."""
    if metric == "min_ade":
        return candidate_min_ade(candidates, gt_xy, gt_valid)
    if metric == "min_ade+min_fde":
        return 0.5 * (candidate_min_ade(candidates, gt_xy, gt_valid) + candidate_min_fde(candidates, gt_xy, gt_valid))
    raise ValueError(f"rank metric must be one of {RANK_METRICS}, not {metric!r}")


def oracle_choice(ade: torch.Tensor) -> torch.Tensor:
    """``[B]`` index of the best candidate by ``ade`` ``[B, E]`` (:func:`~apekit.metrics.ties.best_index`:
    ties go to the later candidate; a sample whose values are all NaN gets the last one)."""
    return best_index(ade)


def preference_pairs(
    ade: torch.Tensor, valid_sample: Optional[torch.Tensor] = None
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All candidate pairs per sample: ``(sample [P], chosen [P], rejected [P])``.

    For every pair i < j, i is chosen iff it :func:`~apekit.metrics.ties.beats` j (strictly
    lower ``ade``), else j (the later candidate, e.g. the rule expert, wins exact ties): the
    comparison behind :func:`oracle_choice`. Pairs with a NaN value carry no preference and are
    left out, as are samples where ``valid_sample`` ``[B]`` is False.
    """
    B, E = ade.shape
    ii, jj = torch.triu_indices(E, E, offset=1, device=ade.device)
    a_i, a_j = ade[:, ii], ade[:, jj]  # [B, npairs]
    i_wins = beats(a_i, a_j)
    chosen = torch.where(i_wins, ii, jj)
    rejected = torch.where(i_wins, jj, ii)
    samples = torch.arange(B, device=ade.device)[:, None].expand_as(chosen)
    keep = ~(torch.isnan(a_i) | torch.isnan(a_j))
    if valid_sample is not None:
        keep &= valid_sample.to(torch.bool)[:, None]
    return samples[keep], chosen[keep], rejected[keep]
