"""The Adaptive Prediction Ensemble: experts + router (:class:`APE`).

The *primary* deep expert (the first deep one) provides the shared scene encoder the router
reads; its candidates come first, then the other deep experts', then the rule experts' (so ties
broken "towards the later candidate" favour rule experts). ``APE.forward(batch)`` runs the
encoder once, decodes, predicts with every other expert and routes. Training is
:class:`apekit.routing.concurrent.ConcurrentTrainer` (Algorithm 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import torch
from torch import nn

from apekit.data.map_points import gathered_batch
from apekit.interfaces import DeepExpert, Expert, Prediction, SceneFeatures
from apekit.modes import evaluation_mode
from apekit.routing.base import Candidates, Router, stack_candidates
from apekit.routing.output_mode import compose_output
from apekit.typing import Batch


@dataclass
class APEOutput:
    """What :meth:`APE.forward` returns.

    Attributes:
        prediction: the routed prediction (``[B, K, F, 2]``).
        choice: ``[B]`` index of the chosen candidate (into ``candidates.names``).
        scores: ``[B, E]`` router scores.
        candidates: every expert's prediction, stacked.
        features: the primary deep expert's scene features (None without a deep expert).
        deep_prediction: the primary deep expert's own prediction (with gradients in training).
        outside_support: ``[B]`` bool, the samples a support-aware router found outside its
            calibrated support (None for other routers).
    """

    prediction: Prediction
    choice: torch.Tensor
    scores: torch.Tensor
    candidates: Candidates
    features: Optional[SceneFeatures]
    deep_prediction: Optional[Prediction]
    outside_support: Optional[torch.Tensor] = None

    def mixed(self, k: Optional[int] = None, *, fallback: Optional[torch.Tensor] = None,
              temperature: float = 1.0) -> Prediction:
        """Beyond argmax: the K output modes composed from every candidate's modes under these
        router scores, the rule expert's own prediction where ``fallback`` ``[B]`` (bool) is
        true (:func:`apekit.routing.output_mode.compose_output`) — what ``apekit bench``'s
        ``APE (<deep>, mix[, <entry>])`` rows score. The default APE (``mix+cons@set-only``) is
        this with ``fallback`` from a :class:`~apekit.routing.set_fallback.SupportShareMonitor`
        (``docs/routing.md``). ``k``: modes to output (None: the candidates' K). Returns
        ``trajectories`` ``[B, k, F, 2]`` (metres), ``probabilities`` ``[B, k]``."""
        return compose_output(self.candidates, self.scores, k, fallback=fallback, temperature=temperature)

    def share_routed(self) -> Dict[str, float]:
        """Share of samples routed to each expert."""
        counts = torch.bincount(self.choice, minlength=self.candidates.num_experts).float()
        return {n: float(c) / max(len(self.choice), 1) for n, c in zip(self.candidates.names, counts)}


class APE(nn.Module):
    """Experts + router.

    Args:
        experts: E ≥ 2 experts (deep ones are ``nn.Module`` and trained; rule ones are not).
        router: the routing function.
    """

    def __init__(self, experts: Sequence[Expert], router: Router) -> None:
        super().__init__()
        if len(experts) < 2:
            raise ValueError("APE needs at least 2 experts")
        deep = [e for e in experts if isinstance(e, DeepExpert)]
        rules = [e for e in experts if not isinstance(e, DeepExpert)]
        self.deep_experts = nn.ModuleList(deep)
        self.rule_experts: List[Expert] = rules
        self.router = router
        names = [e.name for e in deep] + [e.name for e in rules]
        if len(set(names)) != len(names):
            raise ValueError(f"expert names must be unique within an APE: {names}")
        self.expert_names = tuple(names)

    @property
    def primary(self) -> Optional[DeepExpert]:
        return self.deep_experts[0] if len(self.deep_experts) else None

    def propose_all(self, batch: Batch) -> tuple:
        """``(features, deep_predictions, candidates)``: the primary expert's scene features,
        every deep expert's prediction (with its autograd graph) and the stacked candidates."""
        batch = gathered_batch(batch)  # a point_index map: gathered once for every expert
        deep_preds: List[Prediction] = []
        features = None
        for i, expert in enumerate(self.deep_experts):
            feats = expert.encode(batch)
            deep_preds.append(expert.decode(feats, batch))
            if i == 0:
                features = feats
        preds = [p.detach() for p in deep_preds] + [rule.predict(batch) for rule in self.rule_experts]
        # Candidates never carry gradients: the router only ranks them.
        return features, deep_preds, stack_candidates(preds)

    def propose(self, batch: Batch) -> tuple:
        """``(features, primary deep prediction, candidates)``."""
        features, deep_preds, cands = self.propose_all(batch)
        return features, (deep_preds[0] if deep_preds else None), cands

    def forward(self, batch: Batch) -> APEOutput:
        batch = gathered_batch(batch)  # once, for the experts and the router
        features, deep_pred, cands = self.propose(batch)
        decision = self.router.select(features, batch, cands)
        return APEOutput(decision.prediction, decision.choice, decision.scores, cands, features, deep_pred,
                         decision.outside_support)

    @torch.no_grad()
    def predict(self, batch: Batch) -> APEOutput:
        with evaluation_mode(self):
            return self.forward(batch)
