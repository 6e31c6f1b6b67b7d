"""``apekit.wrap(model)``: attach a router head to *any* forecasting model's encoder.

The model stays the user's (forward, loss and optimiser untouched). A forward hook on its
encoder captures the scene embedding (reduced to ``[B, D]``); rule experts (default: constant
velocity) and a learned router are added. :class:`WrappedAPE`'s ``forward(batch)`` /
``predict(batch)`` return a :class:`WrapOutput`, ``update_router(batch, output)`` is Algorithm
1's router step. Model outputs: an apekit :class:`~apekit.interfaces.Prediction`, UniTraj's dict
(``predicted_trajectory`` ``[B, K, F, >=2]``, ``predicted_probability`` ``[B, K]``) or
``output_fn``.

The router exists from ``wrap()`` on when its dimensions are known (``embedding_dim=`` and
``future_len=``, or ``probe_batch=``), and its configuration travels in ``state_dict()`` (the
wrap's extra state), so ``load_state_dict`` on a fresh wrap rebuilds it. Details:
``docs/routing.md`` (``apekit.wrap``).
"""

from __future__ import annotations

import difflib
import warnings
from dataclasses import dataclass
from typing import Any, Callable, List, Optional, Sequence, Tuple, Union

import torch
from torch import nn

from apekit.devices import module_device
from apekit.modes import evaluation_mode
from apekit.interfaces import Expert, Prediction, SceneFeatures
from apekit.output_formats import (DEFAULT_EXTRA_FILL, ExtraFill, prediction_to_unitraj, unitraj_dict,
                                   unitraj_to_prediction)
from apekit.routing.base import Candidates, RoutingDecision, stack_candidates
from apekit.routing.buffer import FootprintBuffer
from apekit.routing.concurrent import RouterTrainer
from apekit.routing.config import TrainingConfig
from apekit.routing.output_mode import compose_output
from apekit.typing import Batch

__all__ = ["WrapOutput", "WrappedAPE", "wrap", "default_feature_fn", "encoder_candidates",
           "unitraj_to_prediction", "prediction_to_unitraj"]

#: ``WrappedAPE`` extra-state format (the router's registry name and configuration).
WRAP_STATE_FORMAT = "apekit-wrap/1"
#: Most candidate names a wrong ``encoder=`` lists.
MAX_ENCODER_CANDIDATES = 20


def default_feature_fn(output: Any, batch: Batch) -> torch.Tensor:
    """``[B, D]`` scene embedding from a hooked module's output.

    A ``[B, D]`` tensor as it is; ``[B, S, D]``: the centre agent's token
    (``track_index_to_predict``) when S equals the batch's number of agents N, else the mean
    over S; a tuple/list: its first tensor; a dict: its first tensor value with >= 2 dims.
    """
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


def encoder_candidates(model: nn.Module, name: str, limit: int = MAX_ENCODER_CANDIDATES) -> List[str]:
    """At most ``limit`` of ``model``'s top- and second-level submodule names, those closest to
    ``name`` (:func:`difflib.get_close_matches`, on the full name or its last part) first."""
    names = [n for n, _ in model.named_modules() if n and n.count(".") <= 1]
    close = difflib.get_close_matches(name, names, n=limit, cutoff=0.5)
    last = {n.rsplit(".", 1)[-1]: n for n in reversed(names)}
    close += [last[m] for m in difflib.get_close_matches(name.rsplit(".", 1)[-1], list(last), n=limit, cutoff=0.5)
              if last[m] not in close]
    return (close + [n for n in names if n not in close])[:limit]


def resolve_encoder(model: nn.Module, encoder: Union[str, nn.Module, None]) -> nn.Module:
    """The module whose output is the scene embedding: ``model`` itself (None), the module
    given, or the submodule named ``encoder`` (dotted; a wrong name raises a ValueError that
    lists :func:`encoder_candidates`)."""
    if encoder is None:
        return model
    if isinstance(encoder, nn.Module):
        return encoder
    try:
        return model.get_submodule(encoder)
    except AttributeError:
        pass
    cands = encoder_candidates(model, encoder)
    listed = ", ".join(repr(c) for c in cands) if cands else "none (pass encoder=None to hook the model itself)"
    raise ValueError(
        f"{type(model).__name__} has no submodule {encoder!r}. Its submodules (closest first): {listed}. "
        "`[n for n, _ in model.named_modules()]` lists them all; pass the one whose output is the scene "
        "embedding (docs/routing.md, apekit.wrap, names UniTraj's models use)"
    )


@dataclass
class WrapOutput:
    """What :meth:`WrappedAPE.forward` and :meth:`WrappedAPE.predict` return.

    Attributes:
        model_output: the model's own raw output (for the user's loss).
        prediction: the routed prediction, apekit format (``[B, K, F, 2]`` metres, ``[B, K]``).
        choice: ``[B]`` int64 chosen candidate (0 = the model, then the rule experts).
        scores: ``[B, E]`` router scores.
        candidates: every expert's prediction, stacked (detached).
        features: the scene embedding the router read (``center`` ``[B, D]``).
        model_prediction: the model's output as a Prediction.
        routed_output: the routed prediction in the model's own format: a UniTraj dict
            (:func:`~apekit.output_formats.prediction_to_unitraj`) when the model returned
            one (or UniTraj's ``(dict, loss)``), else ``prediction``.
    """

    model_output: Any
    prediction: Prediction
    choice: torch.Tensor
    scores: torch.Tensor
    candidates: Candidates
    features: SceneFeatures
    model_prediction: Prediction
    routed_output: Any = None

    def mixed(self, k: Optional[int] = None, *, fallback: Optional[torch.Tensor] = None,
              temperature: float = 1.0) -> Prediction:
        """The composed output (:func:`apekit.routing.output_mode.compose_output`, as
        :meth:`apekit.routing.ensemble.APEOutput.mixed`): every candidate's modes under these
        router scores, the rule expert's (the last candidate's) prediction where ``fallback``
        ``[B]`` is true. Returns ``[B, k, F, 2]`` metres / ``[B, k]``."""
        return compose_output(self.candidates, self.scores, k, fallback=fallback, temperature=temperature)


def _config_diff(mine: dict, theirs: dict) -> List[str]:
    keys = sorted(set(mine) | set(theirs))
    return [f"{k}: {mine.get(k)!r} here, {theirs.get(k)!r} in the checkpoint" for k in keys
            if mine.get(k) != theirs.get(k)]


class WrappedAPE(nn.Module):
    """A user's model + rule experts + a learned router on the model's encoder.

    Use :func:`wrap` to build one. The router is ``self.router`` (None until built: see
    :meth:`build_router`, :meth:`probe`, and the lazy path at the first forward).

    Args:
        model: the user's model (a submodule: ``state_dict`` keys ``model.*``).
        encoder: the module whose forward output is the scene embedding (hooked).
        rule_experts: instances, or registry names built with the model's F at the first forward.
        router: a router to use instead of the learned one built from dimensions.
        feature_fn: ``(encoder output, batch) -> [B, D]``.
        output_fn: ``model output -> Prediction``.
        name: the model's name in candidates.
        router_kwargs: extra ``LearnedRouter`` keywords (``width``, ``objective``, ...).
        config: the router half of :class:`~apekit.routing.config.TrainingConfig` is used
            (``router_lr`` or ``lr``, ``weight_decay``, ``router_batch_size``,
            ``router_updates_per_step``, buffer capacity/policy, ``grad_clip``, ``seed``).
        buffer: a footprint buffer to use instead of a new one from ``config``.
        extra_fill: columns after x, y of rule-routed rows in ``routed_output``
            (:data:`~apekit.output_formats.DEFAULT_EXTRA_FILL`).
    """

    def __init__(self, model: nn.Module, encoder: nn.Module, rule_experts: Sequence[Union[str, Expert]], *,
                 router: Optional[nn.Module] = None, feature_fn: Callable = default_feature_fn,
                 output_fn: Callable[[Any], Prediction] = unitraj_to_prediction, name: str = "model",
                 router_kwargs: Optional[dict] = None, config: Optional[TrainingConfig] = None,
                 buffer: Optional[FootprintBuffer] = None, extra_fill: ExtraFill = DEFAULT_EXTRA_FILL) -> None:
        super().__init__()
        self.model = model
        self.rule_experts = list(rule_experts)
        self.router = router
        self.feature_fn, self.output_fn, self.model_name = feature_fn, output_fn, name
        self.router_kwargs = dict(router_kwargs or {})
        self.config = config or TrainingConfig()
        self.extra_fill = extra_fill
        self._buffer = buffer
        self.router_trainer: Optional[RouterTrainer] = None
        self._captured: Any = None
        self._hook = encoder.register_forward_hook(self._capture)

    def _capture(self, module, inputs, output) -> None:
        self._captured = output

    # -- building and restoring the router ------------------------------------------------------

    @property
    def num_experts(self) -> int:
        """E: the model plus its rule experts."""
        return 1 + len(self.rule_experts)

    def build_router(self, embedding_dim: int, future_len: int, num_modes: int = 6, *,
                     device: Optional[torch.device] = None) -> nn.Module:
        """Create the learned router for D = ``embedding_dim``, F = ``future_len`` steps and K =
        ``num_modes`` (plus ``router_kwargs``), on ``device`` (default: the model's)."""
        from apekit.registry import create_router

        if self.router is not None:
            raise RuntimeError("the wrap has a router already")
        kw = dict(embedding_dim=int(embedding_dim), future_len=int(future_len), num_modes=int(num_modes),
                  num_experts=self.num_experts)
        kw.update(self.router_kwargs)
        self.router = create_router("learned", **kw).to(device or module_device(self.model))
        return self.router

    @torch.no_grad()
    def probe(self, batch: Batch) -> nn.Module:
        """Run the model once on ``batch`` (no gradient, eval mode, so e.g. BatchNorm statistics
        stay) and build the router from the D, F and K it produced."""
        with evaluation_mode(self):
            _, _, center, candidates = self._propose(batch)
        return self.build_router(center.shape[-1], candidates.trajectories.shape[3],
                                 candidates.trajectories.shape[2], device=center.device)

    def _build_lazily(self, center: torch.Tensor, candidates: Candidates) -> None:
        D, F, K = int(center.shape[-1]), int(candidates.trajectories.shape[3]), int(candidates.trajectories.shape[2])
        warnings.warn(
            f"apekit.wrap: the router is created now, at the first forward (D={D}, F={F}, K={K}); an optimiser "
            "or parameter list taken before this call misses it: create optimisers after the first forward, "
            f"or pass wrap(..., embedding_dim={D}, future_len={F}, num_modes={K}) or probe_batch= to create it "
            "at once", UserWarning, stacklevel=3)
        self.build_router(D, F, K, device=center.device)

    def router_spec(self) -> Optional[dict]:
        """``{"name", "config"}`` of the router (registry name, plain configuration), or None
        when there is none or its configuration is not plain data."""
        from apekit.routing.persistence import plain

        if self.router is None or not getattr(self.router, "name", ""):
            return None
        try:
            config = plain(self.router.get_config(), f"router {self.router.name}")
        except (TypeError, AttributeError):
            return None
        return {"name": self.router.name, "config": config}

    def get_extra_state(self) -> dict:
        """Stored in ``state_dict()`` as ``_extra_state``: the router's spec (plain data only, so
        ``torch.load(weights_only=True)`` reads it)."""
        return {"format": WRAP_STATE_FORMAT, "router": self.router_spec()}

    def set_extra_state(self, state: Any) -> None:
        """Called by ``load_state_dict`` before the router's weights are loaded: builds the router
        from the stored spec when the wrap has none yet; refuses a spec that differs from the
        router the wrap has."""
        if not isinstance(state, dict) or state.get("format") != WRAP_STATE_FORMAT:
            raise ValueError(f"not an apekit.wrap state (format {WRAP_STATE_FORMAT!r} expected): {state!r}")
        spec = state.get("router")
        if spec is None:
            return
        if self.router is None:
            from apekit.registry import create_router

            try:
                router = create_router(spec["name"], **spec["config"])
            except Exception as err:  # noqa: BLE001 - registry/plugins raise many kinds
                raise ValueError(f"cannot rebuild the checkpoint's router {spec['name']!r} ({type(err).__name__}: "
                                 f"{err}): pass the router to wrap(..., router=) before loading") from err
            self.router = router.to(module_device(self.model))
            return
        mine = self.router_spec()
        if mine is not None and mine != spec:
            diff = _config_diff({"name": mine["name"], **mine["config"]}, {"name": spec["name"], **spec["config"]})
            raise ValueError("the checkpoint's router differs from this wrap's (" + "; ".join(diff) + "): wrap the "
                             "model without embedding_dim=/probe_batch= to take the checkpoint's router")

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs) -> None:
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)
        extra = prefix + "_extra_state"
        if extra in state_dict:
            return
        if self.router is not None and extra in missing_keys:
            missing_keys.remove(extra)  # an earlier apekit's state: the router's own keys are checked
        elif self.router is None and any(k.startswith(prefix + "router.") for k in state_dict):
            error_msgs.append("the state has router weights but no router configuration (saved by an earlier "
                              "apekit): pass embedding_dim=/future_len= or probe_batch= to wrap() before loading")

    # -- forward -----------------------------------------------------------------------------

    def _propose(self, batch: Batch) -> Tuple[Any, Prediction, torch.Tensor, Candidates]:
        """``(model output, model prediction, center [B, D], candidates)``: one model forward."""
        self._captured = None
        out = self.model(batch)
        if self._captured is None:
            raise RuntimeError("the hooked encoder did not run during the model's forward: check `encoder=`")
        center = self.feature_fn(self._captured, batch)
        self._captured = None
        pred = self.output_fn(out)
        if pred.expert in ("", "model") and self.model_name:
            pred.expert = self.model_name
        if any(isinstance(r, str) for r in self.rule_experts):
            from apekit.registry import create_expert

            self.rule_experts = [create_expert(r, future_len=pred.future_len) if isinstance(r, str) else r
                                 for r in self.rule_experts]
        candidates = stack_candidates([pred.detach()] + [r.predict(batch) for r in self.rule_experts])
        return out, pred, center, candidates

    def routed_output(self, model_output: Any, decision: RoutingDecision) -> Any:
        """The routed prediction in the model's format: a UniTraj dict when ``model_output`` is
        one (rows routed to the model are its own, all columns), else the apekit Prediction."""
        if unitraj_dict(model_output) is None:
            return decision.prediction
        return prediction_to_unitraj(decision.prediction, like=model_output, keep=decision.choice == 0,
                                     extra_fill=self.extra_fill)

    def forward(self, batch: Batch) -> WrapOutput:
        """One model forward (with its autograd graph), the rule experts, the router's choice."""
        out, pred, center, candidates = self._propose(batch)
        if self.router is None:
            self._build_lazily(center, candidates)
        features = SceneFeatures(center=center)
        decision: RoutingDecision = self.router.select(features, batch, candidates)
        return WrapOutput(out, decision.prediction, decision.choice, decision.scores, candidates, features, pred,
                          self.routed_output(out, decision))

    @torch.no_grad()
    def predict(self, batch: Batch) -> WrapOutput:
        """:meth:`forward` without gradient, in eval mode (the previous mode is restored), as
        :meth:`apekit.routing.ensemble.APE.predict`; ``routed_output`` is what to evaluate."""
        with evaluation_mode(self):
            return self.forward(batch)

    # -- the router's training -----------------------------------------------------------------

    @property
    def buffer(self) -> FootprintBuffer:
        """The footprint buffer (created with the router trainer at the first update)."""
        return self._trainer().buffer

    def _trainer(self) -> RouterTrainer:
        if self.router is None:
            raise RuntimeError("the wrap has no router yet: pass embedding_dim=/future_len= or probe_batch= to "
                               "wrap(), or call the wrapped model on a batch first")
        if self.router_trainer is None:
            self.router_trainer = RouterTrainer(self.router, self.config, buffer=self._buffer)
        return self.router_trainer

    def update_router(self, batch: Batch, output: WrapOutput) -> float:
        """Algorithm 1's router step for this batch (:class:`~apekit.routing.concurrent.RouterTrainer`);
        returns the mean router loss (0.0 when no sample had a valid ground-truth step).

        The router's gradients are cleared afterwards, so an optimiser over ``ape.parameters()``
        (e.g. UniTraj's ``configure_optimizers`` over ``self.parameters()``) never steps the
        router a second time."""
        logs = self._trainer().step(batch, output.features.center, output.candidates)
        self.router.zero_grad(set_to_none=True)
        return float(logs.get("router/loss", 0.0))

    def remove_hook(self) -> None:
        self._hook.remove()


def wrap(model: nn.Module, encoder: Union[str, nn.Module, None] = None, *,
         rule_experts: Sequence[Union[str, Expert]] = ("constvel",), embedding_dim: Optional[int] = None,
         future_len: Optional[int] = None, num_modes: Optional[int] = None, probe_batch: Optional[Batch] = None,
         feature_fn: Callable = default_feature_fn, output_fn: Callable = unitraj_to_prediction,
         name: Optional[str] = None, **kwargs: Any) -> WrappedAPE:
    """Wrap ``model`` into an APE that trains a router alongside it.

    The router is created here when its dimensions are known, so ``ape.parameters()`` and
    ``ape.state_dict()`` hold it from the start: either declare them (``embedding_dim`` and
    ``future_len``, ``num_modes`` default 6) or pass ``probe_batch`` (one no-grad, eval-mode
    forward reads them). Without either, a fresh wrap takes its router from the first
    ``load_state_dict``, or else creates it at the first forward (with a warning: optimisers
    must then be created after that forward).

    Args:
        model: any ``nn.Module`` whose forward takes a UniTraj batch.
        encoder: the submodule whose output is the scene embedding (a dotted name as in
            ``model.named_modules()``, or the module); None hooks the model itself (then
            ``feature_fn`` must find the embedding). UniTraj (vita-epfl/UniTraj): Wayformer
            ``"perceiver_encoder"`` (``[B, num_queries_enc, D]`` latents, averaged); MTR
            ``"context_encoder"`` with ``feature_fn=lambda out, batch: out["center_objects_feature"]``;
            AutoBot-Ego has no single encoder module (docs/routing.md). A wrong name raises a
            ValueError listing the closest names.
        rule_experts: rule experts by registry name (built with ``future_len``) or instances.
        embedding_dim: D of the ``[B, D]`` embedding ``feature_fn`` returns.
        future_len: F of the model's output (also builds the rule experts now).
        num_modes: K of the model's output (default 6 with declared dimensions).
        probe_batch: a batch to read D, F and K from instead (the model runs on it once).
        feature_fn, output_fn: see ``docs/routing.md`` (``apekit.wrap``).
        name: the model's name in candidates (default: its class name).
        **kwargs: ``router``, ``router_kwargs``, ``config`` (a
            :class:`~apekit.routing.config.TrainingConfig`), ``buffer``, ``extra_fill`` for
            :class:`WrappedAPE`.
    """
    from apekit.registry import create_expert

    enc = resolve_encoder(model, encoder)
    # Rule experts named without future_len are built at the first forward, with the model's F.
    rules = [create_expert(r, future_len=future_len) if isinstance(r, str) and future_len else r
             for r in rule_experts]
    if not rules:
        raise ValueError("wrap needs at least one rule expert")
    declared = embedding_dim is not None
    if declared and probe_batch is not None:
        raise ValueError("pass either embedding_dim= (with future_len=) or probe_batch=, not both")
    if declared and future_len is None:
        raise ValueError("embedding_dim= needs future_len= (the model's F) to create the router")
    if kwargs.get("router") is not None and (declared or probe_batch is not None):
        raise ValueError("router= is a ready router: embedding_dim=/probe_batch= build the learned one instead")
    ape = WrappedAPE(model, enc, rules, feature_fn=feature_fn, output_fn=output_fn,
                     name=name or type(model).__name__.lower(), **kwargs)
    if probe_batch is not None:
        ape.probe(probe_batch)
    elif declared:
        ape.build_router(embedding_dim, future_len, 6 if num_modes is None else num_modes)
    return ape
