"""Atomic, safely loadable files (torch checkpoints).

- :func:`atomic_save`: ``torch.save`` into a temporary file in the target's directory, fsync,
  then ``os.replace``: a crash leaves the old checkpoint or the new one, never half of one.
- :func:`safe_load`: ``torch.load(..., weights_only=True)`` (only tensors and plain
  containers/scalars are unpickled); errors name the file.
- :func:`save_expert` / :func:`load_expert`: a deep expert's weights with its registry name and
  configuration, rebuilt through :func:`apekit.registry.create_expert`. Whole ensembles:
  :mod:`apekit.routing.persistence`.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Dict, Union

import torch

from apekit.errors import CheckpointError

EXPERT_FORMAT = "apekit-expert/1"


def atomic_save(obj: Any, path: Union[str, Path]) -> Path:
    """Write ``obj`` with ``torch.save`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def safe_load(path: Union[str, Path], map_location: Union[str, torch.device] = "cpu") -> Any:
    """``torch.load`` with ``weights_only=True``; unreadable or unsafe files raise CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds here
        raise CheckpointError(f"cannot load checkpoint {path} safely: {type(err).__name__}: {err}") from err


def expert_state(expert) -> Dict[str, Any]:
    """The checkpoint payload of a deep expert: format, registry name, config, weights."""
    return {"format": EXPERT_FORMAT, "name": expert.name, "config": dict(expert.config),
            "state_dict": expert.state_dict()}


def save_expert(expert, path: Union[str, Path]) -> Path:
    """Save a deep expert's weights and configuration atomically."""
    return atomic_save(expert_state(expert), path)


def expert_from_state(payload: Dict[str, Any], *, source: str = "<memory>"):
    """Rebuild an expert from :func:`expert_state`'s payload."""
    from apekit.registry import create_expert

    if not isinstance(payload, dict) or payload.get("format") != EXPERT_FORMAT:
        raise CheckpointError(f"{source} is not an apekit expert checkpoint ({EXPERT_FORMAT})")
    try:
        weights = payload["state_dict"]
        expert = create_expert(payload["name"], **payload["config"])
    except Exception as err:  # noqa: BLE001 - a missing field; registry/plugins raise many kinds
        raise CheckpointError(f"{source}: cannot rebuild the expert from its checkpoint: "
                              f"{type(err).__name__}: {err}") from err
    try:
        expert.load_state_dict(weights)
    except RuntimeError as err:
        raise CheckpointError(f"{source}: weights do not match expert {payload['name']!r}: {err}") from err
    return expert


def load_expert(path: Union[str, Path]):
    """Load a checkpoint written by :func:`save_expert` (``weights_only=True``)."""
    return expert_from_state(safe_load(path), source=str(path))
