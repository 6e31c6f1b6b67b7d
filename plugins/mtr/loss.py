"""MTR's training loss.

For every decoder layer: the *positive* query is the one whose intention point is nearest the
ground-truth endpoint (last valid future step). Its Gaussian trajectory is scored by the
bivariate-Gaussian negative log-likelihood over the valid future steps (mean over steps), and
the layer's logits by cross-entropy towards the positive query. The layer losses are averaged
over layers. The dense future of all agents adds an L1 loss on x, y, vx, vy over valid steps.

    loss = mean_layers(loss_gmm_l + cls_weight · loss_cls_l) + dense_weight · loss_dense

Samples without any valid ground-truth step contribute zero (every mean is guarded).
"""

from __future__ import annotations

import math
from typing import Dict, Mapping, Sequence

import torch
import torch.nn.functional as F

from apekit.data.layout import FUTURE

__all__ = ["gmm_nll", "positive_queries", "last_valid_index", "mtr_loss"]

_LOG_2PI = math.log(2.0 * math.pi)


def gmm_nll(gmm: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Negative log-density of ``target`` [..., 2] under the bivariate Gaussians ``gmm``
    [..., 5] = (μx, μy, log σx, log σy, ρ) → [...] (nats; includes the log 2π constant)."""
    dx = (target[..., 0] - gmm[..., 0]) * torch.exp(-gmm[..., 2])
    dy = (target[..., 1] - gmm[..., 1]) * torch.exp(-gmm[..., 3])
    rho = gmm[..., 4]
    one_m_rho2 = 1.0 - rho * rho
    quad = (dx * dx + dy * dy - 2.0 * rho * dx * dy) / (2.0 * one_m_rho2)
    return _LOG_2PI + gmm[..., 2] + gmm[..., 3] + 0.5 * torch.log(one_m_rho2) + quad


def last_valid_index(mask: torch.Tensor) -> torch.Tensor:
    """``mask`` [B, F] bool → [B] index of the last True step (0 when there is none)."""
    steps = torch.arange(1, mask.shape[-1] + 1, device=mask.device)
    return (mask.long() * steps).argmax(dim=-1)


def positive_queries(gt: torch.Tensor, gt_mask: torch.Tensor, intention_points: torch.Tensor) -> torch.Tensor:
    """Index [B] of the intention point [Q, 2] nearest each ground-truth endpoint (``gt`` [B, F, ≥2]
    at its last valid step of ``gt_mask`` [B, F])."""
    B = gt.shape[0]
    end = gt[torch.arange(B, device=gt.device), last_valid_index(gt_mask), FUTURE.xy]  # [B, 2]
    d = torch.cdist(end[:, None, :], intention_points.to(end.dtype)[None].expand(B, -1, -1)).squeeze(1)
    return d.argmin(dim=-1)


def _masked_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    w = weights.to(values.dtype)
    return (values * w).sum() / w.sum().clamp(min=1.0)


def mtr_loss(
    layers: Sequence[Mapping[str, torch.Tensor]],
    dense_future: torch.Tensor,
    input_dict: Mapping[str, torch.Tensor],
    intention_points: torch.Tensor,
    *,
    cls_weight: float = 1.0,
    dense_weight: float = 1.0,
) -> Dict[str, torch.Tensor]:
    """The MTR loss.

    Args:
        layers: per decoder layer ``{"gmm": [B, Q, F, 5], "logits": [B, Q]}``.
        dense_future: [B, N, F, 4] predicted x, y, vx, vy of every agent.
        input_dict: the batch's ``input_dict`` (``center_gt_trajs`` [B, F, 4],
            ``center_gt_trajs_mask`` [B, F], ``obj_trajs_future_state`` [B, N, F, 4],
            ``obj_trajs_future_mask`` [B, N, F], ``obj_trajs_mask`` [B, N, T]).
        intention_points: [Q, 2].

    Returns:
        ``{"loss", "loss_gmm", "loss_cls", "loss_dense"}`` scalars (gmm/cls averaged over layers).
    """
    gt_mask = input_dict["center_gt_trajs_mask"].bool()
    # Invalid ground-truth steps may hold anything (even NaN): zero them before any arithmetic.
    gt = torch.where(gt_mask[..., None], input_dict["center_gt_trajs"].to(dense_future.dtype), 0.0)
    has_gt = gt_mask.any(dim=-1)  # [B]
    positive = positive_queries(gt, gt_mask, intention_points)
    B = gt.shape[0]
    rows = torch.arange(B, device=gt.device)

    gmm_terms, cls_terms = [], []
    for layer in layers:
        pos_gmm = layer["gmm"][rows, positive]  # [B, F, 5]
        nll = gmm_nll(pos_gmm, gt[..., FUTURE.xy])  # [B, F]
        per_sample = torch.where(gt_mask, nll, 0.0).sum(-1) / gt_mask.sum(-1).clamp(min=1)
        gmm_terms.append(_masked_mean(per_sample, has_gt))
        ce = F.cross_entropy(layer["logits"], positive, reduction="none")
        cls_terms.append(_masked_mean(ce, has_gt))
    loss_gmm = torch.stack(gmm_terms).mean()
    loss_cls = torch.stack(cls_terms).mean()

    fut_mask = input_dict["obj_trajs_future_mask"].bool() & input_dict["obj_trajs_mask"].bool().any(-1)[..., None]
    fut = torch.where(fut_mask[..., None], input_dict["obj_trajs_future_state"].to(dense_future.dtype), 0.0)
    l1 = torch.where(fut_mask, (dense_future - fut).abs().sum(-1), 0.0)  # [B, N, F]
    loss_dense = _masked_mean(l1, fut_mask)

    total = torch.stack([g + cls_weight * c for g, c in zip(gmm_terms, cls_terms)]).mean() + dense_weight * loss_dense
    return {"loss": total, "loss_gmm": loss_gmm, "loss_cls": loss_cls, "loss_dense": loss_dense}
