"""Every registered expert passes apekit.testing.check_expert (generated from the registry)."""

from __future__ import annotations

import pytest
import torch

import apekit
from apekit.testing.checks import EXPERT_CHECKS, not_applicable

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
    reason = not_applicable(EXPERT_CHECKS[check], experts[name])
    if reason:
        pytest.skip(reason)
    EXPERT_CHECKS[check](experts[name])


@pytest.mark.parametrize("name", apekit.list_experts())
def test_every_expert_takes_the_batch_geometry(name):
    """``create_expert(name, geometry=BatchGeometry.from_builder(builder))`` (what the bench calls)
    builds every registered expert for that geometry; the geometry survives its config."""
    from apekit.data.config import builder_config
    from apekit.data.geometry import BatchGeometry, expert_past_len
    from apekit.testing.batches import random_batch

    torch.set_num_threads(1)
    builder = builder_config("small")
    g = BatchGeometry.from_builder(builder)
    torch.manual_seed(0)
    sizes = {k: v for k, v in SMALL.get(name, {}).items() if k != "future_len"}  # the horizon: the geometry's
    expert = apekit.create_expert(name, geometry=g, **sizes)
    config = expert.get_config()
    assert config["geometry"] == g.to_dict() and BatchGeometry(**config["geometry"]) == g
    assert expert.future_len == builder.future_len
    if expert_past_len(expert) is not None:
        assert expert_past_len(expert) == builder.past_len
    assert apekit.create_expert(name, **config).get_config() == config
    tiny = g.replace(max_num_agents=4, max_num_roads=6, future_len=20)
    torch.manual_seed(0)
    small = apekit.create_expert(name, geometry=tiny, **SMALL.get(name, {}))
    b = random_batch(2, seed=0, geometry=tiny)
    if isinstance(small, torch.nn.Module):
        small.eval()
    with torch.no_grad():
        p = small.predict(b)
    assert p.trajectories.shape[:1] == (2,) and p.trajectories.shape[2:] == (20, 2)
