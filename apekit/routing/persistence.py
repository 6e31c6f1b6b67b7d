"""Saving and loading a whole ensemble in one format.

An ensemble is stored as its *spec* (the experts' and router's registry names and plain
configurations, in APE order) plus ``APE.state_dict()``; it is rebuilt through the plugin
registry and read with ``weights_only=True``. Two files carry it:

- ``save_ape`` files: ``{"format": "apekit-ape/2", "spec", "state_dict"}``;
- training checkpoints of :func:`apekit.training.fit_ape` (``last.ckpt``, ``epoch=NNN.ckpt``):
  the spec in ``checkpoint["apekit"]`` (format ``apekit-lightning/1``), the weights under
  ``checkpoint["state_dict"]`` with the module's ``ape.`` prefix.

:func:`load_ape` reads both, and the earlier ``apekit-ape/1`` layout (per-expert state dicts).
Routers whose configuration holds other models (the bootstrap router's members) cannot be
stored by spec: save their members with :func:`apekit.serialization.save_expert`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Union

import numpy as np
import torch

from apekit.errors import CheckpointError
from apekit.routing.ensemble import APE
from apekit.serialization import atomic_save, safe_load

APE_FORMAT = "apekit-ape/2"
LEGACY_APE_FORMAT = "apekit-ape/1"
TRAINING_FORMAT = "apekit-lightning/1"
#: Formats :func:`load_ape` reads.
READABLE_FORMATS = (APE_FORMAT, LEGACY_APE_FORMAT, TRAINING_FORMAT)


def plain(x: Any, where: str = "config") -> Any:
    """``x`` as plain Python containers/scalars (what ``weights_only=True`` unpickles)."""
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    if isinstance(x, (np.ndarray, torch.Tensor)):
        return (x.detach().cpu() if isinstance(x, torch.Tensor) else x).tolist()
    if isinstance(x, (list, tuple)):
        return [plain(v, where) for v in x]
    if isinstance(x, dict):
        return {str(k): plain(v, f"{where}.{k}") for k, v in x.items()}
    raise TypeError(f"{where}: {type(x).__name__} cannot be stored in a weights-only checkpoint")


def ape_spec(ape: APE) -> Dict[str, Any]:
    """Registry names and configurations of an ensemble's experts (in APE order) and router."""
    experts = list(ape.deep_experts) + list(ape.rule_experts)
    return {
        "experts": [{"name": e.name, "config": plain(dict(e.get_config()), f"expert {e.name}")} for e in experts],
        "router": {"name": ape.router.name, "config": plain(ape.router.get_config(), f"router {ape.router.name}")},
    }


def ape_from_spec(spec: Dict[str, Any], *, source: str = "<memory>") -> APE:
    """Rebuild an (untrained) ensemble from :func:`ape_spec` through the plugin registry."""
    from apekit.registry import create_expert, create_router

    try:
        experts = [create_expert(e["name"], **e["config"]) for e in spec["experts"]]
        router = create_router(spec["router"]["name"], **spec["router"]["config"])
    except Exception as err:  # noqa: BLE001 - registry/plugins raise many kinds
        raise CheckpointError(f"{source}: cannot rebuild the ensemble from its configuration: "
                              f"{type(err).__name__}: {err}") from err
    return APE(experts, router)


def ape_state(ape: APE) -> Dict[str, Any]:
    """The ``save_ape`` payload: format, spec, weights (plain containers and tensors only)."""
    return {"format": APE_FORMAT, "spec": ape_spec(ape), "state_dict": ape.state_dict()}


def save_ape(ape: APE, path: Union[str, Path]) -> Path:
    """Save an ensemble (experts, router, weights) atomically."""
    return atomic_save(ape_state(ape), path)


def _spec_and_weights(payload: Any, source: str):
    fmt = payload.get("format") if isinstance(payload, dict) else None
    training = payload.get("apekit") if isinstance(payload, dict) else None
    found = training.get("format") if isinstance(training, dict) else fmt
    try:
        if fmt == APE_FORMAT:
            return payload["spec"], payload["state_dict"]
        if isinstance(training, dict) and training.get("format") == TRAINING_FORMAT:
            weights = {k[len("ape."):]: v for k, v in payload["state_dict"].items() if k.startswith("ape.")}
            return training["spec"], weights
        if fmt == LEGACY_APE_FORMAT:
            experts = payload["deep_experts"] + payload["rule_experts"]
            spec = {"experts": [{"name": e["name"], "config": e["config"]} for e in experts],
                    "router": {"name": payload["router"]["name"], "config": payload["router"]["config"]}}
            weights = {f"deep_experts.{i}.{k}": v for i, e in enumerate(payload["deep_experts"])
                       for k, v in e["state_dict"].items()}
            weights.update({f"router.{k}": v for k, v in payload["router"]["state_dict"].items()})
            return spec, weights
    except (KeyError, TypeError, AttributeError) as err:  # a missing or mistyped field
        raise CheckpointError(f"{source}: malformed {found} checkpoint: {type(err).__name__}: {err}") from err
    raise CheckpointError(f"{source} is not an apekit ensemble checkpoint: format {found!r}, "
                          f"readable formats {list(READABLE_FORMATS)}")


def load_ape(path: Union[str, Path]) -> APE:
    """Rebuild an ensemble saved by :func:`save_ape` or a training checkpoint of
    :func:`apekit.training.fit_ape` (``weights_only=True``), in eval mode."""
    payload = safe_load(path)
    spec, weights = _spec_and_weights(payload, str(path))
    ape = ape_from_spec(spec, source=str(path))
    try:
        ape.load_state_dict(weights)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not match the ensemble {[e['name'] for e in spec['experts']]}: "
                              f"{err}") from err
    return ape.eval()
