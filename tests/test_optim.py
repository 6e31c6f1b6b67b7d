"""apekit's one AdamW (:func:`apekit.optim.adamw`): multi-tensor, and bit-identical to PyTorch's
default (per-tensor) AdamW on the CPU, which is why every trained number stays the same."""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import pytest
import torch

import apekit
from apekit.optim import FOREACH_MAX_ELEMENTS, adamw
from apekit.routing.concurrent import router_optimizer
from apekit.routing.config import TrainingConfig
from apekit.training.lightning_module import APELightningModule

sys.path.insert(0, str(Path(__file__).resolve().parent / "training"))
from _resume_script import tiny_ape  # noqa: E402


def test_adamw_is_multi_tensor_for_small_parameters_and_the_default_above():
    small = (torch.nn.Parameter(torch.zeros(3)) for _ in range(2))  # a generator is consumed once
    opt = adamw(small, lr=1e-3, weight_decay=0.01)
    assert isinstance(opt, torch.optim.AdamW)
    group = opt.param_groups[0]
    assert group["foreach"] is True and group["lr"] == 1e-3 and group["weight_decay"] == 0.01
    assert len(group["params"]) == 2
    at_limit = [torch.nn.Parameter(torch.zeros(FOREACH_MAX_ELEMENTS))]
    assert adamw(at_limit, lr=1e-3, weight_decay=0.0).param_groups[0]["foreach"] is True
    above = [torch.nn.Parameter(torch.zeros(FOREACH_MAX_ELEMENTS)), torch.nn.Parameter(torch.zeros(1))]
    assert adamw(above, lr=1e-3, weight_decay=0.0).param_groups[0]["foreach"] is None


@pytest.mark.parametrize("weight_decay", [0.0, 0.01])
def test_updates_are_bit_identical_to_the_default_adamw(weight_decay):
    torch.manual_seed(0)
    model = apekit.create_expert("mtr", variant="small", future_len=12)
    ours, theirs = copy.deepcopy(model), copy.deepcopy(model)
    opt_ours = adamw(ours.parameters(), lr=1e-2, weight_decay=weight_decay)
    opt_theirs = torch.optim.AdamW(theirs.parameters(), lr=1e-2, weight_decay=weight_decay)  # foreach=None
    assert opt_ours.param_groups[0]["foreach"] is True and opt_theirs.param_groups[0]["foreach"] is None
    g = torch.Generator().manual_seed(1)
    for _ in range(6):
        for a, b in zip(ours.parameters(), theirs.parameters()):
            grad = torch.randn(a.shape, generator=g)
            a.grad, b.grad = grad.clone(), grad.clone()
        opt_ours.step()
        opt_theirs.step()
    moved = [not torch.equal(a, b) for a, b in zip(ours.parameters(), model.parameters())]
    assert all(moved)  # every tensor was updated ...
    for (name, a), b in zip(ours.named_parameters(), theirs.parameters()):
        assert torch.equal(a, b), name  # ... to exactly the same values


def test_training_builds_every_optimiser_with_it():
    module = APELightningModule(tiny_ape(seed=0), TrainingConfig())
    optimisers = [entry["optimizer"] for entry in module.configure_optimizers()]
    assert len(optimisers) == 2 and all(o.param_groups[0]["foreach"] is True for o in optimisers)
    router = apekit.create_router("learned", embedding_dim=4, future_len=6, num_modes=2, width=8)
    assert router_optimizer(router, TrainingConfig()).param_groups[0]["foreach"] is True  # wrap's, RouterTrainer's
