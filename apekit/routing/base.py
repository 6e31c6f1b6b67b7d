"""The router interface and the candidate container every router consumes.

A router scores E candidate predictions per sample (``score -> [B, E]``, higher = more
reliable) and ``select`` takes the argmax: the chosen expert's full K-mode prediction. Works
for any E ≥ 2.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import torch
from torch import nn

from apekit.interfaces import Prediction, SceneFeatures
from apekit.typing import Batch


@dataclass
class Candidates:
    """E experts' predictions stacked.

    Attributes:
        trajectories: ``[B, E, K, F, 2]`` metres, centre-agent frame (modes padded to the
            largest K by repeating the last mode with probability 0).
        probabilities: ``[B, E, K]``.
        names: E expert names, in candidate order.
    """

    trajectories: torch.Tensor
    probabilities: torch.Tensor
    names: Tuple[str, ...]

    @property
    def num_experts(self) -> int:
        return int(self.trajectories.shape[1])

    def take(self, choice: torch.Tensor) -> Prediction:
        """The chosen candidate per sample (``choice`` ``[B]`` int64) as one Prediction."""
        B = self.trajectories.shape[0]
        ar = torch.arange(B, device=choice.device)
        return Prediction(
            trajectories=self.trajectories[ar, choice],
            probabilities=self.probabilities[ar, choice],
            expert="routed",
            extras={"choice": choice},
        )

    def detach(self) -> "Candidates":
        return Candidates(self.trajectories.detach(), self.probabilities.detach(), self.names)

    def index_select(self, idx: torch.Tensor) -> "Candidates":
        return Candidates(self.trajectories[idx], self.probabilities[idx], self.names)


def stack_candidates(predictions: Sequence[Prediction], num_modes: Optional[int] = None) -> Candidates:
    """Stack E predictions (same B, F and device) into :class:`Candidates`, padding modes to a
    common K by repeating an expert's last mode with probability 0; the dtype is the widest of
    the experts' (at least float32). Written into one preallocated ``[B, E, K, F, 2]`` tensor
    (and ``[B, E, K]``): no padded copies or stacks, which at batch 1 are a visible share of
    routing's cost."""
    if len(predictions) < 2:
        raise ValueError("routing needs at least 2 candidate predictions")
    F = {p.future_len for p in predictions}
    if len(F) != 1:
        raise ValueError(f"candidates disagree on the horizon: {[(p.expert, p.future_len) for p in predictions]}")
    k = num_modes or max(p.num_modes for p in predictions)
    first = predictions[0].trajectories
    B, tail, device = first.shape[0], tuple(first.shape[2:]), first.device
    dtype = torch.float32  # at least float32; float64 when any expert predicts in float64
    for p in predictions:
        dtype = torch.promote_types(dtype, p.trajectories.dtype)
        t = p.trajectories
        if t.shape[0] != B or tuple(t.shape[2:]) != tail or t.device != device:
            raise ValueError(f"{p.expert}: trajectories {tuple(t.shape)} on {t.device}, the first candidate's "
                             f"are {tuple(first.shape)} on {device}: candidates must share B, F and the device")
        if p.num_modes > k:
            raise ValueError(f"{p.expert}: {p.num_modes} modes, more than the padding target {k}")
    trajectories = torch.empty((B, len(predictions), k) + tail, dtype=dtype, device=device)
    probabilities = torch.zeros((B, len(predictions), k), dtype=dtype, device=device)
    for e, p in enumerate(predictions):
        n = p.num_modes
        trajectories[:, e, :n] = p.trajectories
        if n < k:
            trajectories[:, e, n:] = p.trajectories[:, -1:]
        probabilities[:, e, :n] = p.probabilities
    return Candidates(trajectories, probabilities, tuple(p.expert for p in predictions))


@dataclass
class RoutingDecision:
    """What a router decided for a batch.

    Attributes:
        choice: ``[B]`` int64 index of the chosen candidate.
        scores: ``[B, E]`` the router's scores.
        prediction: the routed prediction (the chosen candidate's K modes).
        outside_support: ``[B]`` bool, the samples a support-aware router found outside its
            calibrated support (None for other routers).
    """

    choice: torch.Tensor
    scores: torch.Tensor
    prediction: Prediction
    outside_support: Optional[torch.Tensor] = None


class Router(nn.Module, abc.ABC):
    """Scores candidates; the argmax is routed.

    Class attributes:
        name: the registry name.
        trainable: True if the router learns (the concurrent training loop updates it).
        needs_ground_truth: True for analysis routers (the oracle) that read the batch's future.
    """

    name: str = ""
    trainable: bool = False
    needs_ground_truth: bool = False

    @abc.abstractmethod
    def score(self, features: Optional[SceneFeatures], batch: Batch, candidates: Candidates) -> torch.Tensor:
        """``[B, E]`` scores, higher = more reliable."""

    def select(self, features: Optional[SceneFeatures], batch: Batch, candidates: Candidates) -> RoutingDecision:
        """Route: the candidate with the highest score (first one on exact ties)."""
        return self.decide(self.score(features, batch, candidates), candidates)

    def decide(self, scores: torch.Tensor, candidates: Candidates,
               outside_support: Optional[torch.Tensor] = None) -> RoutingDecision:
        """The decision of ``scores`` ``[B, E]`` on ``candidates``: the highest-scoring
        candidate per sample (first one on exact ties)."""
        if scores.shape != candidates.probabilities.shape[:2]:
            raise ValueError(f"router {self.name!r} returned scores {tuple(scores.shape)}, expected [B, E]")
        choice = scores.argmax(dim=1)
        pred = candidates.take(choice)
        pred.expert = f"ape:{self.name}"
        return RoutingDecision(choice=choice, scores=scores, prediction=pred, outside_support=outside_support)

    def loss(self, center: torch.Tensor, trajectories: torch.Tensor, probabilities: torch.Tensor,
             rank_error: torch.Tensor) -> torch.Tensor:
        """Training loss of one minibatch of footprints (trainable routers implement it).

        Args:
            center: ``[B, D]`` scene embeddings (detached).
            trajectories: ``[B, E, K, F, 2]`` candidates (metres); probabilities ``[B, E, K]``.
            rank_error: ``[B, E]`` each candidate's ranking error against the ground truth (metres;
                minADE_K under the default ``TrainingConfig.rank_metric``).
        """
        raise NotImplementedError(f"router {self.name!r} is not trainable and has no loss")

    def get_config(self) -> dict:
        return dict(getattr(self, "config", {}))
