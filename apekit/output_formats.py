"""Model output formats and apekit's :class:`~apekit.interfaces.Prediction`, both ways.

UniTraj's convention (its models' ``forward`` returns ``(output, loss)``):

- ``output["predicted_trajectory"]`` ``[B, K, F, C]``, C >= 2: x, y in metres in the centre
  agent's frame, then model-specific columns (AutoBot: σx, σy, ρ; Wayformer: log σx, log σy, ρ;
  MTR: log σx, log σy, ρ, vx, vy);
- ``output["predicted_probability"]`` ``[B, K]`` mode probabilities (MTR's training mode gives
  logits).

:func:`unitraj_to_prediction` reads it; :func:`prediction_to_unitraj` writes a Prediction (e.g.
the routed one of ``apekit.wrap``) back in it. Details: ``docs/routing.md`` (``apekit.wrap``).
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Tuple, Union

import torch

from apekit.interfaces import Prediction

TRAJECTORY_KEY = "predicted_trajectory"
PROBABILITY_KEY = "predicted_probability"
#: What :func:`prediction_to_unitraj` writes in the columns after x, y (C > 2) of rows that come
#: from ``prediction`` (not from ``like``): 0.0, i.e. σ = 1 m and ρ = 0 for log-σ models (MTR,
#: Wayformer), and zero velocity for MTR's vx, vy. AutoBot's σ columns are σ itself: pass
#: ``extra_fill=(1.0, 1.0, 0.0)`` there.
DEFAULT_EXTRA_FILL = 0.0

ExtraFill = Union[float, Sequence[float]]


def unitraj_dict(output: Any) -> Optional[dict]:
    """The UniTraj prediction dict in ``output`` (the dict itself, or the first element of
    UniTraj's ``(output, loss)`` tuple); None when ``output`` is not in UniTraj's convention."""
    if isinstance(output, (tuple, list)) and output:
        output = output[0]
    if isinstance(output, dict) and TRAJECTORY_KEY in output and PROBABILITY_KEY in output:
        return output
    return None


def unitraj_to_prediction(output: Any, name: str = "model") -> Prediction:
    """Convert a model output to a Prediction (apekit, UniTraj dict, or UniTraj tuple).

    Probabilities that are not rows summing to 1 (MTR's training-mode logits) are softmaxed;
    the first 5 columns of a ``[B, K, F, >=5]`` trajectory become ``Prediction.gmm``.
    """
    if isinstance(output, Prediction):
        return output
    if isinstance(output, (tuple, list)) and output and isinstance(output[0], Prediction):
        return output[0]
    d = unitraj_dict(output)
    if d is None:
        raise TypeError(
            f"cannot read the model's output ({type(output).__name__}): return an apekit Prediction or a dict "
            "with 'predicted_probability' [B,K] and 'predicted_trajectory' [B,K,F,>=2], or pass output_fn"
        )
    traj = d[TRAJECTORY_KEY]
    probs = d[PROBABILITY_KEY].float()
    if traj.dim() != 4 or traj.shape[-1] < 2 or probs.shape != traj.shape[:2]:
        raise ValueError(f"UniTraj output shapes: predicted_trajectory {tuple(traj.shape)} "
                         f"(want [B,K,F,>=2]), predicted_probability {tuple(probs.shape)} (want [B,K])")
    sums = probs.sum(dim=1)
    if (probs < 0).any() or not torch.allclose(sums, torch.ones_like(sums), atol=1e-3):
        probs = probs.softmax(dim=1)  # MTR's training mode returns raw logits
    gmm = traj[..., :5] if traj.shape[-1] >= 5 else None
    return Prediction(trajectories=traj[..., :2].float(), probabilities=probs, expert=name, gmm=gmm)


def fit_modes(trajectories: torch.Tensor, probabilities: torch.Tensor, k: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """``[B, M, F, 2]``, ``[B, M]`` modes brought to exactly ``k``.

    M < k: the last mode is repeated with probability 0 (as :func:`~apekit.routing.base.stack_candidates`
    pads). M > k: the ``k`` most probable modes are kept, in their original order, and their
    probabilities renormalised to sum to 1.
    """
    m = trajectories.shape[1]
    if m == k:
        return trajectories, probabilities
    if m < k:
        extra = k - m
        traj = torch.cat([trajectories, trajectories[:, -1:].expand(-1, extra, -1, -1)], dim=1)
        return traj, torch.cat([probabilities, probabilities.new_zeros(probabilities.shape[0], extra)], dim=1)
    idx = probabilities.topk(k, dim=1).indices.sort(dim=1).values  # [B, k]
    traj = trajectories.gather(1, idx[:, :, None, None].expand(-1, -1, *trajectories.shape[2:]))
    probs = probabilities.gather(1, idx)
    return traj, probs / probs.sum(dim=1, keepdim=True).clamp(min=1e-12)


def _fill_values(extra_fill: ExtraFill, columns: int, like: torch.Tensor) -> torch.Tensor:
    """``[columns]`` values for the columns after x, y."""
    values = torch.as_tensor(extra_fill, dtype=like.dtype, device=like.device).reshape(-1)
    if values.numel() == 1:
        return values.expand(columns)
    if values.numel() != columns:
        raise ValueError(f"extra_fill has {values.numel()} values for the {columns} columns after x, y")
    return values


def prediction_to_unitraj(prediction: Prediction, like: Any = None, *, keep: Optional[torch.Tensor] = None,
                          extra_fill: ExtraFill = DEFAULT_EXTRA_FILL) -> dict:
    """``prediction`` in UniTraj's convention, shaped like the model output ``like``.

    Args:
        prediction: ``[B, M, F, 2]`` trajectories (metres), ``[B, M]`` probabilities.
        like: a UniTraj output (dict or ``(dict, loss)``) with ``predicted_trajectory``
            ``[B, K, F, C]``; None gives K = M and C = 2.
        keep: ``[B]`` bool, rows that are ``like``'s own forecast (``apekit.wrap``: the samples
            routed to the model). There the trajectory row is ``like``'s, all C columns, and the
            probabilities are ``prediction``'s first K (``like``'s modes, normalised).
        extra_fill: the value (or C − 2 values) of columns 3..C in the other rows
            (:data:`DEFAULT_EXTRA_FILL`).

    Returns:
        ``{"predicted_trajectory": [B, K, F, C], "predicted_probability": [B, K], ...}``: ``like``'s
        other keys are copied unchanged (they describe the model's own forward, not the routed
        forecast); the two tensors written are detached. Modes: :func:`fit_modes`.
    """
    ref = unitraj_dict(like) if like is not None else None
    if like is not None and ref is None:
        raise TypeError(f"`like` is not a UniTraj output ({type(like).__name__})")
    traj_ref = None if ref is None else ref[TRAJECTORY_KEY].detach()
    B, M, F = prediction.trajectories.shape[:3]
    K, C = (M, 2) if traj_ref is None else (traj_ref.shape[1], traj_ref.shape[3])
    if traj_ref is not None and (traj_ref.shape[0], traj_ref.shape[2]) != (B, F):
        raise ValueError(f"`like` has B, F = {traj_ref.shape[0]}, {traj_ref.shape[2]}; the prediction {B}, {F}")
    traj, probs = fit_modes(prediction.trajectories.detach(), prediction.probabilities.detach(), K)
    dtype = traj.dtype if traj_ref is None else traj_ref.dtype
    out = traj.new_empty(B, K, F, C, dtype=dtype)
    out[..., :2] = traj.to(dtype)
    if C > 2:
        out[..., 2:] = _fill_values(extra_fill, C - 2, out)
    if keep is not None and traj_ref is not None:
        keep = keep.to(out.device, torch.bool)
        out[keep] = traj_ref[keep].to(out.device)
        if M > K:  # fit_modes trimmed by probability: take like's K modes back, in order
            probs = probs.clone()
            probs[keep] = prediction.probabilities.detach()[keep, :K].to(probs.dtype)
    result = {} if ref is None else {k: v for k, v in ref.items()}
    result[TRAJECTORY_KEY], result[PROBABILITY_KEY] = out, probs
    return result
