"""``apekit.modes.evaluation_mode``: eval inside the block, the previous mode after; a tree
already in eval mode is not walked (the batch-1 latency fast path)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from apekit.modes import evaluation_mode


class CountingTrain(nn.Module):
    """A module that counts its ``train()`` calls (``eval()`` is ``train(False)``)."""

    def __init__(self) -> None:
        super().__init__()
        self.inner = nn.Sequential(nn.Linear(2, 2), nn.Dropout(0.5))
        self.calls = 0

    def train(self, mode: bool = True):
        self.calls += 1
        return super().train(mode)


def test_training_module_is_evaluated_inside_and_restored_after():
    m = CountingTrain().train()
    with evaluation_mode(m):
        assert not any(x.training for x in m.modules())
    assert all(x.training for x in m.modules())


def test_mode_is_restored_when_the_block_raises():
    m = CountingTrain().train()
    with pytest.raises(RuntimeError, match="boom"):
        with evaluation_mode(m):
            raise RuntimeError("boom")
    assert all(x.training for x in m.modules())


def test_a_tree_already_in_eval_mode_is_left_alone():
    m = CountingTrain().eval()
    m.calls = 0
    with evaluation_mode(m) as same:
        assert same is m
        assert not any(x.training for x in m.modules())
    assert m.calls == 0, "eval()/train() must not walk a tree that is already in eval mode"
    assert not any(x.training for x in m.modules())


def test_a_training_submodule_under_an_eval_parent_is_evaluated():
    m = CountingTrain().eval()
    m.inner[1].train()  # one dropout left in training mode
    x = torch.ones(64, 2)
    with evaluation_mode(m):
        assert not m.inner[1].training
        assert torch.equal(m.inner(x), m.inner(x))  # deterministic: dropout off
    assert m.calls >= 1


def test_predict_of_an_expert_in_eval_mode_gives_the_same_output():
    import apekit
    from apekit.testing import random_batch

    torch.manual_seed(0)
    mtr = apekit.create_expert("mtr", variant="small", future_len=80, num_input_attr_agent=29)
    batch = random_batch(2, num_agents=8, past_len=11, future_len=80, num_roads=16, num_points=20, seed=0)
    a = mtr.train().predict(batch)  # slow path: switched to eval and back
    assert mtr.training
    b = mtr.eval().predict(batch)  # fast path: left alone
    assert not mtr.training
    assert torch.equal(a.trajectories, b.trajectories) and torch.equal(a.probabilities, b.probabilities)


def test_an_empty_child_slot_is_skipped():
    m = nn.Module()
    m.register_module("absent", None)
    m.child = nn.Linear(2, 2)
    m.eval()
    with evaluation_mode(m):
        assert not m.child.training
    m.child.train()
    with evaluation_mode(m):
        assert not m.child.training
    assert not m.training and m.child.training  # each module back in its own mode


def test_a_frozen_submodule_under_a_training_parent_stays_frozen():
    m = CountingTrain().train()
    m.inner[1].eval()  # e.g. a frozen dropout / batch norm while the rest trains
    with evaluation_mode(m):
        assert not any(x.training for x in m.modules())
    assert m.training and m.inner.training and m.inner[0].training
    assert not m.inner[1].training, "a submodule kept in eval before the block must stay in eval"
