"""Conformance checks every router must pass (the router counterpart of
:mod:`apekit.testing.checks`). Each check is a named function ``check_<name>(router, ctx)``
that raises ``AssertionError`` naming the router and the check; ``ctx`` is a
:class:`RouterCheckContext` (:func:`default_context` when omitted).

``check_router(router)`` runs every one that applies (:func:`~apekit.testing.checks.not_applicable`)
and returns the names that ran, for E = 2 and, where the
router's ``max_experts`` allows, E = 3 candidates ``[B, K, F, 2]`` and scene features ``[B, D]``
(or ``None``). What the defaults build: ``docs/routing.md`` (Router conformance checks).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional

import torch

from apekit.interfaces import SceneFeatures
from apekit.testing.checks import applies_when, not_applicable
from apekit.routing.base import Candidates, Router
from apekit.routing.ranking import candidate_min_ade, ground_truth
from apekit.testing.batches import mask_to_centre_agent_only, random_batch
from apekit.typing import Batch

_GT_KEYS = ("center_gt_trajs", "center_gt_trajs_mask", "center_gt_final_valid_idx", "center_gt_trajs_src",
            "obj_trajs_future_state", "obj_trajs_future_mask")


@dataclass
class RouterCheckContext:
    """How the checks build inputs for one router.

    Attributes:
        make_batch: ``(B, seed) -> Batch``.
        make_candidates: ``(batch, E, seed) -> Candidates`` for that batch.
        make_features: ``(B, seed) -> SceneFeatures | None``.
    """

    make_batch: Callable[[int, int], Batch]
    make_candidates: Callable[[Batch, int, int], Candidates]
    make_features: Callable[[int, int], Optional[SceneFeatures]]


def _cfg(router: Router) -> dict:
    return dict(getattr(router, "config", {}) or {})


def default_context(router: Router, *, make_batch=None, make_candidates=None, make_features=None) -> RouterCheckContext:
    """The default :class:`RouterCheckContext` for ``router``; any maker can be replaced."""
    cfg = _cfg(router)
    F = int(cfg.get("future_len", 12))
    past = int(cfg.get("past_len", 11))
    K = int(cfg.get("num_modes", 6))
    D = cfg.get("embedding_dim")

    def _batch(B: int, seed: int) -> Batch:
        return random_batch(B, past_len=past, future_len=F, seed=seed)

    def _candidates(batch: Batch, E: int, seed: int) -> Candidates:
        g = torch.Generator().manual_seed(1000 + seed)
        gt = batch["input_dict"]["center_gt_trajs"][..., :2].float()  # [B, F, 2]
        B = gt.shape[0]
        scale = torch.rand(B, E, 1, 1, 1, generator=g) * 4.0  # per-candidate error level (m)
        traj = gt[:, None, None] + scale * torch.randn(B, E, K, gt.shape[1], 2, generator=g).cumsum(dim=3) * 0.3
        traj[:, -1] = traj[:, -1, :1]  # the last candidate: one mode replicated (a rule expert)
        probs = torch.softmax(torch.randn(B, E, K, generator=g), dim=-1)
        probs[:, -1] = 0.0
        probs[:, -1, 0] = 1.0
        names = tuple(f"deep{i}" for i in range(E - 1)) + ("rule",)
        return Candidates(traj, probs, names)

    def _features(B: int, seed: int) -> Optional[SceneFeatures]:
        if D is None:
            return None
        g = torch.Generator().manual_seed(2000 + seed)
        return SceneFeatures(center=torch.randn(B, int(D), generator=g))

    return RouterCheckContext(make_batch or _batch, make_candidates or _candidates, make_features or _features)


def _fail(router: Router, check: str, msg: str) -> None:
    raise AssertionError(f"{type(router).__name__} ({getattr(router, 'name', '?')}) failed {check}: {msg}")


def _expert_counts(router: Router) -> List[int]:
    cap = getattr(router, "max_experts", None)
    return [e for e in (2, 3) if cap is None or e <= int(cap)]


def _slice_batch(batch: Batch, idx: slice) -> Batch:
    d = {k: v[idx] for k, v in batch["input_dict"].items()}
    n = len(range(*idx.indices(int(batch["batch_size"]))))
    return {"batch_size": n, "input_dict": d}


def _inputs(router: Router, ctx: RouterCheckContext, B: int, E: int, seed: int):
    batch = ctx.make_batch(B, seed)
    return ctx.make_features(B, seed), batch, ctx.make_candidates(batch, E, seed)


def _score(router: Router, features, batch, cands) -> torch.Tensor:
    router.eval()
    with torch.no_grad():
        return router.score(features, batch, cands)


def check_scores_shape(router: Router, ctx: RouterCheckContext) -> None:
    """``score`` returns finite floating ``[B, E]`` for E = 2 and (if allowed) E = 3."""
    for E in _expert_counts(router):
        f, b, c = _inputs(router, ctx, 3, E, seed=E)
        s = _score(router, f, b, c)
        if not isinstance(s, torch.Tensor) or tuple(s.shape) != (3, E):
            _fail(router, "scores_shape", f"scores {getattr(s, 'shape', type(s))} for E={E}, expected [3, {E}]")
        if not s.is_floating_point() or not torch.isfinite(s).all():
            _fail(router, "scores_shape", f"scores for E={E} are not finite floats: {s}")


def check_select_is_argmax(router: Router, ctx: RouterCheckContext) -> None:
    """``select`` picks a highest-scoring candidate and returns its trajectories exactly."""
    for E in _expert_counts(router):
        f, b, c = _inputs(router, ctx, 5, E, seed=10 + E)
        s = _score(router, f, b, c)
        with torch.no_grad():
            dec = router.select(f, b, c)
        ch = dec.choice
        if ch.dtype != torch.int64 or tuple(ch.shape) != (5,) or int(ch.min()) < 0 or int(ch.max()) >= E:
            _fail(router, "select_is_argmax", f"choice {ch} is not [B] int64 in [0, {E})")
        if not torch.allclose(dec.scores, s, atol=1e-6, rtol=1e-6):
            _fail(router, "select_is_argmax", "select's scores differ from score()")
        rows = torch.arange(5)
        if not torch.equal(s[rows, ch], s.max(dim=1).values):
            _fail(router, "select_is_argmax", f"choice {ch.tolist()} is not an argmax of the scores {s.tolist()}")
        if not (torch.equal(dec.prediction.trajectories, c.trajectories[rows, ch])
                and torch.equal(dec.prediction.probabilities, c.probabilities[rows, ch])):
            _fail(router, "select_is_argmax", "the routed prediction is not exactly the chosen candidate")


def check_batch_size_invariance(router: Router, ctx: RouterCheckContext) -> None:
    """Sample i's scores do not depend on the other samples of its batch."""
    f, b, c = _inputs(router, ctx, 4, 2, seed=20)
    full = _score(router, f, b, c)
    f1 = None if f is None else SceneFeatures(center=f.center[1:2])
    one = _score(router, f1, _slice_batch(b, slice(1, 2)), c.index_select(torch.tensor([1])))
    if not torch.allclose(full[1:2], one, atol=1e-4, rtol=1e-4):
        err = (full[1:2] - one).abs().max().item()
        _fail(router, "batch_size_invariance", f"sample 1's scores differ by {err:.3g} between B=4 and B=1")


def check_no_nan_on_masked_inputs(router: Router, ctx: RouterCheckContext) -> None:
    """Finite scores on a near-empty scene (no map, no neighbours, one observed step, no valid
    ground truth for half the samples, degenerate candidates) and ``[0, E]`` for B = 0."""
    f, b, c = _inputs(router, ctx, 4, 2, seed=30)
    mask_to_centre_agent_only(b)["input_dict"]["center_gt_trajs_mask"][:2] = False
    c = Candidates(torch.zeros_like(c.trajectories), c.probabilities, c.names)
    s = _score(router, f, b, c)
    if not torch.isfinite(s).all():
        _fail(router, "no_nan_on_masked_inputs", f"non-finite scores {s.tolist()}")
    f0, b0, c0 = _inputs(router, ctx, 0, 2, seed=31)
    s0 = _score(router, f0, b0, c0)
    if tuple(s0.shape) != (0, 2):
        _fail(router, "no_nan_on_masked_inputs", f"scores {tuple(s0.shape)} for an empty batch, expected [0, 2]")


@applies_when(lambda r: not getattr(r, "needs_ground_truth", False),
              "an analysis router that declares needs_ground_truth = True reads the future by design")
def check_does_not_read_the_future(router: Router, ctx: RouterCheckContext) -> None:
    """Routers with ``needs_ground_truth = False`` score identically without the batch's future
    (every ground-truth key removed)."""
    if getattr(router, "needs_ground_truth", False):
        return
    f, b, c = _inputs(router, ctx, 3, 2, seed=40)
    s = _score(router, f, b, c)
    blind = {"batch_size": b["batch_size"],
             "input_dict": {k: v for k, v in b["input_dict"].items() if k not in _GT_KEYS}}
    try:
        s_blind = _score(router, f, blind, c)
    except KeyError as err:
        _fail(router, "does_not_read_the_future", f"needs ground-truth key {err} but needs_ground_truth is False")
    if not torch.allclose(s, s_blind, atol=1e-6, rtol=1e-6):
        _fail(router, "does_not_read_the_future", "scores change when the ground truth is removed")


@applies_when(lambda r: bool(getattr(r, "trainable", False)), "the router is not trainable")
def check_loss_and_gradients(router: Router, ctx: RouterCheckContext) -> None:
    """Trainable routers: ``loss(center, trajectories, probabilities, min_ade)`` (the concurrent
    trainer's call) is a finite scalar and gives every parameter a finite gradient."""
    if not getattr(router, "trainable", False):
        return
    if not callable(getattr(router, "loss", None)):
        _fail(router, "loss_and_gradients", "trainable router without a loss method")
    f, b, c = _inputs(router, ctx, 6, 2, seed=50)
    gt, valid = ground_truth(b)
    ade = candidate_min_ade(c, gt.float(), valid)
    center = f.center if f is not None else torch.zeros(6, 1)
    was = router.training
    router.train()
    router.zero_grad(set_to_none=True)
    try:
        loss = router.loss(center, c.trajectories, c.probabilities, ade)
        if not isinstance(loss, torch.Tensor) or loss.dim() != 0 or not math.isfinite(loss.item()):
            _fail(router, "loss_and_gradients", f"loss is not a finite scalar: {loss}")
        loss.backward()
        missing = [n for n, p in router.named_parameters() if p.requires_grad and p.grad is None]
        if missing:
            _fail(router, "loss_and_gradients", f"no gradient for {missing[:5]}")
        bad = [n for n, p in router.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
        if bad:
            _fail(router, "loss_and_gradients", f"non-finite gradient for {bad[:5]}")
    finally:
        router.zero_grad(set_to_none=True)
        router.train(was)


def _scramble(module: torch.nn.Module) -> None:
    with torch.no_grad():
        for t in module.state_dict().values():
            if t.is_floating_point():
                t.add_(torch.randn_like(t) + 1.0)
            elif t.dtype == torch.bool:
                t.logical_not_()
            else:
                t.add_(1)


def rebuild_router(router: Router, config: dict) -> Router:
    """A fresh router of ``router``'s class from ``config``: ``cls.from_config(config)`` if the
    class defines it, else ``cls(**config)``."""
    cls = type(router)
    from_config = getattr(cls, "from_config", None)
    return from_config(config) if callable(from_config) else cls(**config)


def check_save_load_round_trip(router: Router, ctx: RouterCheckContext) -> None:
    """``{name, config, state_dict}`` survives ``torch.save`` / ``torch.load(weights_only=True)``;
    a router rebuilt from the config (:func:`rebuild_router`), its every state tensor perturbed,
    then loaded with the state dict, reproduces the scores (so no learned state lives outside
    the state dict)."""
    buf = io.BytesIO()
    try:
        torch.save({"name": router.name, "config": router.get_config(), "state_dict": router.state_dict()}, buf)
    except Exception as err:  # noqa: BLE001
        _fail(router, "save_load_round_trip", f"torch.save failed: {type(err).__name__}: {err}")
    buf.seek(0)
    try:
        payload = torch.load(buf, weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure is the finding
        _fail(router, "save_load_round_trip", f"torch.load(weights_only=True) refused it: {err}")
    if payload["config"] != router.get_config():
        _fail(router, "save_load_round_trip", "config changed through save/load")
    try:
        clone = rebuild_router(router, payload["config"])
    except Exception as err:  # noqa: BLE001
        _fail(router, "save_load_round_trip", f"cannot rebuild the router from its config: {type(err).__name__}: {err}")
    _scramble(clone)
    try:
        clone.load_state_dict(payload["state_dict"], strict=True)
    except Exception as err:  # noqa: BLE001
        _fail(router, "save_load_round_trip", f"load_state_dict failed: {type(err).__name__}: {err}")
    f, b, c = _inputs(router, ctx, 3, 2, seed=60)
    a = _score(router, f, b, c)
    try:
        z = _score(clone, f, b, c)
    except Exception as err:  # noqa: BLE001
        _fail(router, "save_load_round_trip", f"the reloaded router cannot score: {type(err).__name__}: {err}")
    if not torch.allclose(a, z, atol=1e-6, rtol=1e-6):
        _fail(router, "save_load_round_trip", "the reloaded router scores differently")


ROUTER_CHECKS: Dict[str, Callable[[Router, RouterCheckContext], None]] = {
    "scores_shape": check_scores_shape,
    "select_is_argmax": check_select_is_argmax,
    "batch_size_invariance": check_batch_size_invariance,
    "no_nan_on_masked_inputs": check_no_nan_on_masked_inputs,
    "does_not_read_the_future": check_does_not_read_the_future,
    "loss_and_gradients": check_loss_and_gradients,
    "save_load_round_trip": check_save_load_round_trip,
}


def check_router(router: Router, *, make_batch=None, make_candidates=None, make_features=None) -> List[str]:
    """Run every check in :data:`ROUTER_CHECKS`; return their names (raises on the first failure).

    ``make_batch`` / ``make_candidates`` / ``make_features`` replace the defaults of
    :func:`default_context` (signatures in :class:`RouterCheckContext`).
    """
    torch.manual_seed(0)
    ctx = default_context(router, make_batch=make_batch, make_candidates=make_candidates, make_features=make_features)
    ran = []
    for name, fn in ROUTER_CHECKS.items():
        if not_applicable(fn, router) is None:
            fn(router, ctx)
            ran.append(name)
    return ran
