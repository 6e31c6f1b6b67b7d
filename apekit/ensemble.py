"""The Adaptive Prediction Ensemble: experts + router, and Algorithm 1's concurrent update.

``APE(experts, router)``: the *primary* deep expert (the first deep one) provides the shared
scene encoder the router reads; its candidates come first, then the other deep experts', then
the rule experts' (so ties broken "towards the later candidate" favour rule experts).

``APE.forward(batch)`` runs the encoder once, decodes, predicts with every other expert, and
routes: :class:`APEOutput` carries the routed prediction, the per-sample choice and scores, the
candidates and the features.

:class:`ConcurrentTrainer` is Algorithm 1 in plain PyTorch (the Lightning module and
:func:`apekit.wrap` both use it): per batch, (1) rule and deep predictions, (2) the deep
update with its own loss, (3) rank the candidates by minADE_K against the ground truth, push
them into the footprint buffer, (4) a router update on a replayed minibatch from the buffer
(features detached: the encoder is frozen for this update).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import torch
from torch import nn

from apekit.interfaces import DeepExpert, Expert, Prediction, SceneFeatures
from apekit.routing.base import Candidates, Router, stack_candidates
from apekit.routing.buffer import FootprintBuffer
from apekit.routing.ranking import candidate_min_ade, ground_truth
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
    """

    prediction: Prediction
    choice: torch.Tensor
    scores: torch.Tensor
    candidates: Candidates
    features: Optional[SceneFeatures]
    deep_prediction: Optional[Prediction]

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
        features, deep_pred, cands = self.propose(batch)
        decision = self.router.select(features, batch, cands)
        return APEOutput(decision.prediction, decision.choice, decision.scores, cands, features, deep_pred)

    @torch.no_grad()
    def predict(self, batch: Batch) -> APEOutput:
        was = self.training
        self.eval()
        try:
            return self.forward(batch)
        finally:
            self.train(was)


class ConcurrentTrainer:
    """Algorithm 1: the deep update, then a router update replayed from the footprint buffer.

    Args:
        ape: the ensemble (its primary deep expert is trained with its own ``loss``).
        deep_optimizer: optimiser of the deep experts' parameters (None: they are not updated,
            e.g. when a user's own loop updates them).
        router_optimizer: optimiser of the router's parameters (None for untrained routers).
        buffer: the footprint buffer.
        router_batch_size: replayed samples per router update (default: the batch size).
        router_updates_per_step: router updates after each deep update (default 1).
        seed: seeds the buffer's generator.
    """

    def __init__(self, ape: APE, deep_optimizer: Optional[torch.optim.Optimizer],
                 router_optimizer: Optional[torch.optim.Optimizer], *, buffer: Optional[FootprintBuffer] = None,
                 router_batch_size: Optional[int] = None, router_updates_per_step: int = 1, seed: int = 0) -> None:
        self.ape = ape
        self.deep_optimizer = deep_optimizer
        self.router_optimizer = router_optimizer
        self.buffer = buffer if buffer is not None else FootprintBuffer()
        self.router_batch_size = router_batch_size
        self.router_updates_per_step = int(router_updates_per_step)
        self.generator = torch.Generator().manual_seed(seed)

    def deep_update(self, batch: Batch) -> tuple:
        """Steps 1-2: predictions and the deep update (every deep expert with its own loss, summed,
        one optimiser step). Returns (features, candidates, logs)."""
        features, deep_preds, cands = self.ape.propose_all(batch)
        logs: Dict[str, float] = {}
        if self.deep_optimizer is not None and deep_preds:
            total = None
            for expert, pred in zip(self.ape.deep_experts, deep_preds):
                losses = expert.loss(batch, pred)
                total = losses["loss"] if total is None else total + losses["loss"]
                prefix = "deep" if expert is self.ape.primary else f"deep_{expert.name}"
                logs.update({f"{prefix}/{k}": float(v.detach()) for k, v in losses.items()})
            self.deep_optimizer.zero_grad(set_to_none=True)
            total.backward()
            self.deep_optimizer.step()
        return features, cands, logs

    def record(self, batch: Batch, features: Optional[SceneFeatures], candidates: Candidates) -> Dict[str, torch.Tensor]:
        """Step 3: rank the candidates and push them into the buffer.

        Returns this batch's footprints (``features``, ``trajectories``, ``probabilities``,
        ``min_ade`` ``[B', E]``, only samples with a valid ground-truth step)."""
        gt, valid = ground_truth(batch)
        ade = candidate_min_ade(candidates, gt.float(), valid)
        keep = valid.any(dim=1)
        center = features.center.detach() if features is not None else torch.zeros(ade.shape[0], 1)
        fresh = {"features": center[keep], "trajectories": candidates.trajectories[keep],
                 "probabilities": candidates.probabilities[keep], "min_ade": ade[keep]}
        if keep.any():
            self.buffer.add(self.generator, **fresh)
        return fresh

    def router_update(self, batch_size: int, fresh: Optional[Dict[str, torch.Tensor]] = None) -> Dict[str, float]:
        """Step 4: Bradley–Terry updates of the router.

        Each update's minibatch is this batch's fresh footprints (Algorithm 1 ranks and learns
        from the current pair) plus ``router_batch_size`` (default: the batch size) footprints
        replayed uniformly from the buffer (early and late predictions alike)."""
        router = self.ape.router
        if self.router_optimizer is None or not router.trainable or len(self.buffer) == 0:
            return {}
        losses = []
        for _ in range(self.router_updates_per_step):
            mb = self.buffer.sample(self.router_batch_size or batch_size, self.generator)
            if fresh is not None and fresh["min_ade"].shape[0] > 0:
                mb = {k: torch.cat([fresh[k].to(v.dtype), v], dim=0) for k, v in mb.items()}
            loss = router.loss(mb["features"], mb["trajectories"], mb["probabilities"], mb["min_ade"])
            self.router_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.router_optimizer.step()
            losses.append(float(loss.detach()))
        return {"router/loss": sum(losses) / len(losses)}

    def step(self, batch: Batch) -> Dict[str, float]:
        """One full Algorithm-1 step on a batch."""
        features, cands, logs = self.deep_update(batch)
        fresh = self.record(batch, features, cands)
        logs.update(self.router_update(int(batch["batch_size"]), fresh))
        ade = fresh["min_ade"]
        best = ade.argmin(dim=1)
        for i, name in enumerate(cands.names):
            logs[f"rank/best_{name}"] = float((best == i).float().mean())
        return logs
