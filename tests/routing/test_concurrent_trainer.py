"""Algorithm 1's step classes (:mod:`apekit.routing.concurrent`) piece by piece, with stand-in
experts small enough that every test runs in well under a second: the optimiser step's order
(hook, clipping, step), the router trainer's footprints, update sizes, logged loss, resume
state and seeding, and the concurrent trainer's deep update over several deep experts."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import apekit
import apekit.routing.base
from apekit.data.layout import ground_truth
from apekit.interfaces import DeepExpert, Prediction, SceneFeatures
from apekit.routing import FootprintBuffer, candidate_min_ade, stack_candidates
from apekit.routing.ranking import candidate_min_fde
from apekit.routing.concurrent import ConcurrentTrainer, OptimizerStep, RouterTrainer, router_optimizer
from apekit.routing.config import TrainingConfig
from apekit.routing.ensemble import APE
from apekit.testing import random_batch

torch.set_num_threads(1)

F = 8  # future steps of every batch here


class _LineExpert(DeepExpert):
    """A deep expert whose one mode is a learned constant displacement per step ([B, 1, F, 2])
    and whose embedding is a learned linear map of the centre agent's last position."""

    num_modes = 1
    future_len = F
    embedding_dim = 3

    def __init__(self, name: str, scale: float = 1.0) -> None:
        super().__init__()
        self.name = name
        self.step = nn.Parameter(torch.tensor([scale, 0.0]))
        self.embed = nn.Linear(2, 3)

    def encode(self, batch):
        last = batch["input_dict"]["obj_trajs_last_pos"][:, 0, :2].float()  # [B, 2]
        return SceneFeatures(center=self.embed(last))

    def decode(self, features, batch):
        B = features.center.shape[0]
        t = torch.arange(1, F + 1, dtype=torch.float32)[None, None, :, None]
        traj = (self.step[None, None, None, :] * t).expand(B, 1, F, 2) + 0.0 * features.center.sum()
        return Prediction(traj, torch.ones(B, 1), expert=self.name)

    def loss(self, batch, prediction):
        gt, valid = ground_truth(batch)
        err = ((prediction.trajectories[:, 0] - gt.float()) ** 2).sum(-1)
        mse = (err * valid).sum() / valid.sum().clamp(min=1)
        return {"loss": mse, "mse": mse.detach() * 1.0}


def _candidates(B: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    a = Prediction(torch.randn(B, 2, F, 2, generator=g), torch.full((B, 2), 0.5), expert="deep")
    b = Prediction(torch.randn(B, 1, F, 2, generator=g), torch.ones(B, 1), expert="rule")
    return stack_candidates([a, b])


def _router():
    torch.manual_seed(0)
    return apekit.create_router("learned", embedding_dim=3, future_len=F, num_modes=2, width=8)


class _RecordingLoss:
    """Wraps a router's loss: records each minibatch's size and each returned loss."""

    def __init__(self, router):
        self.inner, self.rows, self.values = router.loss, [], []

    def __call__(self, features, trajectories, probabilities, min_ade):
        loss = self.inner(features, trajectories, probabilities, min_ade)
        self.rows.append(int(min_ade.shape[0]))
        self.values.append(float(loss.detach()))
        return loss


# --------------------------------------------------------------------------------------------
# OptimizerStep and the router's optimiser
# --------------------------------------------------------------------------------------------


def test_optimizer_step_runs_the_hook_then_clips_then_steps():
    p = nn.Parameter(torch.zeros(2))
    unused = nn.Parameter(torch.zeros(1))  # no gradient: skipped by the clipping
    seen = []

    def hook(params):
        seen.append(list(params))
        for q in params:
            if q.grad is not None:
                q.grad.mul_(0.1)  # e.g. DDP averaging

    step = OptimizerStep(torch.optim.SGD([p, unused], lr=1.0), grad_clip=1.0, before_step=hook)
    p.grad = torch.tensor([3.0, 4.0])  # norm 5
    step.step()
    assert seen and seen[0][0] is p and seen[0][1] is unused
    # hook first (norm 0.5, under the clip): the step is the hooked gradient, not the clipped one
    assert torch.allclose(p.detach(), torch.tensor([-0.3, -0.4]))
    p.grad = torch.tensor([30.0, 40.0])  # hooked to norm 5: clipped to 1
    step.step()
    assert torch.allclose(p.detach(), torch.tensor([-0.9, -1.2]), atol=1e-6)
    step.zero_grad()
    assert p.grad is None


def test_optimizer_step_without_clipping_and_through_a_wrapper_reads_the_inner_params():
    p = nn.Parameter(torch.zeros(2))
    inner = torch.optim.SGD([p], lr=1.0)

    class Wrapper:  # what Lightning hands a LightningModule
        optimizer = inner

        def zero_grad(self, set_to_none=True):
            inner.zero_grad(set_to_none=set_to_none)

        def step(self):
            inner.step()

    step = OptimizerStep(Wrapper())
    assert step.params == [p]
    p.grad = torch.tensor([3.0, 4.0])
    step.step()
    assert torch.allclose(p.detach(), torch.tensor([-3.0, -4.0]))  # no clip: the raw gradient


def test_router_optimizer_uses_the_router_lr_and_weight_decay():
    router = _router()
    opt = router_optimizer(router, TrainingConfig(lr=1e-3, router_lr=2e-2, weight_decay=0.3))
    assert isinstance(opt, torch.optim.AdamW)
    assert opt.param_groups[0]["lr"] == pytest.approx(2e-2) and opt.param_groups[0]["weight_decay"] == pytest.approx(0.3)
    assert router_optimizer(router, TrainingConfig(lr=1e-3)).param_groups[0]["lr"] == pytest.approx(1e-3)
    assert sum(p.numel() for p in opt.param_groups[0]["params"]) == sum(p.numel() for p in router.parameters())


# --------------------------------------------------------------------------------------------
# RouterTrainer: record, update, logs, state
# --------------------------------------------------------------------------------------------


def test_record_keeps_the_samples_with_ground_truth_detached():
    batch = random_batch(5, past_len=11, future_len=F, seed=1)
    batch["input_dict"]["center_gt_trajs_mask"][2] = False  # sample 2: no valid future step
    cands = _candidates(5)
    center = torch.randn(5, 3, requires_grad=True)
    trainer = RouterTrainer(_router(), TrainingConfig())
    fresh = trainer.record(batch, center, cands)
    keep = torch.tensor([True, True, False, True, True])
    assert len(trainer.buffer) == 4
    assert not fresh["features"].requires_grad and torch.equal(fresh["features"], center.detach()[keep])
    assert torch.equal(fresh["trajectories"], cands.trajectories[keep])
    assert torch.equal(fresh["rank_error"], candidate_min_ade(cands, *ground_truth(batch))[keep])
    assert torch.equal(trainer.buffer.field("rank_error"), fresh["rank_error"])
    # no embedding (a router that reads none): one zero feature per sample
    plain = RouterTrainer(_router(), TrainingConfig()).record(batch, None, cands)["features"]
    assert plain.shape == (4, 1) and not plain.any()
    # a batch without any valid future adds nothing
    batch["input_dict"]["center_gt_trajs_mask"][:] = False
    empty = RouterTrainer(_router(), TrainingConfig())
    assert empty.record(batch, center, cands)["rank_error"].shape[0] == 0 and len(empty.buffer) == 0


@pytest.mark.parametrize("router_batch_size, expected_replay", [(None, 6), (3, 3)])
def test_update_replays_the_configured_minibatch_each_update_and_logs_the_mean_loss(router_batch_size, expected_replay):
    router = _router()
    recorder = _RecordingLoss(router)
    router.loss = recorder
    cfg = TrainingConfig(router_updates_per_step=3, router_batch_size=router_batch_size, grad_clip=0.5)
    trainer = RouterTrainer(router, cfg)
    batch = random_batch(6, past_len=11, future_len=F, seed=2)
    fresh = trainer.record(batch, torch.randn(6, 3), _candidates(6))
    logs = trainer.update(6, fresh)
    assert recorder.rows == [6 + expected_replay] * 3  # this batch + the replay, three times
    assert logs["router/loss"] == pytest.approx(sum(recorder.values) / 3)
    assert trainer.optimizer.grad_clip == 0.5  # built at the first update from the config
    assert trainer.buffer.device == fresh["rank_error"].device
    recorder.rows.clear()
    assert "router/loss" in trainer.update(4)  # replay alone (no fresh footprints given)
    assert recorder.rows == [expected_replay if router_batch_size else 4] * 3


def test_update_changes_only_a_trainable_routers_weights():
    router = _router()
    before = [p.detach().clone() for p in router.parameters()]
    trainer = RouterTrainer(router, TrainingConfig(lr=1e-2))
    batch = random_batch(6, past_len=11, future_len=F, seed=3)
    trainer.step(batch, torch.randn(6, 3), _candidates(6))
    assert any(not torch.equal(a, b) for a, b in zip(before, router.parameters()))
    oracle = RouterTrainer(apekit.create_router("oracle"), TrainingConfig())
    assert oracle.update(6, oracle.record(batch, torch.randn(6, 3), _candidates(6))) == {}
    assert len(oracle.buffer) == 6  # recorded all the same


def test_state_dict_resumes_the_same_replay_draws():
    cfg = TrainingConfig(seed=5)
    a = RouterTrainer(_router(), cfg)
    for s in range(3):
        a.record(random_batch(4, past_len=11, future_len=F, seed=10 + s), torch.randn(4, 3), _candidates(4, seed=s))
    b = RouterTrainer(_router(), cfg)
    b.load_state_dict(a.state_dict())
    assert len(b.buffer) == len(a.buffer) == 12
    da, db = a.buffer.sample(7, a.generator), b.buffer.sample(7, b.generator)
    assert all(torch.equal(da[k], db[k]) for k in da)


def test_record_ranks_by_the_configured_metric():
    batch = random_batch(5, past_len=11, future_len=F, seed=2)
    cands = _candidates(5, seed=3)
    gt = ground_truth(batch)
    both = RouterTrainer(_router(), TrainingConfig(rank_metric="min_ade+min_fde")).record(batch, torch.randn(5, 3), cands)
    expected = 0.5 * (candidate_min_ade(cands, *gt) + candidate_min_fde(cands, *gt))
    assert torch.allclose(both["rank_error"], expected)
    plain = RouterTrainer(_router(), TrainingConfig()).record(batch, torch.randn(5, 3), cands)
    assert not torch.allclose(plain["rank_error"], both["rank_error"])  # FDE is not ADE here


def test_a_buffer_saved_before_rank_metric_loads_as_the_ranking_error():
    a = RouterTrainer(_router(), TrainingConfig(seed=5))
    a.record(random_batch(4, past_len=11, future_len=F, seed=10), torch.randn(4, 3), _candidates(4))
    state = a.state_dict()
    state["buffer"] = {**state["buffer"], "data": {("min_ade" if k == "rank_error" else k): v
                                                   for k, v in state["buffer"]["data"].items()}}
    b = RouterTrainer(_router(), TrainingConfig(seed=5))
    b.load_state_dict(state)
    assert torch.equal(b.buffer.field("rank_error"), a.buffer.field("rank_error"))
    assert b.buffer.field("min_ade") is None


def test_reseed_depends_on_the_seed_and_the_rank():
    def draws(seed, rank):
        t = RouterTrainer(_router(), TrainingConfig(seed=seed), rank=rank)
        return torch.randint(0, 1 << 30, (4,), generator=t.generator)

    assert torch.equal(draws(1, 0), draws(1, 0))
    assert not torch.equal(draws(1, 0), draws(1, 1)) and not torch.equal(draws(1, 0), draws(2, 0))
    t = RouterTrainer(_router(), TrainingConfig(seed=1), rank=1)
    torch.randint(0, 10, (3,), generator=t.generator)
    t.reseed(0)
    assert torch.equal(torch.randint(0, 1 << 30, (4,), generator=t.generator), draws(1, 0))


def test_buffer_best_shares_are_the_oracle_shares_of_every_footprint():
    trainer = RouterTrainer(_router(), TrainingConfig())
    trainer.buffer = FootprintBuffer(16)
    g = torch.Generator().manual_seed(0)
    ade = torch.tensor([[1.0, 2.0], [3.0, 1.0], [0.5, 0.7], [2.0, 2.5]])  # best: 0, 1, 0, 0
    trainer.buffer.add(g, features=torch.zeros(4, 3), trajectories=torch.zeros(4, 2, 2, F, 2),
                       probabilities=torch.ones(4, 2, 2), rank_error=ade)
    assert trainer.buffer_best_shares(["deep", "rule"]) == {"deep": 0.75, "rule": 0.25}


# --------------------------------------------------------------------------------------------
# ConcurrentTrainer: the deep update over several deep experts
# --------------------------------------------------------------------------------------------


def _two_deep_ape():
    torch.manual_seed(0)
    a, b = _LineExpert("line_a", 1.0), _LineExpert("line_b", 0.5)
    rule = apekit.create_expert("constvel", future_len=F)
    router = apekit.create_router("learned", embedding_dim=3, future_len=F, num_modes=1, num_experts=3, width=8)
    return APE([a, b, rule], router), a, b


def test_deep_update_sums_every_deep_experts_loss_and_logs_each_under_its_prefix():
    ape, a, b = _two_deep_ape()
    batch = random_batch(6, past_len=11, future_len=F, seed=4)
    la = a.loss(batch, a.decode(a.encode(batch), batch))["loss"]
    lb = b.loss(batch, b.decode(b.encode(batch), batch))["loss"]
    (ga,) = torch.autograd.grad(la, [a.step])
    (gb,) = torch.autograd.grad(lb, [b.step])
    la, lb = la.detach(), lb.detach()
    opt = torch.optim.SGD(list(a.parameters()) + list(b.parameters()), lr=0.01)
    sa, sb = a.step.detach().clone(), b.step.detach().clone()
    trainer = ConcurrentTrainer(ape, TrainingConfig(), deep_optimizer=opt)
    features, cands, logs = trainer.deep_update(batch)
    assert logs["deep/loss"] == pytest.approx(float(la)) and logs["deep_line_b/loss"] == pytest.approx(float(lb))
    assert "deep/mse" in logs and "deep_line_b/mse" in logs and "deep_line_a/loss" not in logs
    # one step on the summed loss: each expert moves by its own gradient only
    assert torch.allclose(a.step.detach(), sa - 0.01 * ga, atol=1e-6)
    assert torch.allclose(b.step.detach(), sb - 0.01 * gb, atol=1e-6)
    assert cands.names == ("line_a", "line_b", "constvel") and features.center.shape == (6, 3)


def test_deep_update_without_an_optimiser_leaves_the_experts_alone_and_step_trains_the_router():
    ape, a, b = _two_deep_ape()
    batch = random_batch(6, past_len=11, future_len=F, seed=5)
    sa = a.step.detach().clone()
    trainer = ConcurrentTrainer(ape, TrainingConfig(lr=1e-2))
    _, _, logs = trainer.deep_update(batch)
    assert logs == {} and torch.equal(a.step.detach(), sa)
    before = [p.detach().clone() for p in ape.router.parameters()]
    logs = trainer.step(batch)
    assert "router/loss" in logs and set(k for k in logs if k.startswith("rank/best_")) == {
        "rank/best_line_a", "rank/best_line_b", "rank/best_constvel"}
    assert len(trainer.buffer) == 6 and trainer.buffer is trainer.router_trainer.buffer
    assert any(not torch.equal(x, y) for x, y in zip(before, ape.router.parameters()))
    assert torch.equal(a.step.detach(), sa)


class _PatternRouter(apekit.routing.base.Router):
    """A trainable router whose choice follows a fixed pattern over the batch (0, 1, 2, 1, ...)."""

    name = "pattern"
    trainable = True

    def __init__(self, pattern):
        super().__init__()
        self.pattern = torch.tensor(pattern)
        self.w = nn.Parameter(torch.zeros(()))

    def score(self, features, batch, candidates):
        B, E = candidates.probabilities.shape[:2]
        s = torch.zeros(B, E) + self.w
        s[torch.arange(B), self.pattern[:B]] = 1.0
        return s

    def loss(self, center, trajectories, probabilities, min_ade):
        return (self.w - 1.0) ** 2


def test_predicted_shares_count_each_candidate_exactly_once():
    g = torch.Generator().manual_seed(0)
    preds = [Prediction(torch.randn(4, 1, F, 2, generator=g), torch.ones(4, 1), expert=n) for n in ("a", "b", "c")]
    cands = stack_candidates(preds)
    trainer = RouterTrainer(_PatternRouter([0, 1, 2, 1]), TrainingConfig())
    logs = trainer.step(random_batch(4, past_len=11, future_len=F, seed=8), torch.zeros(4, 3), cands)
    assert (logs["rank/predicted_a"], logs["rank/predicted_b"], logs["rank/predicted_c"]) == (0.25, 0.5, 0.25)
    best = [logs[f"rank/best_{n}"] for n in ("a", "b", "c")]
    assert sum(best) == pytest.approx(1.0)  # each footprint counted for exactly one candidate


def test_buffer_best_shares_of_a_single_footprint():
    trainer = RouterTrainer(_router(), TrainingConfig())
    g = torch.Generator().manual_seed(0)
    trainer.buffer.add(g, features=torch.zeros(1, 3), trajectories=torch.zeros(1, 2, 2, F, 2),
                       probabilities=torch.ones(1, 2, 2), rank_error=torch.tensor([[2.0, 1.0]]))
    assert trainer.buffer_best_shares(["deep", "rule"]) == {"deep": 0.0, "rule": 1.0}


def test_default_buffer_follows_the_config_and_a_batch_without_ground_truth_logs_zero_shares():
    trainer = RouterTrainer(_router(), TrainingConfig(buffer_capacity=7, buffer_policy="fifo"))
    assert trainer.buffer.capacity == 7 and trainer.buffer.policy == "fifo"
    batch = random_batch(3, past_len=11, future_len=F, seed=9)
    batch["input_dict"]["center_gt_trajs_mask"][:] = False
    logs = trainer.step(batch, torch.zeros(3, 3), _candidates(3))
    assert logs["rank/best_deep"] == 0.0 and logs["rank/best_rule"] == 0.0
    assert "router/loss" not in logs and len(trainer.buffer) == 0  # nothing recorded, nothing to replay


def test_a_single_fresh_footprint_still_joins_every_update():
    router = _router()
    recorder = _RecordingLoss(router)
    router.loss = recorder
    trainer = RouterTrainer(router, TrainingConfig(router_updates_per_step=2, router_batch_size=3))
    batch = random_batch(1, past_len=11, future_len=F, seed=11)
    trainer.update(1, trainer.record(batch, torch.randn(1, 3), _candidates(1)))
    assert recorder.rows == [1 + 3, 1 + 3]


def test_concurrent_trainer_seeds_its_replay_for_rank_zero_by_default():
    ape, _, _ = _two_deep_ape()
    cfg = TrainingConfig(seed=3)
    default = ConcurrentTrainer(ape, cfg).router_trainer.generator
    assert torch.equal(default.get_state(), RouterTrainer(ape.router, cfg, rank=0).generator.get_state())
    assert not torch.equal(default.get_state(), ConcurrentTrainer(ape, cfg, rank=1).router_trainer.generator.get_state())
