"""The one optimiser apekit trains with: :func:`adamw`.

Every AdamW of Algorithm 1 — the deep experts' and the router's, in
:class:`apekit.training.APELightningModule`, :class:`apekit.routing.concurrent.RouterTrainer` and
so in ``apekit.wrap`` and ``apekit bench`` — is built here, so that they all run the same update.

PyTorch's default (``foreach=None``) is the per-tensor for-loop implementation for CPU tensors.
The multi-tensor one (``foreach=True``) applies the same per-element operations in the same
order, so its updates are bit-identical (``tests/test_optim.py``), with one Python dispatch per
operation for all tensors instead of one per tensor — but it holds model-sized temporaries. So
:func:`adamw` asks for it where the parameters are small (at most :data:`FOREACH_MAX_ELEMENTS`
elements in all), where dispatch is the cost, and leaves PyTorch's default above that (on CUDA
that default is the multi-tensor implementation anyway). ``python benchmarks/bench_optim.py
--forced-foreach``, one CPU thread: 0.647x the for-loop's step time on the small MTR (212
tensors, 0.52 M parameters), 0.871x on the learned router (21 tensors, 0.55 M); forced on the
paper MTR (516 tensors, 48.6 M, above the threshold) 1.170x — README, "Throughput".
"""

from __future__ import annotations

from typing import Iterable, Optional

import torch

#: Total parameter elements up to which :func:`adamw` uses the multi-tensor implementation.
FOREACH_MAX_ELEMENTS = 1 << 22


def use_foreach(params: Iterable[torch.Tensor]) -> Optional[bool]:
    """``True`` where the parameters hold at most :data:`FOREACH_MAX_ELEMENTS` elements in all,
    else ``None`` (PyTorch's default)."""
    return True if sum(p.numel() for p in params) <= FOREACH_MAX_ELEMENTS else None


def adamw(params: Iterable[torch.Tensor], *, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """``torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, foreach=use_foreach(params))``.

    Args:
        params: the parameter tensors (one group).
        lr: learning rate.
        weight_decay: decoupled weight decay.
    """
    params = list(params)
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, foreach=use_foreach(params))
