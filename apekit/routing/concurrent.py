"""Algorithm 1's training step, written once: every trainer (Lightning, ``apekit bench``,
``apekit.wrap``) calls these two classes.

- :class:`RouterTrainer`: steps 3-4 for one router — rank the candidates by
  ``config.rank_metric`` (minADE_K by default) against the ground truth, push them into the
  footprint buffer, then ``router_updates_per_step`` updates, each on this batch's fresh
  footprints plus a minibatch replayed from the buffer (features detached: the encoder is
  frozen for the router update).
- :class:`ConcurrentTrainer`: steps 1-2 (every expert's prediction, the deep update with each
  deep expert's own loss) followed by the :class:`RouterTrainer` step.
- :class:`OptimizerStep`: ``zero_grad`` / ``step`` over an optimiser with optional gradient
  clipping and a pre-step hook (Lightning's DDP gradient averaging).
"""

from __future__ import annotations

from typing import Callable, Dict, Optional, Sequence

import torch

from apekit.interfaces import SceneFeatures
from apekit.optim import adamw
from apekit.routing.base import Candidates, Router
from apekit.routing.buffer import FootprintBuffer
from apekit.routing.config import TrainingConfig
from apekit.routing.ensemble import APE
from apekit.routing.ranking import candidate_rank_error, ground_truth, oracle_choice
from apekit.seeding import SEED_BUFFER, mix_seed
from apekit.typing import Batch


class OptimizerStep:
    """An optimiser as Algorithm 1 steps it: ``zero_grad()``, then ``step()`` = optional
    ``before_step(params)`` (e.g. averaging gradients over DDP ranks), optional clipping of the
    gradient norm to ``grad_clip``, then the optimiser's own step."""

    def __init__(self, optimizer, *, grad_clip: Optional[float] = None,
                 before_step: Optional[Callable[[Sequence[torch.nn.Parameter]], None]] = None) -> None:
        self.optimizer = optimizer
        self.grad_clip = grad_clip
        self.before_step = before_step
        raw = getattr(optimizer, "optimizer", optimizer)  # a LightningOptimizer wraps the real one
        self.params = [p for g in raw.param_groups for p in g["params"]]

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.optimizer.zero_grad(set_to_none=set_to_none)

    def step(self) -> None:
        if self.before_step is not None:
            self.before_step(self.params)
        if self.grad_clip is not None:
            grads = [p for p in self.params if p.grad is not None]
            if grads:
                torch.nn.utils.clip_grad_norm_(grads, self.grad_clip)
        self.optimizer.step()


def router_optimizer(router: Router, config: TrainingConfig) -> torch.optim.Optimizer:
    """The router's AdamW (``config.effective_router_lr``, ``config.weight_decay``; :func:`apekit.optim.adamw`)."""
    return adamw(router.parameters(), lr=config.effective_router_lr, weight_decay=config.weight_decay)


class RouterTrainer:
    """Steps 3-4 of Algorithm 1 for one router.

    Args:
        router: the router (untrainable routers are recorded for, never updated).
        config: ``router_batch_size``, ``router_updates_per_step``, buffer capacity/policy, seed.
        optimizer: an :class:`OptimizerStep` (or anything with ``zero_grad``/``step``); None
            builds :func:`router_optimizer` at the first update.
        buffer: the footprint buffer (default: a new one from ``config``).
        rank: the process rank; the buffer's generator is seeded from ``(config.seed, rank)``.
    """

    def __init__(self, router: Router, config: TrainingConfig, *, optimizer=None,
                 buffer: Optional[FootprintBuffer] = None, rank: int = 0) -> None:
        self.router = router
        self.config = config
        self.optimizer = optimizer
        self.buffer = buffer if buffer is not None else FootprintBuffer(config.buffer_capacity, config.buffer_policy)
        self.generator = torch.Generator()
        self.reseed(rank)

    def reseed(self, rank: int) -> None:
        """Seed the buffer's generator for ``rank`` (a fresh run)."""
        self.generator.manual_seed(mix_seed(self.config.seed, SEED_BUFFER, rank))

    def record(self, batch: Batch, center: Optional[torch.Tensor], candidates: Candidates) -> Dict[str, torch.Tensor]:
        """Step 3: rank ``candidates`` against the batch's ground truth and push them into the
        buffer. ``center`` ``[B, D]`` is the scene embedding the router reads (detached here).

        Returns this batch's footprints (``features`` ``[B', D]``, ``trajectories``
        ``[B', E, K, F, 2]``, ``probabilities`` ``[B', E, K]``, ``rank_error`` ``[B', E]``: the
        ``config.rank_metric`` error, metres; only the samples with a valid ground-truth step)."""
        gt, valid = ground_truth(batch)
        dev = candidates.trajectories.device
        gt, valid = gt.to(dev).float(), valid.to(dev)
        err = candidate_rank_error(candidates, gt, valid, self.config.rank_metric)
        keep = valid.any(dim=1)
        if center is None:
            center = err.new_zeros(err.shape[0], 1)
        fresh = {"features": center.detach()[keep], "trajectories": candidates.trajectories[keep],
                 "probabilities": candidates.probabilities[keep], "rank_error": err[keep]}
        if keep.any():
            self.buffer.add(self.generator, **fresh)
        return fresh

    def update(self, batch_size: int, fresh: Optional[Dict[str, torch.Tensor]] = None) -> Dict[str, float]:
        """Step 4: ``router_updates_per_step`` Bradley–Terry updates, each on ``fresh`` plus
        ``router_batch_size`` (default ``batch_size``) footprints replayed uniformly from the
        buffer. Returns ``{"router/loss": mean loss}`` (empty when nothing was updated)."""
        router = self.router
        if not router.trainable or len(self.buffer) == 0:
            return {}
        if self.optimizer is None:
            self.optimizer = OptimizerStep(router_optimizer(router, self.config), grad_clip=self.config.grad_clip)
        self.buffer.device = fresh["rank_error"].device if fresh is not None else self.buffer.device
        losses = []
        for _ in range(self.config.router_updates_per_step):
            mb = self.buffer.sample(self.config.router_batch_size or batch_size, self.generator)
            if fresh is not None and fresh["rank_error"].shape[0] > 0:
                mb = {k: torch.cat([fresh[k].to(v.dtype), v], dim=0) for k, v in mb.items()}
            loss = router.loss(mb["features"], mb["trajectories"], mb["probabilities"], mb["rank_error"])
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            losses.append(float(loss.detach()))
        return {"router/loss": sum(losses) / len(losses)}

    def step(self, batch: Batch, center: Optional[torch.Tensor], candidates: Candidates) -> Dict[str, float]:
        """Steps 3-4 on one batch. Logs ``router/loss``, ``rank/best_<expert>`` (the share of this
        batch's samples where that candidate had the lowest ranking error) and, for a trainable
        router, ``rank/predicted_<expert>`` (the share it routes there, before its update)."""
        fresh = self.record(batch, center, candidates)
        logs: Dict[str, float] = {}
        if self.router.trainable and center is not None:
            with torch.no_grad():
                choice = self.router.select(SceneFeatures(center=center.detach()), batch, candidates).choice
            for i, name in enumerate(candidates.names):
                logs[f"rank/predicted_{name}"] = float((choice == i).float().mean())
        logs.update(self.update(int(batch["batch_size"]), fresh))
        best = oracle_choice(fresh["rank_error"])
        for i, name in enumerate(candidates.names):
            logs[f"rank/best_{name}"] = float((best == i).float().mean()) if best.numel() else 0.0
        return logs

    def buffer_best_shares(self, names) -> Dict[str, float]:
        """Share of the buffered footprints where each candidate had the lowest ranking error."""
        ade = self.buffer.field("rank_error")
        if ade is None or ade.shape[0] == 0:
            return {n: float("nan") for n in names}
        best = oracle_choice(ade)
        return {n: float((best == i).float().mean()) for i, n in enumerate(names)}

    def state_dict(self) -> Dict[str, object]:
        return {"buffer": self.buffer.state_dict(), "generator": self.generator.get_state()}

    def load_state_dict(self, state: Dict[str, object]) -> None:
        buffer = dict(state["buffer"])
        data = buffer.get("data") or {}
        if "min_ade" in data and "rank_error" not in data:  # a checkpoint from before rank_metric
            buffer["data"] = {("rank_error" if k == "min_ade" else k): v for k, v in data.items()}
        self.buffer.load_state_dict(buffer)
        self.generator.set_state(state["generator"].to(torch.uint8).cpu())


class ConcurrentTrainer:
    """Algorithm 1: the deep update, then the router's (:class:`RouterTrainer`).

    Args:
        ape: the ensemble (each deep expert is trained with its own ``loss``, summed).
        config: the hyper-parameters (:class:`~apekit.routing.config.TrainingConfig`).
        deep_optimizer: optimiser step of the deep experts' parameters (None: not updated,
            e.g. when a user's own loop updates them).
        router_optimizer: optimiser step of the router (None: built at the first update).
        buffer: the footprint buffer (default: a new one from ``config``).
        rank: the process rank (seeds the buffer's generator).
    """

    def __init__(self, ape: APE, config: Optional[TrainingConfig] = None, *, deep_optimizer=None,
                 router_optimizer=None, buffer: Optional[FootprintBuffer] = None, rank: int = 0) -> None:
        self.ape = ape
        self.config = config or TrainingConfig()
        self.deep_optimizer = deep_optimizer
        self.router_trainer = RouterTrainer(ape.router, self.config, optimizer=router_optimizer, buffer=buffer,
                                            rank=rank)

    @property
    def buffer(self) -> FootprintBuffer:
        return self.router_trainer.buffer

    def deep_update(self, batch: Batch):
        """Steps 1-2: predictions and the deep update (every deep expert with its own loss,
        summed, one optimiser step). Returns ``(features, candidates, logs)``."""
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

    def step(self, batch: Batch) -> Dict[str, float]:
        """One full Algorithm-1 step on a batch; returns its logs."""
        features, cands, logs = self.deep_update(batch)
        center = features.center if isinstance(features, SceneFeatures) else None
        logs.update(self.router_trainer.step(batch, center, cands))
        return logs
