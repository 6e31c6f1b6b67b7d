"""Learned router, footprint buffer, ranking and the APE ensemble (Algorithm 1)."""

from __future__ import annotations

import pytest
import torch

import apekit
from apekit.routing.concurrent import ConcurrentTrainer
from apekit.routing.config import TrainingConfig
from apekit.routing.ensemble import APE
from apekit.interfaces import Prediction
from apekit.routing import FootprintBuffer, candidate_min_ade, oracle_choice, preference_pairs, stack_candidates
from apekit.testing import random_batch
from apekit_plugins.learned_router import bradley_terry_loss

torch.set_num_threads(1)


def test_ranking_pairs_and_ties_to_the_rule_expert():
    ade = torch.tensor([[1.0, 2.0], [3.0, 1.0], [2.0, 2.0]])
    assert oracle_choice(ade).tolist() == [0, 1, 1]
    b, c, r = preference_pairs(ade)
    assert b.tolist() == [0, 1, 2] and c.tolist() == [0, 1, 1] and r.tolist() == [1, 0, 0]
    b3, c3, r3 = preference_pairs(torch.tensor([[3.0, 1.0, 2.0]]))
    assert sorted(zip(c3.tolist(), r3.tolist())) == [(1, 0), (1, 2), (2, 0)]


def test_candidate_min_ade_masks_and_pads():
    gt = torch.zeros(1, 4, 2)
    valid = torch.tensor([[True, True, False, False]])
    a = Prediction(torch.tensor([[[[1.0, 0], [1, 0], [50, 0], [50, 0]], [[0.0, 0], [0, 0], [0, 0], [0, 0]]]]),
                   torch.tensor([[0.5, 0.5]]), "a")
    b = Prediction(torch.full((1, 1, 4, 2), 2.0), torch.ones(1, 1), "b")
    c = stack_candidates([a, b])
    assert c.trajectories.shape == (1, 2, 2, 4, 2) and c.probabilities[0, 1].tolist() == [1.0, 0.0]
    ade = candidate_min_ade(c, gt, valid)
    assert torch.allclose(ade, torch.tensor([[0.0, 2 * 2**0.5]]))


def test_bradley_terry_uses_sigmoid_not_relu():
    ade = torch.tensor([[1.0, 2.0]])
    wrong = torch.tensor([[-3.0, 3.0]], requires_grad=True)  # rejected scored higher
    loss = bradley_terry_loss(wrong, ade)
    loss.backward()
    assert loss.item() == pytest.approx(torch.nn.functional.softplus(torch.tensor(6.0)).item(), rel=1e-5)
    assert wrong.grad[0, 0] < 0 < wrong.grad[0, 1]  # a ReLU would give zero gradient here


def test_reservoir_buffer_keeps_early_and_late_footprints():
    buf = FootprintBuffer(capacity=100, policy="reservoir")
    g = torch.Generator().manual_seed(0)
    for step in range(50):
        buf.add(g, step=torch.full((20, 1), float(step)))
    assert len(buf) == 100 and buf.seen == 1000
    steps = buf._data["step"].flatten()
    assert (steps < 10).any() and (steps >= 40).any()
    assert 15 < steps.mean() < 35  # uniform over all footprints
    fifo = FootprintBuffer(capacity=100, policy="fifo")
    for step in range(50):
        fifo.add(g, step=torch.full((20, 1), float(step)))
    assert fifo._data["step"].min() >= 45
    state = buf.state_dict()
    other = FootprintBuffer()
    other.load_state_dict(state)
    assert torch.equal(other._data["step"], buf._data["step"]) and other.seen == 1000
    with pytest.raises(ValueError):
        FootprintBuffer(policy="lifo")




def test_learned_router_learns_which_expert_is_better():
    """Scene embedding encodes which expert wins; the router must learn to read it."""
    torch.manual_seed(0)
    F, B, D = 10, 64, 8
    router = apekit.create_router("learned", embedding_dim=D, future_len=F, num_modes=1, num_experts=2, width=64)
    opt = torch.optim.AdamW(router.parameters(), lr=3e-3)
    buf = FootprintBuffer(capacity=2000)
    g = torch.Generator().manual_seed(0)
    for step in range(150):
        flag = torch.randint(0, 2, (B,))
        center = torch.randn(B, D)
        center[:, 0] = flag.float() * 2 - 1
        traj = torch.randn(B, 2, 1, F, 2)
        ade = torch.stack([flag.float(), 1 - flag.float()], dim=1)  # flag=1 → candidate 1 better
        buf.add(g, features=center, trajectories=traj, probabilities=torch.ones(B, 2, 1), min_ade=ade)
        mb = buf.sample(B, g)
        loss = router.loss(mb["features"], mb["trajectories"], mb["probabilities"], mb["min_ade"])
        opt.zero_grad(); loss.backward(); opt.step()
    flag = torch.randint(0, 2, (256,))
    center = torch.randn(256, D)
    center[:, 0] = flag.float() * 2 - 1
    scores = router.score_from_embedding(center, torch.randn(256, 2, 1, F, 2), torch.ones(256, 2, 1))
    acc = (scores.argmax(1) == flag).float().mean().item()
    assert acc > 0.9, acc


def test_router_features_are_detached():
    router = apekit.create_router("learned", embedding_dim=4, future_len=5, num_modes=1)
    center = torch.randn(3, 4, requires_grad=True)
    router.score_from_embedding(center, torch.randn(3, 2, 1, 5, 2), torch.ones(3, 2, 1)).sum().backward()
    assert center.grad is None


def test_ape_concurrent_step_updates_both_and_fills_buffer():
    torch.manual_seed(0)
    F = 12
    mtr = apekit.create_expert("mtr", variant="small", future_len=F, num_input_attr_agent=29, d_model=32,
                               num_encoder_layers=1, num_decoder_layers=1, num_intention_points=16)
    cv = apekit.create_expert("constvel", future_len=F)
    router = apekit.create_router("learned", embedding_dim=mtr.embedding_dim, future_len=F, num_modes=6, width=32)
    ape = APE([cv, mtr], router)
    assert ape.expert_names == ("mtr", "constvel")  # deep first, rules after
    trainer = ConcurrentTrainer(ape, TrainingConfig(lr=1e-3), deep_optimizer=torch.optim.AdamW(mtr.parameters(), 1e-3),
                                buffer=FootprintBuffer(64))
    b = random_batch(8, past_len=11, future_len=F)
    w_router = [p.detach().clone() for p in router.parameters()]
    w_deep = [p.detach().clone() for p in mtr.parameters()]
    logs = trainer.step(b)
    assert len(trainer.buffer) == 8 and "router/loss" in logs and "deep/loss" in logs
    assert any(not torch.equal(a, p) for a, p in zip(w_router, router.parameters()))
    assert any(not torch.equal(a, p) for a, p in zip(w_deep, mtr.parameters()))
    out = ape.predict(b)
    assert out.prediction.trajectories.shape == (8, 6, F, 2)
    assert set(out.share_routed()) == {"mtr", "constvel"}
    chosen = out.candidates.trajectories[torch.arange(8), out.choice]
    assert torch.equal(chosen, out.prediction.trajectories)
    with pytest.raises(ValueError, match="at least 2"):
        APE([cv], router)


def test_buffer_samples_only_filled_rows_of_a_large_capacity():
    buf = FootprintBuffer(capacity=64)
    g = torch.Generator().manual_seed(0)
    buf.add(g, step=torch.arange(1, 9, dtype=torch.float32)[:, None])  # 8 rows, values 1..8
    drawn = buf.sample(64, g)["step"]
    assert drawn.shape == (64, 1)
    assert ((drawn >= 1) & (drawn <= 8)).all()  # never an unfilled (zero) row of the capacity
    assert len(torch.unique(drawn)) > 4  # and spread over the filled rows


class _RecordingLoss:
    """Wraps a router's loss to record every minibatch it is given."""

    def __init__(self, router):
        self.router, self.seen = router, []
        self.inner = router.loss

    def __call__(self, features, trajectories, probabilities, min_ade):
        self.seen.append(min_ade.detach().clone())
        return self.inner(features, trajectories, probabilities, min_ade)


def test_every_router_update_uses_the_current_batch_plus_replay():
    from apekit.routing.concurrent import RouterTrainer

    torch.manual_seed(0)
    batch = random_batch(8, past_len=11, future_len=12, seed=3)
    deep = apekit.create_expert("mtr", variant="small", future_len=12, num_input_attr_agent=29, d_model=32,
                                num_encoder_layers=1, num_decoder_layers=1, num_intention_points=16)
    cv = apekit.create_expert("constvel", future_len=12)
    router = apekit.create_router("learned", embedding_dim=deep.embedding_dim, future_len=12, num_modes=6, width=32)
    ape = APE([deep, cv], router)
    cfg = TrainingConfig(router_updates_per_step=3, router_batch_size=5)
    trainer = RouterTrainer(router, cfg)
    recorder = _RecordingLoss(router)
    router.loss = recorder
    out = ape(batch)
    trainer.step(batch, out.features.center, out.candidates)
    assert len(recorder.seen) == 3
    from apekit.data.layout import ground_truth

    fresh = candidate_min_ade(out.candidates.detach(), *ground_truth(batch))
    for mb in recorder.seen:
        assert mb.shape[0] == 8 + 5  # the whole current batch, then the replayed minibatch
        assert torch.allclose(mb[:8], fresh)


def test_buffer_refuses_fields_other_than_its_own():
    buf = FootprintBuffer(capacity=8)
    g = torch.Generator().manual_seed(0)
    buf.add(g, a=torch.zeros(2, 1), b=torch.zeros(2, 1))
    for fields in ({"a": torch.zeros(2, 1)}, {"a": torch.zeros(2, 1), "b": torch.zeros(2, 1), "c": torch.zeros(2, 1)}):
        with pytest.raises(ValueError, match="differ"):
            buf.add(g, **fields)


def test_reservoir_keeps_every_footprint_with_equal_probability():
    """Algorithm R: after a stream of 2,000 footprints into 200 slots, early and late ones are
    kept alike — the kept steps average the stream's mean (a biased reservoir, e.g. keeping new
    footprints twice as often, shifts it by hundreds)."""
    means = []
    for seed in range(5):
        buf = FootprintBuffer(capacity=200, policy="reservoir")
        g = torch.Generator().manual_seed(seed)
        for start in range(0, 2000, 50):
            buf.add(g, step=torch.arange(start, start + 50, dtype=torch.float32)[:, None])
        means.append(float(buf.field("step").mean()))
    # uniform over 0..1999: mean 999.5, sd of a 200-sample mean ≈ 41; over 5 runs ≈ 18
    assert abs(sum(means) / len(means) - 999.5) < 60


def test_reservoir_inclusion_is_exactly_capacity_over_stream_length():
    """Algorithm R's invariant on a stream short enough to see an off-by-one in the draw: four
    footprints into two slots leave each one kept with probability exactly 2/4 (a draw over
    ``[0, position)`` keeps the last one with probability 2/3, over ``[0, position − 1)``
    always)."""
    trials, kept = 4000, torch.zeros(4)
    g = torch.Generator().manual_seed(0)
    for _ in range(trials):
        buf = FootprintBuffer(capacity=2, policy="reservoir")
        buf.add(g, step=torch.arange(4, dtype=torch.float32)[:, None])
        kept[buf.field("step").long().flatten()] += 1
    # sd of a frequency at p = 1/2 over 4000 trials ≈ 0.008
    assert torch.allclose(kept / trials, torch.full((4,), 0.5), atol=0.04), kept / trials


def test_sampling_an_empty_buffer_says_it_is_empty():
    buf = FootprintBuffer(capacity=4)
    with pytest.raises(ValueError, match="footprint buffer is empty"):
        buf.sample(3, torch.Generator().manual_seed(0))


def _tiny_ape(F=12):
    torch.manual_seed(0)
    mtr = apekit.create_expert("mtr", variant="small", future_len=F, num_input_attr_agent=29, d_model=32,
                               num_encoder_layers=1, num_decoder_layers=1, num_intention_points=16)
    cv = apekit.create_expert("constvel", future_len=F)
    router = apekit.create_router("learned", embedding_dim=mtr.embedding_dim, future_len=F, num_modes=6, width=32)
    return APE([mtr, cv], router), mtr, router


def test_router_step_logs_the_oracle_and_predicted_shares_of_the_batch():
    from apekit.data.layout import ground_truth
    from apekit.routing.concurrent import RouterTrainer

    ape, _, router = _tiny_ape()
    batch = random_batch(10, past_len=11, future_len=12, seed=5)
    out = ape(batch)
    with torch.no_grad():
        before = router.select(out.features, batch, out.candidates).choice  # the choice before the update
    best = oracle_choice(candidate_min_ade(out.candidates.detach(), *ground_truth(batch)))
    trainer = RouterTrainer(router, TrainingConfig())
    logs = trainer.step(batch, out.features.center, out.candidates)
    for i, name in enumerate(out.candidates.names):
        assert logs[f"rank/best_{name}"] == pytest.approx(float((best == i).float().mean()))
        assert logs[f"rank/predicted_{name}"] == pytest.approx(float((before == i).float().mean()))
    assert sum(logs[f"rank/best_{n}"] for n in out.candidates.names) == pytest.approx(1.0)
    shares = trainer.buffer_best_shares(out.candidates.names)
    assert shares == {n: pytest.approx(logs[f"rank/best_{n}"]) for n in out.candidates.names}  # buffer = this batch
    empty = RouterTrainer(router, TrainingConfig())
    assert all(v != v for v in empty.buffer_best_shares(["mtr", "constvel"]).values())  # NaN before any footprint
    assert empty.update(8) == {}  # nothing to replay: no update


def test_untrainable_router_logs_no_prediction_share_and_is_not_updated():
    from apekit.routing.concurrent import RouterTrainer

    ape, mtr, _ = _tiny_ape()
    oracle = apekit.create_router("oracle")
    batch = random_batch(6, past_len=11, future_len=12, seed=6)
    out = ape(batch)
    logs = RouterTrainer(oracle, TrainingConfig()).step(batch, out.features.center, out.candidates)
    assert not any(k.startswith("rank/predicted_") for k in logs) and "router/loss" not in logs
    assert {k for k in logs if k.startswith("rank/best_")} == {"rank/best_mtr", "rank/best_constvel"}


def test_propose_returns_the_primary_deep_prediction_and_predict_has_no_graph():
    ape, mtr, _ = _tiny_ape()
    batch = random_batch(4, past_len=11, future_len=12, seed=7)
    ape.eval()
    features, deep_pred, cands = ape.propose(batch)
    assert deep_pred is not None and deep_pred.expert == "mtr"
    assert torch.allclose(deep_pred.trajectories, cands.trajectories[:, 0, : deep_pred.num_modes])
    out = ape.predict(batch)
    assert not out.prediction.trajectories.requires_grad and not out.scores.requires_grad


def test_bradley_terry_loss_against_a_hand_computation():
    import math

    scores = torch.tensor([[0.5, -0.5, 0.0], [1.0, 2.0, 0.0]], requires_grad=True)
    ade = torch.tensor([[1.0, 3.0, 2.0], [4.0, 1.0, 1.5]])
    # pairs (chosen better): row 0: 0>1, 0>2, 2>1; row 1: 1>0, 1>2, 2>0
    pairs = [(0, 0, 1), (0, 0, 2), (0, 2, 1), (1, 1, 0), (1, 1, 2), (1, 2, 0)]
    per = [math.log1p(math.exp(-(float(scores[b, c]) - float(scores[b, r])))) for b, c, r in pairs]
    w = [abs(float(ade[b, c]) - float(ade[b, r])) for b, c, r in pairs]
    assert float(bradley_terry_loss(scores, ade)) == pytest.approx(sum(per) / len(per), rel=1e-5)
    regret = float(bradley_terry_loss(scores, ade, pair_weighting="regret"))
    assert regret == pytest.approx(sum(a * b for a, b in zip(w, per)) / sum(w), rel=1e-5)
    with pytest.raises(ValueError, match="pair_weighting"):
        bradley_terry_loss(scores, ade, pair_weighting="squared")
    # no pair to learn from (every candidate tied or NaN): a zero that still backpropagates
    none = bradley_terry_loss(scores, torch.full((2, 3), float("nan")))
    assert float(none) == 0.0 and math.isfinite(float(none))
    none.backward()
    assert scores.grad is not None and torch.equal(scores.grad, torch.zeros_like(scores))


def test_compare_candidates_scores_each_against_the_mean_of_the_others():
    """With compare_candidates, a candidate's score depends on the others: changing one candidate
    moves every other candidate's score too; without it, the other scores are unchanged."""
    torch.manual_seed(0)
    center = torch.randn(2, 8)
    traj = torch.randn(2, 3, 6, 12, 2)
    probs = torch.softmax(torch.randn(2, 3, 6), dim=-1)
    moved = traj.clone()
    moved[:, 2] += 5.0
    for compare, others_move in ((True, True), (False, False)):
        router = apekit.create_router("learned", embedding_dim=8, future_len=12, num_modes=6, num_experts=3,
                                      width=16, compare_candidates=compare).eval()
        with torch.no_grad():
            a = router.score_from_embedding(center, traj, probs)
            b = router.score_from_embedding(center, moved, probs)
        assert (not torch.allclose(a[:, :2], b[:, :2], atol=1e-6)) == others_move


def _module_score(router, center, traj, probs):
    """The learned router's score as first written: every layer through nn.Module.__call__."""
    B, E, K = probs.shape
    pts = traj[..., router.point_index, :] / 10.0
    modes = router.mode_enc(torch.cat([pts.flatten(-2), probs[..., None]], dim=-1))
    pooled_max, pooled_avg = modes.max(dim=2).values, (modes * probs[..., None]).sum(dim=2)
    parts = [router.scene_proj(center.detach())[:, None].expand(B, E, -1), pooled_max, pooled_avg]
    if router.config["compare_candidates"]:
        parts.append(pooled_avg - (pooled_avg.sum(dim=1, keepdim=True) - pooled_avg) / max(E - 1, 1))
    if router.expert_embed is not None:
        parts.append(router.expert_embed.weight[:E][None].expand(B, E, -1))
    return router.head(torch.cat(parts, dim=-1)).squeeze(-1)


@pytest.mark.parametrize("B", [1, 5])
@pytest.mark.parametrize("kwargs", [{}, {"compare_candidates": True, "num_experts": 3},
                                    {"compare_candidates": True, "num_experts": 2},
                                    {"use_expert_embedding": False, "width": 32}])
def test_functional_score_is_bit_identical_to_the_module_calls(B, kwargs):
    """The fused score path (functional layers, in-place ReLU) gives the module-by-module
    scores and gradients exactly, in eval (no grad) and in training."""
    torch.manual_seed(0)
    E = kwargs.get("num_experts", 2)
    router = apekit.create_router("learned", embedding_dim=16, future_len=30, num_modes=6, **kwargs)
    center, traj = torch.randn(B, 16), torch.randn(B, E, 6, 30, 2) * 20
    probs = torch.softmax(torch.randn(B, E, 6), dim=-1)
    with torch.no_grad():
        assert torch.equal(router.score_from_embedding(center, traj, probs), _module_score(router, center, traj, probs))
    grads = []
    for fn in (router.score_from_embedding, lambda *a: _module_score(router, *a)):
        router.zero_grad(set_to_none=True)
        (fn(center, traj, probs) * torch.arange(1.0, E + 1)).sum().backward()
        grads.append([p.grad.clone() for p in router.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*grads))


def test_mode_points_are_evenly_spaced_with_the_last_step_and_capped_at_the_horizon():
    r = apekit.create_router("learned", embedding_dim=4, future_len=30, num_modes=2, width=8)
    idx = r.point_index
    assert idx.numel() == 16 and idx[0] == 0 and idx[-1] == 29
    steps = torch.diff(idx)
    assert steps.min() >= 1 and steps.max() - steps.min() <= 1  # even up to rounding
    short = apekit.create_router("learned", embedding_dim=4, future_len=8, num_modes=2, width=8)
    assert torch.equal(short.point_index, torch.arange(8))  # fewer steps than points: every step
    assert short.mode_enc[0].in_features == 8 * 2 + 1


def test_regression_objective_is_the_mse_against_minus_log1p_of_the_error():
    from apekit_plugins.learned_router import regression_loss

    torch.manual_seed(0)
    router = apekit.create_router("learned", embedding_dim=4, future_len=6, num_modes=2, width=8,
                                  objective="regression")
    center, traj, probs = torch.randn(3, 4), torch.randn(3, 2, 2, 6, 2), torch.full((3, 2, 2), 0.5)
    ade = torch.tensor([[1.0, 3.0], [0.0, 2.0], [-0.5, 4.0]])  # a negative error counts as 0
    scores = router.score_from_embedding(center, traj, probs)
    target = -torch.log(1.0 + torch.tensor([[1.0, 3.0], [0.0, 2.0], [0.0, 4.0]]))
    expected = ((scores - target) ** 2).mean()
    assert torch.allclose(router.loss(center, traj, probs, ade), expected)
    assert torch.allclose(regression_loss(scores, ade), expected)
    with pytest.raises(ValueError, match="objective"):
        apekit.create_router("learned", embedding_dim=4, future_len=6, objective="hinge")
    with pytest.raises(ValueError, match="pair_weighting"):
        apekit.create_router("learned", embedding_dim=4, future_len=6, pair_weighting="squared")


def test_the_default_objective_is_the_bradley_terry_loss_of_the_scores():
    from apekit_plugins.learned_router import bradley_terry_loss

    torch.manual_seed(0)
    for weighting in ("uniform", "regret"):
        router = apekit.create_router("learned", embedding_dim=4, future_len=6, num_modes=2, width=8,
                                      pair_weighting=weighting)
        center, traj, probs = torch.randn(3, 4), torch.randn(3, 2, 2, 6, 2), torch.full((3, 2, 2), 0.5)
        ade = torch.tensor([[1.0, 3.0], [2.5, 2.0], [0.5, 4.0]])
        scores = router.score_from_embedding(center, traj, probs)
        assert router.config["objective"] == "bradley_terry"
        assert torch.allclose(router.loss(center, traj, probs, ade), bradley_terry_loss(scores, ade, weighting))


def test_a_layer_with_a_hook_is_called_as_a_module_and_the_expert_count_is_bounded():
    torch.manual_seed(0)
    router = apekit.create_router("learned", embedding_dim=4, future_len=6, num_modes=2, num_experts=2, width=8)
    center, traj, probs = torch.randn(3, 4), torch.randn(3, 2, 2, 6, 2), torch.full((3, 2, 2), 0.5)
    plain = router.score_from_embedding(center, traj, probs)
    seen = []
    handle = router.head[0].register_forward_hook(lambda m, i, o: seen.append(o.shape) or o * 0.0)
    hooked = router.score_from_embedding(center, traj, probs)
    handle.remove()
    assert seen == [torch.Size([6, 8])]  # B * E rows through the hooked first head layer
    assert not torch.allclose(hooked, plain)  # the hook's replaced output was used
    assert torch.allclose(hooked, hooked[:1, :1].expand_as(hooked))  # all rows equal: zeros in
    with pytest.raises(ValueError, match="2 experts got 3"):
        router.score_from_embedding(center, torch.randn(3, 3, 2, 6, 2), torch.full((3, 3, 2), 0.5))
