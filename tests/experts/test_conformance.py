"""Every registered expert passes apekit.testing.check_expert (generated from the registry)."""

from __future__ import annotations

import pytest
import torch

import apekit
from apekit.testing.checks import EXPERT_CHECKS

# Deep experts are built in their small variant with a short horizon to keep CI fast.
SMALL = {"mtr": {"variant": "small", "future_len": 20}, "wayformer": {"variant": "small", "future_len": 20}}


def _make(name):
    torch.manual_seed(0)
    return apekit.create_expert(name, **SMALL.get(name, {"future_len": 20}))


@pytest.fixture(scope="module")
def experts():
    return {}


@pytest.mark.parametrize("check", list(EXPERT_CHECKS))
@pytest.mark.parametrize("name", apekit.list_experts())
def test_expert_conformance(name, check, experts):
    torch.set_num_threads(1)
    if name not in experts:
        experts[name] = _make(name)
    EXPERT_CHECKS[check](experts[name])
