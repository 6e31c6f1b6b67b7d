"""The ensemble (:mod:`apekit.routing.ensemble`): which experts an APE accepts, which deep
prediction it hands back, and the routed shares, with stand-in experts small enough that each
test runs in well under a second."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import apekit
from apekit.interfaces import DeepExpert, Prediction, SceneFeatures
from apekit.routing import stack_candidates
from apekit.routing.ensemble import APE, APEOutput
from apekit.testing import random_batch

F = 6  # future steps of every batch here


class _OffsetExpert(DeepExpert):
    """A deep expert whose one mode moves ``offset`` metres along x per step ([B, 1, F, 2])."""

    num_modes = 1
    future_len = F
    embedding_dim = 2

    def __init__(self, name: str, offset: float) -> None:
        super().__init__()
        self.name = name
        self.offset = nn.Parameter(torch.tensor(float(offset)))

    def encode(self, batch):
        B = batch["input_dict"]["obj_trajs"].shape[0]
        return SceneFeatures(center=torch.zeros(B, 2) + self.offset)

    def decode(self, features, batch):
        B = features.center.shape[0]
        t = torch.arange(1, F + 1, dtype=torch.float32)
        traj = torch.zeros(B, 1, F, 2)
        traj = traj + torch.stack([t * self.offset, 0.0 * t], dim=-1)[None, None]
        return Prediction(traj, torch.ones(B, 1), expert=self.name)

    def loss(self, batch, prediction):
        return {"loss": prediction.trajectories.sum() * 0.0}


def _batch(B: int = 4):
    return random_batch(B, past_len=5, future_len=F, seed=1)


def _oracle():
    return apekit.create_router("oracle")


def test_an_ape_needs_two_experts_and_takes_more():
    cv = apekit.create_expert("constvel", future_len=F)
    with pytest.raises(ValueError, match="at least 2 experts"):
        APE([cv], _oracle())
    three = APE([_OffsetExpert("a", 1.0), _OffsetExpert("b", 2.0), cv], _oracle())
    assert three.expert_names == ("a", "b", "constvel")


def test_an_ape_refuses_two_experts_of_one_name():
    with pytest.raises(ValueError, match="unique"):
        APE([_OffsetExpert("same", 1.0), _OffsetExpert("same", 2.0),
             apekit.create_expert("constvel", future_len=F)], _oracle())


def test_propose_hands_back_the_primary_deep_experts_prediction():
    first, second = _OffsetExpert("first", 1.0), _OffsetExpert("second", 3.0)
    ape = APE([first, second, apekit.create_expert("constvel", future_len=F)], _oracle())
    features, deep_pred, cands = ape.propose(_batch())
    assert deep_pred.expert == "first" and ape.primary is first
    assert torch.allclose(deep_pred.trajectories[:, 0, -1, 0], torch.full((4,), 1.0 * F))
    assert torch.allclose(features.center, torch.ones(4, 2))
    assert cands.names == ("first", "second", "constvel")


def _output(choice):
    a = Prediction(torch.zeros(len(choice), 1, F, 2), torch.ones(len(choice), 1), expert="a")
    b = Prediction(torch.ones(len(choice), 1, F, 2), torch.ones(len(choice), 1), expert="b")
    cands = stack_candidates([a, b])
    choice = torch.tensor(choice, dtype=torch.long)
    return APEOutput(a, choice, torch.zeros(len(choice), 2), cands, None, None)


def test_share_routed_is_the_fraction_of_samples_per_expert():
    assert _output([0, 1, 1, 1]).share_routed() == pytest.approx({"a": 0.25, "b": 0.75})
    assert _output([1]).share_routed() == {"a": 0.0, "b": 1.0}


def test_share_routed_of_an_empty_batch_is_zero_for_every_expert():
    assert _output([]).share_routed() == {"a": 0.0, "b": 0.0}


def test_stacked_candidates_pad_with_the_last_mode_at_probability_zero_in_the_widest_dtype():
    g = torch.Generator().manual_seed(0)
    deep = Prediction(torch.randn(3, 6, F, 2, generator=g), torch.softmax(torch.randn(3, 6, generator=g), -1),
                      expert="deep")
    rule = Prediction(torch.randn(3, 1, F, 2, generator=g, dtype=torch.float64), torch.ones(3, 1, dtype=torch.float64),
                      expert="rule")
    c = stack_candidates([deep, rule])
    assert c.names == ("deep", "rule") and c.trajectories.dtype == torch.float64
    assert c.trajectories.shape == (3, 2, 6, F, 2) and c.probabilities.shape == (3, 2, 6)
    # the rule written out: the expert's own modes, then its last mode repeated with probability 0
    assert torch.equal(c.trajectories[:, 0], deep.trajectories.double())
    assert torch.equal(c.trajectories[:, 1], rule.trajectories.expand(-1, 6, -1, -1))
    assert torch.equal(c.probabilities[:, 0], deep.probabilities.double())
    assert torch.equal(c.probabilities[:, 1], torch.tensor([[1.0, 0, 0, 0, 0, 0]] * 3, dtype=torch.float64))
    assert stack_candidates([deep, rule], num_modes=8).trajectories.shape == (3, 2, 8, F, 2)
    with pytest.raises(ValueError, match="padding target"):
        stack_candidates([deep, rule], num_modes=4)
    short = Prediction(torch.zeros(2, 1, F, 2), torch.ones(2, 1), expert="short")
    with pytest.raises(ValueError, match="short.*share B"):
        stack_candidates([deep, short])
    with pytest.raises(ValueError, match="horizon"):
        stack_candidates([deep, Prediction(torch.zeros(3, 1, F + 1, 2), torch.ones(3, 1), expert="long")])
