"""A module's train/eval mode for the length of a block."""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch


def _any_training(module: torch.nn.Module) -> bool:
    """Whether ``module`` or any of its submodules is in training mode (an explicit walk over
    ``_modules``: ~4x faster than ``module.modules()``'s nested generators on a 200-module APE)."""
    stack = [module]
    while stack:
        m = stack.pop()
        if m is None:  # a registered-but-empty child slot
            continue
        if m.training:
            return True
        stack.extend(m._modules.values())
    return False


@contextlib.contextmanager
def evaluation_mode(module: torch.nn.Module) -> Iterator[torch.nn.Module]:
    """``module.eval()`` inside the block, its previous mode restored after (also on error).

    A module whose whole tree is already in eval mode (the usual case at inference) is left
    alone: ``eval()`` / ``train()`` walk every submodule through ``nn.Module.__setattr__``, which
    at batch 1 costs a few percent of a small model's latency.
    """
    if not _any_training(module):
        yield module
        return
    was_training = module.training
    module.eval()
    try:
        yield module
    finally:
        module.train(was_training)
