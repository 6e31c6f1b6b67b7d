"""The oracle router (per-sample best candidate) and the bootstrapped-variance router."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

import apekit
from apekit.routing.ensemble import APE
from apekit.errors import InvalidValueError, MissingFieldError
from apekit.interfaces import Prediction
from apekit.registry import Registry
from apekit.routing import Candidates, candidate_min_ade, oracle_choice
from apekit.testing.batches import random_batch
from apekit_plugins import bootstrap_router, oracle_router
from apekit_plugins.bootstrap_router import (BootstrapRouter, NotFittedError, create_bootstrap_members,
                                             create_bootstrap_router, member_summary, prediction_variance)
from apekit_plugins.oracle_router import OracleRouter

F = 12
TINY_MTR = dict(variant="small", d_model=32, num_encoder_layers=1, num_decoder_layers=1, num_intention_points=16,
                future_len=F, num_input_attr_agent=18 + 11)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _batch(B=4, seed=0):
    return random_batch(B, past_len=11, future_len=F, seed=seed)


# ---------------------------------------------------------------------------------- oracle
def _gt_batch(gt, valid=None):
    """A random batch whose ground truth is ``gt`` [B, F, 2]."""
    b = _batch(gt.shape[0])
    d = b["input_dict"]
    d["center_gt_trajs"] = torch.cat([gt, torch.zeros_like(gt)], dim=-1)
    d["center_gt_trajs_mask"] = torch.ones(gt.shape[:2], dtype=torch.bool) if valid is None else valid
    return b


def _offset_candidates(gt, offsets):
    """Candidates that are the ground truth shifted by ``offsets`` [B, E] metres in y (K = 2:
    the shifted mode and a mode 50 m away)."""
    B, E = offsets.shape
    good = gt[:, None].expand(B, E, F, 2).clone()
    good[..., 1] += offsets[..., None]
    far = good + 50.0
    traj = torch.stack([far, good], dim=2)  # [B, E, 2, F, 2]
    probs = torch.tensor([0.7, 0.3]).expand(B, E, 2).clone()
    return Candidates(traj, probs, tuple(f"e{i}" for i in range(E)))


def test_oracle_picks_the_lowest_min_ade_candidate():
    gt = torch.randn(4, F, 2).cumsum(dim=1)
    offsets = torch.tensor([[0.5, 2.0, 3.0], [4.0, 1.0, 2.0], [3.0, 2.0, 0.25], [1.0, 1.0, 7.0]])
    cands = _offset_candidates(gt, offsets)
    router = OracleRouter()
    batch = _gt_batch(gt)
    scores = router.score(None, batch, cands)
    # minADE_K is the shifted mode's constant offset (the 50 m mode never wins).
    assert torch.allclose(scores, -offsets, atol=1e-5)
    dec = router.select(None, batch, cands)
    assert dec.choice.tolist() == [0, 1, 2, 1]  # sample 3: a 0/1 tie goes to the later one
    assert torch.equal(dec.prediction.trajectories, cands.trajectories[torch.arange(4), dec.choice])
    assert router.needs_ground_truth and not router.trainable


def test_oracle_ties_go_to_the_rule_expert_like_oracle_choice():
    gt = torch.zeros(3, F, 2)
    offsets = torch.tensor([[1.0, 1.0], [0.5, 0.5], [0.5, 2.0]])
    cands = _offset_candidates(gt, offsets)
    valid = torch.ones(3, F, dtype=torch.bool)
    valid[1] = False  # no valid step: every candidate scores 0, a tie
    batch = _gt_batch(gt, valid)
    router = OracleRouter()
    dec = router.select(None, batch, cands)
    assert dec.choice.tolist() == [1, 1, 0]
    ade = candidate_min_ade(cands, gt, valid)
    assert torch.equal(dec.choice, oracle_choice(ade))
    # The base class's first-on-ties argmax would have picked the deep expert on the ties.
    assert dec.scores.argmax(dim=1).tolist() == [0, 0, 0]


def test_oracle_matches_oracle_choice_on_random_candidates():
    b = _batch(16, seed=3)
    g = torch.Generator().manual_seed(0)
    traj = torch.randn(16, 3, 6, F, 2, generator=g).cumsum(dim=3)
    cands = Candidates(traj, torch.full((16, 3, 6), 1 / 6), ("a", "b", "c"))
    gt, valid = b["input_dict"]["center_gt_trajs"][..., :2], b["input_dict"]["center_gt_trajs_mask"]
    dec = OracleRouter().select(None, b, cands)
    assert torch.equal(dec.choice, oracle_choice(candidate_min_ade(cands, gt, valid)))


def test_oracle_needs_the_ground_truth():
    b = _batch(2)
    cands = _offset_candidates(torch.zeros(2, F, 2), torch.ones(2, 2))
    del b["input_dict"]["center_gt_trajs_mask"]
    with pytest.raises(MissingFieldError, match="center_gt_trajs_mask"):
        OracleRouter().score(None, b, cands)
    short = random_batch(2, past_len=11, future_len=F - 2)
    with pytest.raises(InvalidValueError, match="center_gt_trajs"):
        OracleRouter().score(None, short, cands)


# ---------------------------------------------------------------------------------- bootstrap
class ShiftMember(nn.Module):
    """A test member: constant-velocity line plus ``shift · kalman_difficulty[:, 0]`` metres in y.

    Members with different ``shift`` disagree exactly on the samples with a non-zero
    ``kalman_difficulty[:, 0]``; ``calls`` counts predictions.
    """

    name = "shift"
    future_len = F
    num_modes = 2

    def __init__(self, shift: float) -> None:
        super().__init__()
        self.shift = nn.Parameter(torch.tensor(float(shift)))
        self.calls = 0

    def predict(self, batch) -> Prediction:
        self.calls += 1
        d = batch["input_dict"]
        B = d["obj_trajs"].shape[0]
        t = torch.arange(1, F + 1, dtype=torch.float32) * 0.1
        line = torch.stack([10.0 * t, torch.zeros_like(t)], dim=-1).expand(B, F, 2).clone()
        line[..., 1] += (self.shift * d["kalman_difficulty"][:, 0])[:, None]
        traj = torch.stack([line, line + 5.0], dim=1)  # mode 1 is 5 m off but improbable
        return Prediction(traj, torch.tensor([[1.0, 0.0]]).expand(B, 2).clone(), expert=self.name)


def _disagreement_batch(d):
    """A batch whose sample i has disagreement amount ``d[i]`` (metres per unit shift)."""
    b = _batch(len(d), seed=5)
    b["input_dict"]["kalman_difficulty"][:, 0] = torch.as_tensor(d, dtype=torch.float32)
    return b


def _two_candidates(B):
    traj = torch.randn(B, 2, 6, F, 2)
    return Candidates(traj, torch.full((B, 2, 6), 1 / 6), ("mtr", "constvel"))


def test_variance_statistic_is_the_trace_of_the_member_covariance():
    router = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0), ShiftMember(2.0)])
    d = torch.tensor([0.0, 1.0, 3.0])
    v = router.variance(_disagreement_batch(d))
    # y positions {0, d, 2d}: population variance 2/3 · d², the same at every step; x agrees.
    assert torch.allclose(v, 2.0 / 3.0 * d**2, atol=1e-5)
    # Against the textbook covariance of random summaries.
    s = torch.randn(4, 5, F, 2, dtype=torch.float64)
    ref = np.stack([
        np.mean([np.trace(np.cov(s[:, b, t].numpy().T, bias=True)) for t in range(F)]) for b in range(5)
    ])
    assert np.allclose(prediction_variance(s).numpy(), ref)


def test_variance_reads_the_batch_size_from_the_agents_when_the_key_is_absent():
    router = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0)], cache=False)
    d = torch.tensor([0.0, 1.0, 2.0])
    b = _disagreement_batch(d)
    with_key = router.variance(b)
    del b["batch_size"]  # a hand-built batch: B = obj_trajs.shape[0]
    assert torch.allclose(router.variance(b), with_key) and with_key.shape == (3,)
    b["input_dict"] = {k: (v[:0] if torch.is_tensor(v) else v[:0]) for k, v in b["input_dict"].items()}
    assert router.variance(b).shape == (0,)  # an empty batch: no member runs
    b = _disagreement_batch(d)
    b["batch_size"] = 5
    with pytest.raises(InvalidValueError, match="batch of 5"):
        router.variance(b)


def test_member_summaries():
    traj = torch.tensor([[[[0.0, 0.0]], [[4.0, 8.0]]]])  # [1, K=2, F=1, 2]
    p = Prediction(traj, torch.tensor([[0.75, 0.25]]))
    assert torch.allclose(member_summary(p, "mixture_mean"), torch.tensor([[[1.0, 2.0]]]))
    assert torch.allclose(member_summary(p, "top_mode"), torch.tensor([[[0.0, 0.0]]]))
    with pytest.raises(ValueError, match="unknown statistic"):
        member_summary(p, "median")


def test_identical_members_have_zero_variance_and_always_route_to_deep():
    torch.manual_seed(0)
    m = apekit.create_expert("mtr", **TINY_MTR)
    router = BootstrapRouter([m, copy.deepcopy(m), copy.deepcopy(m)])
    calib = [_batch(8, seed=s) for s in (10, 11)]
    router.fit_threshold(calib)
    assert router.threshold_ == 0.0
    b = _batch(6, seed=12)
    assert torch.equal(router.variance(b), torch.zeros(6))
    assert router.select(None, b, _two_candidates(6)).choice.tolist() == [0] * 6


def test_disagreeing_samples_go_to_the_rule_expert():
    router = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0), ShiftMember(-1.0)])
    router.fit_threshold(_disagreement_batch(torch.linspace(0.0, 0.5, 50)), quantile=1.0)  # in-distribution: small
    d = torch.tensor([0.0, 2.0, 0.1, 3.0, 0.0])
    b = _disagreement_batch(d)
    dec = router.select(None, b, _two_candidates(5))
    assert dec.choice.tolist() == [0, 1, 0, 1, 0]
    # Scores: deep 0, rule v − τ (m²).
    v = router.variance(b)
    assert torch.allclose(dec.scores[:, 1], v - router.threshold_, atol=1e-6)
    assert torch.equal(dec.scores[:, 0], torch.zeros(5))


def test_three_candidates_route_between_first_and_last_only():
    router = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0)]).set_threshold(0.1)
    b = _disagreement_batch(torch.tensor([0.0, 5.0, 0.1]))
    cands = Candidates(torch.randn(3, 3, 6, F, 2), torch.full((3, 3, 6), 1 / 6), ("mtr", "wayformer", "constvel"))
    dec = router.select(None, b, cands)
    assert dec.choice.tolist() == [0, 2, 0]
    assert (dec.scores[:, 1] < dec.scores[:, 0]).all() and (dec.scores[:, 1] < dec.scores[:, 2]).all()


@pytest.mark.parametrize("q", [0.9, 0.5])
def test_threshold_is_the_configured_quantile_of_the_calibration_statistic(q):
    router = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0), ShiftMember(2.0)], quantile=q)
    g = torch.Generator().manual_seed(1)
    d1, d2 = torch.rand(60, generator=g) * 3, torch.rand(40, generator=g) * 3
    router.fit_threshold([_disagreement_batch(d1), _disagreement_batch(d2)])
    expected = 2.0 / 3.0 * torch.cat([d1, d2]).double() ** 2
    assert router.threshold_ == pytest.approx(float(np.quantile(expected.numpy(), q)), rel=1e-5)
    assert router.quantile_ == q and router.calibration_size_ == 100
    stat = torch.cat([router.variance(_disagreement_batch(d1)), router.variance(_disagreement_batch(d2))])
    below = float((stat.double() <= router.threshold_).double().mean())
    assert abs(below - q) <= 0.01  # a share q of the calibration samples is at or below τ
    # fit_threshold's own quantile overrides the constructor's.
    router.fit_threshold([_disagreement_batch(d1)], quantile=0.25)
    assert router.threshold_ == pytest.approx(float(np.quantile(expected[:60].numpy(), 0.25)), rel=1e-5)


def test_unfitted_use_raises_a_clear_error():
    router = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0)])
    b = _disagreement_batch(torch.tensor([0.0, 1.0]))
    assert not router.is_fitted
    with pytest.raises(NotFittedError, match="fit_threshold"):
        router.score(None, b, _two_candidates(2))
    with pytest.raises(NotFittedError):
        router.threshold_
    assert router.variance(b).shape == (2,)  # the statistic itself needs no calibration
    with pytest.raises(ValueError, match="quantile"):
        router.fit_threshold(b, quantile=1.5)
    with pytest.raises(ValueError, match="no calibration samples"):
        router.fit_threshold([])


def test_fitted_threshold_lives_in_the_state_dict():
    router = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0)]).fit_threshold(
        _disagreement_batch(torch.linspace(0, 1, 20)))
    fresh = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0)])
    fresh.load_state_dict(router.state_dict())
    assert fresh.threshold_ == router.threshold_ and fresh.calibration_size_ == 20


def test_variance_is_cached_per_batch_and_invalidated_by_changes():
    members = [ShiftMember(0.0), ShiftMember(1.0)]
    router = BootstrapRouter(members).set_threshold(0.0)
    b = _disagreement_batch(torch.tensor([1.0, 2.0]))
    v1 = router.variance(b)
    router.score(None, b, _two_candidates(2))
    assert members[0].calls == 1  # same batch: cached
    b["input_dict"]["kalman_difficulty"][0, 0] = 4.0  # in-place change of the batch
    assert router.variance(b)[0] == pytest.approx(0.25 * 16.0)
    assert members[0].calls == 2
    with torch.no_grad():
        members[1].shift.fill_(3.0)  # the members changed (e.g. a training step)
    assert router.variance(b)[1] == pytest.approx(0.25 * 36.0)
    assert members[0].calls == 3
    uncached = BootstrapRouter(members, cache=False)
    uncached.variance(b), uncached.variance(b)
    assert members[0].calls == 5
    assert torch.equal(v1, torch.tensor([0.25, 1.0]))


def test_create_bootstrap_members_seeds_differ_and_are_reproducible():
    state = torch.random.get_rng_state()
    members = create_bootstrap_members("mtr", n=3, seeds=(0, 1, 2), **TINY_MTR)
    assert torch.equal(torch.random.get_rng_state(), state)  # global RNG untouched
    again = create_bootstrap_members("mtr", n=2, seeds=(0, 5), **TINY_MTR)
    w = [next(m.parameters()) for m in members + again]
    assert torch.equal(w[0], w[3]) and not torch.equal(w[0], w[1]) and not torch.equal(w[1], w[2])
    b = _batch(4, seed=7)
    router = BootstrapRouter(members)
    assert (router.variance(b) > 0).all()  # differently initialised members disagree
    with pytest.raises(ValueError, match="seeds"):
        create_bootstrap_members("mtr", n=3, seeds=(0, 1), **TINY_MTR)
    with pytest.raises(ValueError, match="different seeds"):
        create_bootstrap_members("mtr", n=2, seeds=(1, 1), **TINY_MTR)
    with pytest.raises(ValueError, match="at least 2"):
        BootstrapRouter(members[:1])
    with pytest.raises(ValueError, match="at least 2 members, got n=1"):
        create_bootstrap_members("mtr", n=1, **TINY_MTR)


def test_plugins_register_their_routers():
    reg = Registry()
    oracle_router.apekit_register_routers(registry=reg)
    bootstrap_router.apekit_register_routers(registry=reg)
    assert isinstance(reg.get("router", "oracle").factory(), OracleRouter)
    made = reg.get("router", "bootstrap").factory(expert="mtr", n=2, **TINY_MTR)
    assert isinstance(made, BootstrapRouter) and made.config["num_members"] == 2 and not made.trainable
    with pytest.raises(ValueError, match="members"):
        create_bootstrap_router()


def test_bootstrap_router_inside_ape():
    members = create_bootstrap_members("mtr", n=3, **TINY_MTR)
    router = BootstrapRouter(members).fit_threshold([_batch(8, seed=20)])
    cv = apekit.create_expert("constvel", future_len=F)
    ape = APE([members[0], cv], router)
    b = _batch(8, seed=21)
    out = ape.predict(b)
    assert out.candidates.names == ("mtr", "constvel")
    assert torch.equal(out.choice, (router.variance(b) > router.threshold_).long())
    rows = torch.arange(8)
    assert torch.equal(out.prediction.trajectories, out.candidates.trajectories[rows, out.choice])


def test_default_calibration_quantile_is_the_documented_0_9():
    import inspect

    assert inspect.signature(BootstrapRouter).parameters["quantile"].default == 0.9
    router = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0)])
    router.fit_threshold(_disagreement_batch(torch.linspace(0.0, 1.0, 101)))
    assert router.quantile_ == 0.9


class _OneTooMany(ShiftMember):
    """A broken member: one sample more than the batch holds."""

    def predict(self, batch) -> Prediction:
        p = super().predict(batch)
        return Prediction(torch.cat([p.trajectories, p.trajectories[:1]]), torch.cat([p.probabilities, p.probabilities[:1]]),
                          expert=self.name)


def test_members_predicting_more_samples_than_the_batch_are_refused():
    router = BootstrapRouter([_OneTooMany(0.0), _OneTooMany(1.0)], cache=False)
    with pytest.raises(InvalidValueError, match="members predicted 4 samples for a batch of 3"):
        router.variance(_disagreement_batch(torch.tensor([0.0, 1.0, 2.0])))


def test_scores_of_a_batch_larger_than_small_int_caching():
    """B = 300 (beyond CPython's cached small integers): the size checks compare values."""
    router = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0)]).set_threshold(0.5)
    d = torch.linspace(0.0, 2.0, 300)
    scores = router.score(None, _disagreement_batch(d), _two_candidates(300))
    assert scores.shape == (300, 2)
    assert torch.equal(scores.argmax(1), (0.25 * d**2 > 0.5).long())


def test_a_renamed_batch_key_misses_the_cache():
    """Same tensors, one key renamed: the members run again (and here fail: they read the old key)."""
    router = BootstrapRouter([ShiftMember(0.0), ShiftMember(1.0)])
    b = _disagreement_batch(torch.tensor([1.0, 2.0]))
    router.variance(b)
    renamed = {"batch_size": 2, "input_dict": {("kd" if k == "kalman_difficulty" else k): v
                                               for k, v in b["input_dict"].items()}}
    with pytest.raises(KeyError, match="kalman_difficulty"):
        router.variance(renamed)


def test_the_factory_defaults_are_three_members_and_a_cached_statistic():
    import inspect

    defaults = inspect.signature(create_bootstrap_router).parameters
    assert defaults["n"].default == 3 and defaults["cache"].default is True
    made = create_bootstrap_router(expert="mtr", **TINY_MTR)
    assert made.config["num_members"] == 3 and made.config["cache"] is True
