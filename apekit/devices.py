"""Where tensors live: the device of a model and a batch moved to it (evaluation, pictures and
anything else that runs a trained APE outside Lightning, which moves training batches itself)."""

from __future__ import annotations

from typing import Any, Mapping

import torch


def module_device(module: Any) -> torch.device:
    """The device of ``module``'s first parameter or buffer (CPU when it has none, e.g. an APE
    of rule experts only)."""
    for tensor in _tensors(module):
        return tensor.device
    return torch.device("cpu")


def _tensors(module: Any):
    if isinstance(module, torch.nn.Module):
        yield from module.parameters()
        yield from module.buffers()


def move_batch(batch: Mapping[str, Any], device: torch.device) -> Mapping[str, Any]:
    """``batch`` with every tensor of its ``input_dict`` on ``device`` (a new dict; other values
    as they are). A no-op copy when they already are there."""
    d = batch["input_dict"]
    moved = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in d.items()}
    return {**batch, "input_dict": moved}
