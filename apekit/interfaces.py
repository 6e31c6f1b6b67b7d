"""The expert interfaces every predictor implements, built-in and third-party alike.

A batch is UniTraj's collated dict ``{"batch_size": B, "input_dict": {...}}`` of torch tensors
(see :mod:`apekit.data.batch` for every key, dtype and shape). All trajectories are in the
centre agent's frame (the agent at the origin facing +x at the current step), in metres.

- :class:`Prediction`: what every expert returns.
- :class:`Expert`: anything with ``predict(batch) -> Prediction``.
- :class:`RuleExpert`: closed-form experts; nothing to train.
- :class:`DeepExpert`: an ``nn.Module`` that exposes its scene encoder (``encode``) separately
  from its decoder (``decode``) so a router head can sit on the shared encoder.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional

import torch
from torch import nn

from apekit.modes import evaluation_mode
from apekit.typing import Batch


@dataclass
class Prediction:
    """A K-mode prediction for each of B centre agents.

    Attributes:
        trajectories: ``[B, K, F, 2]`` float32 x, y in metres, centre-agent frame, F future steps.
        probabilities: ``[B, K]`` float32 mode probabilities, each row summing to 1.
        expert: name of the expert that produced it.
        gmm: optional ``[B, K, F, 5]`` Gaussian-mixture parameters
            (μx, μy, log σx, log σy, ρ), the first two equal to ``trajectories``.
        logits: optional ``[B, K]`` unnormalised mode scores (what a loss consumes).
        extras: expert-specific tensors (dense futures, per-layer outputs, ...).
    """

    trajectories: torch.Tensor
    probabilities: torch.Tensor
    expert: str = ""
    gmm: Optional[torch.Tensor] = None
    logits: Optional[torch.Tensor] = None
    extras: Dict[str, Any] = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return int(self.trajectories.shape[0])

    @property
    def num_modes(self) -> int:
        return int(self.trajectories.shape[1])

    @property
    def future_len(self) -> int:
        return int(self.trajectories.shape[2])

    def detach(self) -> "Prediction":
        """A copy with every tensor detached from the autograd graph (extras dropped)."""
        return Prediction(
            trajectories=self.trajectories.detach(),
            probabilities=self.probabilities.detach(),
            expert=self.expert,
            gmm=None if self.gmm is None else self.gmm.detach(),
            logits=None if self.logits is None else self.logits.detach(),
        )


@dataclass
class SceneFeatures:
    """What a deep expert's scene encoder produces.

    Attributes:
        center: ``[B, D]`` embedding of each centre agent in its scene.
        tokens: optional ``[B, S, D]`` token features (agents, map polylines, latents).
        token_mask: optional ``[B, S]`` bool, True where a token is real.
        extras: encoder outputs the decoder needs (agent/map splits, positions, ...).
    """

    center: torch.Tensor
    tokens: Optional[torch.Tensor] = None
    token_mask: Optional[torch.Tensor] = None
    extras: Dict[str, Any] = field(default_factory=dict)

    def detach(self) -> "SceneFeatures":
        return SceneFeatures(
            center=self.center.detach(),
            tokens=None if self.tokens is None else self.tokens.detach(),
            token_mask=self.token_mask,
        )


class Expert(abc.ABC):
    """Anything that predicts: ``predict(batch) -> Prediction``.

    ``name`` is the registry name; ``num_modes`` K and ``future_len`` F describe the output.
    """

    name: str = ""

    @abc.abstractmethod
    def predict(self, batch: Batch) -> Prediction:
        """Predict for every centre agent in ``batch``."""


class RuleExpert(Expert):
    """A closed-form expert. Constructed with keyword configuration only; nothing to fit."""

    def __init__(self, *, future_len: int = 60, num_modes: int = 1, dt_s: float = 0.1) -> None:
        self.future_len = int(future_len)
        self.num_modes = int(num_modes)
        self.dt_s = float(dt_s)

    def get_config(self) -> Dict[str, Any]:
        return {"future_len": self.future_len, "num_modes": self.num_modes, "dt_s": self.dt_s}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_config().items())
        return f"{type(self).__name__}({args})"


class DeepExpert(nn.Module, Expert):
    """A trainable expert with a separable scene encoder.

    Subclasses implement :meth:`encode`, :meth:`decode` and :meth:`loss`, and store their
    configuration (a plain dict of JSON-able values) in ``self.config`` so a checkpoint can
    rebuild them (:func:`apekit.serialization.save_expert`).
    """

    config: Dict[str, Any]

    @abc.abstractmethod
    def encode(self, batch: Batch) -> SceneFeatures:
        """Scene encoder: batch → :class:`SceneFeatures` (``center`` is ``[B, D]``)."""

    @abc.abstractmethod
    def decode(self, features: SceneFeatures, batch: Batch) -> Prediction:
        """Decoder: features → K-mode :class:`Prediction`."""

    @abc.abstractmethod
    def loss(self, batch: Batch, prediction: Prediction) -> Dict[str, torch.Tensor]:
        """Training losses; must contain ``"loss"`` (the total, a scalar tensor)."""

    def fit_data_priors(self, batches) -> None:
        """Fit data-dependent constants on training batches (an iterable of collated batches,
        read once) before the first training step; apekit's training loop calls it.

        Default: nothing to fit. MTR overrides it to fit its intention points: k-means (fixed
        ``random_state``) on the centre agents' ground-truth endpoints in the centre frame, as
        MTR does (``apekit_plugins.mtr.MTRExpert.fit_data_priors``). An override must be
        deterministic for the same batches and keep what it fits in the state dict / config so
        a checkpoint restores it."""

    @property
    def embedding_dim(self) -> int:
        """D of ``SceneFeatures.center``."""
        return int(self.config["d_model"])

    def forward(self, batch: Batch) -> Prediction:  # noqa: D401 - nn.Module API
        return self.decode(self.encode(batch), batch)

    def predict(self, batch: Batch) -> Prediction:
        with evaluation_mode(self), torch.no_grad():
            return self.forward(batch)

    def get_config(self) -> Mapping[str, Any]:
        return dict(self.config)
