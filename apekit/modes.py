"""A module's train/eval mode for the length of a block."""

from __future__ import annotations

import contextlib
from typing import Iterator, List, Tuple

import torch


def _modes(module: torch.nn.Module) -> List[Tuple[torch.nn.Module, bool]]:
    """``(submodule, training)`` of ``module`` and every submodule, each parent before its
    descendants (an explicit walk over ``_modules``: ~4x faster than ``module.modules()``'s
    nested generators on a 200-module APE)."""
    out = []
    stack = [module]
    while stack:
        m = stack.pop()
        if m is None:  # a registered-but-empty child slot
            continue
        out.append((m, m.training))
        stack.extend(m._modules.values())
    return out


@contextlib.contextmanager
def evaluation_mode(module: torch.nn.Module) -> Iterator[torch.nn.Module]:
    """``module.eval()`` inside the block; after it (also on error) every submodule is back in
    its own previous mode — a frozen submodule kept in eval under a training parent stays in
    eval (a plain ``module.train(mode)`` would switch it to training).

    A module whose whole tree is already in eval mode (the usual case at inference) is left
    alone: ``eval()`` / ``train()`` walk every submodule through ``nn.Module.__setattr__``, which
    at batch 1 costs a few percent of a small model's latency.
    """
    modes = _modes(module)
    if not any(training for _, training in modes):
        yield module
        return
    module.eval()
    try:
        yield module
    finally:
        # parents first (the module itself is modes[0]): a parent's train() resets its children
        for m, training in modes:
            if m.training != training:
                m.train(training)
