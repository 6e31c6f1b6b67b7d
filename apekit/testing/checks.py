"""Conformance checks every registered expert must pass (scikit-learn's ``check_estimator``
habit). Each check is a named function ``check_<name>(expert, **ctx)`` that raises
``AssertionError`` with a message naming the expert and the check.

``check_expert(expert)`` runs them all and returns the names that passed; tests parametrize
over :func:`apekit.registry.list_experts` so every plugin, built-in or third-party, is checked.
"""

from __future__ import annotations

import io
import math
from typing import Callable, Dict, List, Optional

import torch

from apekit.data.layout import WORLD
from apekit.data.geometry import expert_past_len
from apekit.interfaces import DeepExpert, Expert, Prediction
from apekit.testing.batches import mask_to_centre_agent_only, random_batch


def _batch(expert: Expert, B: int = 3, seed: int = 0, **kw):
    """A random batch with the expert's horizon F and history T (from its config, through
    :func:`apekit.data.layout.expert_past_len`; 11 when it has none) and small N, R, P."""
    F = int(getattr(expert, "future_len", None) or expert.config.get("future_len", 60))
    past = expert_past_len(expert)
    kw.setdefault("past_len", 11 if past is None else past)
    return random_batch(B, future_len=F, seed=seed, **kw)


def _predict(expert: Expert, batch) -> Prediction:
    if isinstance(expert, DeepExpert):
        expert.eval()
        with torch.no_grad():
            return expert(batch)
    return expert.predict(batch)


def applies_when(predicate: Callable[[object], bool], reason: str):
    """Mark a check as applying only where ``predicate(obj)``; elsewhere
    :func:`not_applicable` gives ``reason`` (tests skip it saying so; the runners leave it out)."""

    def mark(fn):
        fn.applies = predicate
        fn.not_applicable_reason = reason
        return fn

    return mark


def not_applicable(check: Callable, obj: object) -> Optional[str]:
    """Why ``check`` does not apply to ``obj`` (None: it applies)."""
    applies = getattr(check, "applies", None)
    if applies is None or applies(obj):
        return None
    return f"not applicable to {type(obj).__name__} ({getattr(obj, 'name', '?')}): {check.not_applicable_reason}"


def _is_deep(expert: object) -> bool:
    return isinstance(expert, DeepExpert)


def _fail(expert: Expert, check: str, msg: str) -> None:
    raise AssertionError(f"{type(expert).__name__} ({getattr(expert, 'name', '?')}) failed {check}: {msg}")


def check_output_shapes(expert: Expert) -> None:
    """Trajectories ``[B, K, F, 2]`` float32, probabilities ``[B, K]``, gmm ``[B, K, F, 5]``."""
    b = _batch(expert)
    p = _predict(expert, b)
    B = b["batch_size"]
    if not isinstance(p, Prediction):
        _fail(expert, "output_shapes", f"predict returned {type(p).__name__}, not Prediction")
    t = p.trajectories
    if t.dim() != 4 or t.shape[0] != B or t.shape[3] != 2:
        _fail(expert, "output_shapes", f"trajectories shape {tuple(t.shape)}, expected [B={B}, K, F, 2]")
    if t.dtype != torch.float32 or p.probabilities.dtype != torch.float32:
        _fail(expert, "output_shapes", "trajectories and probabilities must be float32")
    if tuple(p.probabilities.shape) != (B, t.shape[1]):
        _fail(expert, "output_shapes", f"probabilities shape {tuple(p.probabilities.shape)} != [B, K]")
    if p.gmm is not None and tuple(p.gmm.shape) != tuple(t.shape[:3]) + (5,):
        _fail(expert, "output_shapes", f"gmm shape {tuple(p.gmm.shape)} != [B, K, F, 5]")
    if not p.expert:
        _fail(expert, "output_shapes", "Prediction.expert is empty")


def check_probabilities_normalised(expert: Expert) -> None:
    """Every row of ``probabilities`` is in [0, 1] and sums to 1."""
    p = _predict(expert, _batch(expert, seed=1))
    probs = p.probabilities
    if (probs < -1e-6).any() or (probs > 1 + 1e-6).any():
        _fail(expert, "probabilities_normalised", "probabilities outside [0, 1]")
    if not torch.allclose(probs.sum(dim=1), torch.ones(probs.shape[0]), atol=1e-4):
        _fail(expert, "probabilities_normalised", f"row sums {probs.sum(dim=1).tolist()}")


def check_no_nan_on_masked_inputs(expert: Expert) -> None:
    """No NaN/inf when almost everything is masked: no map, only the centre agent, one step."""
    b = mask_to_centre_agent_only(_batch(expert, seed=2))
    p = _predict(expert, b)
    for name in ("trajectories", "probabilities", "gmm"):
        v = getattr(p, name)
        if v is not None and not torch.isfinite(v).all():
            _fail(expert, "no_nan_on_masked_inputs", f"non-finite {name}")


def check_batch_size_invariance(expert: Expert) -> None:
    """Sample i's prediction does not depend on the other samples of its batch."""
    b = _batch(expert, B=4, seed=3)
    full = _predict(expert, b)
    d = b["input_dict"]
    one = {"batch_size": 1, "input_dict": {k: (v[1:2] if isinstance(v, torch.Tensor) else v[1:2]) for k, v in d.items()}}
    single = _predict(expert, one)
    if not torch.allclose(full.trajectories[1:2], single.trajectories, atol=1e-4, rtol=1e-4):
        err = (full.trajectories[1:2] - single.trajectories).abs().max().item()
        _fail(expert, "batch_size_invariance", f"sample 1 differs by {err:.3g} m between B=4 and B=1")


def check_rigid_motion_consistency(expert: Expert) -> None:
    """The output lives in the agent-centric frame: moving the *world* (``center_objects_world``,
    ``map_center``, raw source track) leaves the prediction unchanged."""
    b = _batch(expert, B=2, seed=4)
    p0 = _predict(expert, b)
    d = b["input_dict"]
    d["center_objects_world"] = d["center_objects_world"].clone()
    d["center_objects_world"][:, WORLD.x] += 1234.5
    d["center_objects_world"][:, WORLD.y] -= 321.0
    d["center_objects_world"][:, WORLD.heading] += 0.7
    d["map_center"] = d["map_center"] + 100.0
    d["center_gt_trajs_src"] = d["center_gt_trajs_src"] + 50.0
    p1 = _predict(expert, b)
    if not torch.allclose(p0.trajectories, p1.trajectories, atol=1e-4):
        _fail(expert, "rigid_motion_consistency", "prediction changed when only world-frame fields moved")


@applies_when(_is_deep, "a rule expert has no weights to save")
def check_save_load_round_trip(expert: Expert) -> None:
    """Deep experts: weights + config through ``torch.save``/``torch.load(weights_only=True)``
    rebuild an identical model through the registry."""
    if not isinstance(expert, DeepExpert):
        return
    from apekit.serialization import expert_from_state, expert_state

    buf = io.BytesIO()
    torch.save(expert_state(expert), buf)
    buf.seek(0)
    payload = torch.load(buf, weights_only=True)
    clone = expert_from_state(payload)
    b = _batch(expert, seed=5)
    a, c = _predict(expert, b), _predict(clone, b)
    if not torch.allclose(a.trajectories, c.trajectories, atol=1e-5):
        _fail(expert, "save_load_round_trip", "reloaded expert predicts differently")


@applies_when(_is_deep, "a rule expert has no parameters")
def check_gradients_reach_every_parameter(expert: Expert) -> None:
    """Deep experts: one loss.backward() gives every parameter a finite gradient."""
    if not isinstance(expert, DeepExpert):
        return
    expert.train()
    expert.zero_grad(set_to_none=True)
    b = _batch(expert, B=4, seed=6)
    losses = expert.loss(b, expert(b))
    loss = losses["loss"]
    if loss.dim() != 0 or not math.isfinite(loss.item()):
        _fail(expert, "gradients_reach_every_parameter", f"loss is not a finite scalar: {loss}")
    loss.backward()
    missing = [n for n, p in expert.named_parameters() if p.requires_grad and (p.grad is None)]
    if missing:
        _fail(expert, "gradients_reach_every_parameter", f"no gradient for {missing[:5]}")
    bad = [n for n, p in expert.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    if bad:
        _fail(expert, "gradients_reach_every_parameter", f"non-finite gradient for {bad[:5]}")
    expert.zero_grad(set_to_none=True)
    expert.eval()


EXPERT_CHECKS: Dict[str, Callable[[Expert], None]] = {
    "output_shapes": check_output_shapes,
    "probabilities_normalised": check_probabilities_normalised,
    "no_nan_on_masked_inputs": check_no_nan_on_masked_inputs,
    "batch_size_invariance": check_batch_size_invariance,
    "rigid_motion_consistency": check_rigid_motion_consistency,
    "save_load_round_trip": check_save_load_round_trip,
    "gradients_reach_every_parameter": check_gradients_reach_every_parameter,
}


def check_expert(expert: Expert) -> List[str]:
    """Run every check in :data:`EXPERT_CHECKS` that applies to ``expert``; return their names
    (raises on the first failure)."""
    torch.manual_seed(0)
    ran = []
    for name, fn in EXPERT_CHECKS.items():
        if not_applicable(fn, expert) is None:
            fn(expert)
            ran.append(name)
    return ran
