"""``apekit.wrap(model)``: attach a router head to *any* forecasting model's encoder.

The model stays the user's (forward, loss and optimiser untouched). A forward hook on its
encoder captures the scene embedding (reduced to ``[B, D]``); rule experts (default: constant
velocity) and a learned router are added. :class:`WrappedAPE`'s ``forward(batch)`` returns a
:class:`WrapOutput`, ``update_router(batch, output)`` is Algorithm 1's router step. Model
outputs: an apekit :class:`~apekit.interfaces.Prediction`, UniTraj's dict
(``predicted_trajectory`` ``[B, K, F, >=2]``, ``predicted_probability`` ``[B, K]``) or
``output_fn``. Details: ``docs/routing.md`` (``apekit.wrap``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence, Union

import torch
from torch import nn

from apekit.interfaces import Expert, Prediction, SceneFeatures
from apekit.routing.base import Candidates, RoutingDecision, stack_candidates
from apekit.routing.buffer import FootprintBuffer
from apekit.routing.concurrent import RouterTrainer
from apekit.routing.config import TrainingConfig
from apekit.typing import Batch


def unitraj_to_prediction(output: Any, name: str = "model") -> Prediction:
    """Convert a model output to a Prediction (apekit, UniTraj dict, or UniTraj tuple)."""
    if isinstance(output, Prediction):
        return output
    if isinstance(output, (tuple, list)) and output and isinstance(output[0], (dict, Prediction)):
        return unitraj_to_prediction(output[0], name)
    if isinstance(output, dict) and "predicted_trajectory" in output and "predicted_probability" in output:
        traj = output["predicted_trajectory"]
        probs = output["predicted_probability"].float()
        if traj.dim() != 4 or traj.shape[-1] < 2 or probs.shape != traj.shape[:2]:
            raise ValueError(f"UniTraj output shapes: predicted_trajectory {tuple(traj.shape)} "
                             f"(want [B,K,F,>=2]), predicted_probability {tuple(probs.shape)} (want [B,K])")
        sums = probs.sum(dim=1)
        if (probs < 0).any() or not torch.allclose(sums, torch.ones_like(sums), atol=1e-3):
            probs = probs.softmax(dim=1)  # MTR's training mode returns raw logits
        gmm = traj[..., :5] if traj.shape[-1] >= 5 else None
        return Prediction(trajectories=traj[..., :2].float(), probabilities=probs, expert=name, gmm=gmm)
    raise TypeError(
        f"cannot read the model's output ({type(output).__name__}): return an apekit Prediction or a dict "
        "with 'predicted_probability' [B,K] and 'predicted_trajectory' [B,K,F,>=2], or pass output_fn"
    )


def default_feature_fn(output: Any, batch: Batch) -> torch.Tensor:
    """``[B, D]`` scene embedding from a hooked module's output."""
    if isinstance(output, SceneFeatures):
        return output.center
    if isinstance(output, (tuple, list)):
        output = next((o for o in output if isinstance(o, torch.Tensor)), None)
    elif isinstance(output, dict):
        output = next((o for o in output.values() if isinstance(o, torch.Tensor) and o.dim() >= 2), None)
    if not isinstance(output, torch.Tensor):
        raise TypeError("the hooked encoder output has no tensor: pass feature_fn(output, batch) -> [B, D]")
    if output.dim() == 2:
        return output
    if output.dim() == 3:
        d = batch["input_dict"]
        if output.shape[1] == d["obj_trajs"].shape[1]:
            idx = d["track_index_to_predict"].long().to(output.device)
            return output[torch.arange(output.shape[0], device=output.device), idx]
        return output.mean(dim=1)
    raise ValueError(f"encoder output of shape {tuple(output.shape)}: pass feature_fn to reduce it to [B, D]")


@dataclass
class WrapOutput:
    """What :meth:`WrappedAPE.forward` returns."""

    model_output: Any
    prediction: Prediction
    choice: torch.Tensor
    scores: torch.Tensor
    candidates: Candidates
    features: SceneFeatures
    model_prediction: Prediction


class WrappedAPE(nn.Module):
    """A user's model + rule experts + a learned router on the model's encoder.

    Args:
        config: the router half of :class:`~apekit.routing.config.TrainingConfig` is used
            (``router_lr`` or ``lr``, ``weight_decay``, ``router_batch_size``,
            ``router_updates_per_step``, buffer capacity/policy, ``grad_clip``, ``seed``).
        buffer: a footprint buffer to use instead of a new one from ``config``.
    """

    def __init__(self, model: nn.Module, encoder: nn.Module, rule_experts: Sequence[Union[str, Expert]], *,
                 router: Optional[nn.Module] = None, feature_fn: Callable = default_feature_fn,
                 output_fn: Callable[[Any], Prediction] = unitraj_to_prediction, name: str = "model",
                 router_kwargs: Optional[dict] = None, config: Optional[TrainingConfig] = None,
                 buffer: Optional[FootprintBuffer] = None) -> None:
        super().__init__()
        self.model = model
        self.rule_experts = list(rule_experts)
        self.router = router
        self.feature_fn, self.output_fn, self.model_name = feature_fn, output_fn, name
        self.router_kwargs = dict(router_kwargs or {})
        self.config = config or TrainingConfig()
        self._buffer = buffer
        self.router_trainer: Optional[RouterTrainer] = None
        self._captured: Any = None
        self._hook = encoder.register_forward_hook(self._capture)

    def _capture(self, module, inputs, output) -> None:
        self._captured = output

    def _build_router(self, center: torch.Tensor, candidates: Candidates) -> None:
        from apekit.registry import create_router

        kw = dict(embedding_dim=int(center.shape[-1]), future_len=int(candidates.trajectories.shape[3]),
                  num_modes=int(candidates.trajectories.shape[2]), num_experts=candidates.num_experts)
        kw.update(self.router_kwargs)
        self.router = create_router("learned", **kw).to(center.device)

    def forward(self, batch: Batch) -> WrapOutput:
        self._captured = None
        out = self.model(batch)
        if self._captured is None:
            raise RuntimeError("the hooked encoder did not run during the model's forward: check `encoder=`")
        center = self.feature_fn(self._captured, batch)
        self._captured = None
        pred = self.output_fn(out)
        pred.expert = pred.expert or self.model_name
        if pred.expert in ("", "model") and self.model_name:
            pred.expert = self.model_name
        if any(isinstance(r, str) for r in self.rule_experts):
            from apekit.registry import create_expert

            self.rule_experts = [create_expert(r, future_len=pred.future_len) if isinstance(r, str) else r
                                 for r in self.rule_experts]
        candidates = stack_candidates([pred.detach()] + [r.predict(batch) for r in self.rule_experts])
        if self.router is None:
            self._build_router(center, candidates)
        features = SceneFeatures(center=center)
        decision: RoutingDecision = self.router.select(features, batch, candidates)
        return WrapOutput(out, decision.prediction, decision.choice, decision.scores, candidates, features, pred)

    @property
    def buffer(self) -> FootprintBuffer:
        """The footprint buffer (created with the router trainer at the first update)."""
        return self._trainer().buffer

    def _trainer(self) -> RouterTrainer:
        if self.router is None:
            raise RuntimeError("the router is built at the first forward: call the wrapped model on a batch first")
        if self.router_trainer is None:
            self.router_trainer = RouterTrainer(self.router, self.config, buffer=self._buffer)
        return self.router_trainer

    def update_router(self, batch: Batch, output: WrapOutput) -> float:
        """Algorithm 1's router step for this batch (:class:`~apekit.routing.concurrent.RouterTrainer`);
        returns the mean router loss (0.0 when no sample had a valid ground-truth step)."""
        logs = self._trainer().step(batch, output.features.center, output.candidates)
        return float(logs.get("router/loss", 0.0))

    def remove_hook(self) -> None:
        self._hook.remove()


def wrap(model: nn.Module, encoder: Union[str, nn.Module, None] = None, *,
         rule_experts: Sequence[Union[str, Expert]] = ("constvel",), future_len: Optional[int] = None,
         feature_fn: Callable = default_feature_fn, output_fn: Callable = unitraj_to_prediction,
         name: Optional[str] = None, **kwargs: Any) -> WrappedAPE:
    """Wrap ``model`` into an APE that trains a router alongside it.

    Args:
        model: any ``nn.Module`` whose forward takes a UniTraj batch.
        encoder: the submodule whose output is the scene embedding (a dotted name or the
            module); None hooks the model itself (then ``feature_fn`` must find the embedding).
        rule_experts: rule experts by registry name (built with ``future_len``) or instances.
        future_len: F of the model's output (default: read from its first prediction).
        feature_fn, output_fn: see ``docs/routing.md`` (``apekit.wrap``).
        name: the model's name in candidates (default: its class name).
        **kwargs: ``router``, ``router_kwargs``, ``config`` (a
            :class:`~apekit.routing.config.TrainingConfig`), ``buffer`` for :class:`WrappedAPE`.
    """
    from apekit.registry import create_expert

    if encoder is None:
        enc = model
    elif isinstance(encoder, str):
        try:
            enc = model.get_submodule(encoder)
        except AttributeError as err:
            raise ValueError(f"model has no submodule {encoder!r}") from err
    else:
        enc = encoder
    # Rule experts named without future_len are built at the first forward, with the model's F.
    rules = [create_expert(r, future_len=future_len) if isinstance(r, str) and future_len else r
             for r in rule_experts]
    if not rules:
        raise ValueError("wrap needs at least one rule expert")
    return WrappedAPE(model, enc, rules, feature_fn=feature_fn, output_fn=output_fn,
                      name=name or type(model).__name__.lower(), **kwargs)
