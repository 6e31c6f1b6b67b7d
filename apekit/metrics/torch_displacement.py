"""Per-mode ADE / FDE and their minima in torch: the twin of :mod:`apekit.metrics.displacement`.

Same function names, same definitions (stated there once; a sample with no valid step gets NaN),
tested against the numpy functions. Differences: tensors stay on their device and dtype, no
gradient is needed (use under ``torch.no_grad()`` for ranking), and only shapes are checked:
values are not (no host synchronisation in the training loop). Leading batch dimensions may be
several (``[..., K, F, 2]`` with ``gt`` ``[..., F, 2]``), e.g. ``[B, E, K, F, 2]`` candidates
against a ``[B, 1, F, 2]`` ground truth.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch

from apekit.errors import InvalidValueError


def mode_errors(
    pred: torch.Tensor, gt: torch.Tensor, valid: Optional[torch.Tensor] = None
) -> Tuple[torch.Tensor, torch.Tensor]:
    """``([..., K, F] L2 errors, [..., F] bool validity)``; extra columns beyond x, y ignored.

    Args:
        pred: ``[..., K, F, >=2]`` metres; gt: ``[..., F, >=2]``; valid: ``[..., F]`` bool or 0/1
            (None: all valid). Leading dimensions of ``gt`` / ``valid`` broadcast against
            ``pred``'s.
    """
    if pred.dim() < 3 or pred.shape[-1] < 2:
        raise InvalidValueError(f"predictions must have shape [..., K, F, 2], got {list(pred.shape)}",
                                field="predictions")
    F = pred.shape[-2]
    if gt.dim() != pred.dim() - 1 or gt.shape[-2] != F or gt.shape[-1] < 2:
        raise InvalidValueError(f"ground_truth must have shape [..., F={F}, 2] to match predictions "
                                f"{list(pred.shape)}, got {list(gt.shape)}", field="ground_truth")
    if valid is None:
        valid = torch.ones(gt.shape[:-1], dtype=torch.bool, device=gt.device)
    elif tuple(valid.shape) != tuple(gt.shape[:-1]):
        raise InvalidValueError(f"gt_valid must have shape {list(gt.shape[:-1])}, got {list(valid.shape)}",
                                field="gt_valid")
    diff = pred[..., :2] - gt[..., None, :, :2]
    return torch.linalg.vector_norm(diff, dim=-1), valid.bool()


def ade_per_mode(pred: torch.Tensor, gt: torch.Tensor, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``[..., K]`` ADE of every mode over the valid steps (NaN for a sample with none)."""
    dist, v = mode_errors(pred, gt, valid)
    vm = v[..., None, :]
    total = torch.where(vm, dist, torch.zeros((), dtype=dist.dtype, device=dist.device)).sum(-1)
    count = vm.sum(-1).to(dist.dtype)  # [..., 1]
    return torch.where(count > 0, total / count.clamp(min=1), torch.full_like(total, float("nan")))


def fde_per_mode(pred: torch.Tensor, gt: torch.Tensor, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``[..., K]`` error of every mode at the last valid step (NaN for a sample with none)."""
    dist, v = mode_errors(pred, gt, valid)
    steps = torch.arange(v.shape[-1], device=v.device)
    last = torch.where(v, steps, torch.full_like(steps, -1)).amax(dim=-1, keepdim=True)  # [..., 1]
    index = last.clamp(min=0)[..., None, :].expand(*dist.shape[:-1], 1)
    at = dist.gather(-1, index)[..., 0]  # [..., K]
    return torch.where(last >= 0, at, torch.full_like(at, float("nan")))


def min_ade(pred: torch.Tensor, gt: torch.Tensor, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``[...]`` smallest ADE over the modes (metres; NaN for a sample with no valid step)."""
    return ade_per_mode(pred, gt, valid).amin(dim=-1)


def min_fde(pred: torch.Tensor, gt: torch.Tensor, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``[...]`` smallest FDE (last valid step) over the modes (NaN for a sample with none)."""
    return fde_per_mode(pred, gt, valid).amin(dim=-1)
