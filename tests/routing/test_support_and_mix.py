"""Support-aware routing (novelty scores, calibrated fallback), the mixed prediction and the
multi-seed aggregation of the bench."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apekit.bench.seeds import aggregate_rows, paired_interval
from apekit.interfaces import SceneFeatures
from apekit.routing.base import Candidates, Router
from apekit.routing.mixing import mix_candidates
from apekit.routing.novelty import EmbeddingKNN, KinematicRange, SupportAwareRouter, history_kinematics
from apekit.testing import random_batch


class PreferDeep(Router):
    name = "deep"

    def score(self, features, batch, candidates):
        s = torch.zeros(candidates.probabilities.shape[:2])
        s[:, 0] = 1.0
        return s


def _cands(B, E=2, K=3, F=4):
    return Candidates(torch.randn(B, E, K, F, 2), torch.softmax(torch.randn(B, E, K), -1), ("mtr", "constvel")[:E])


def test_knn_novelty_flags_embeddings_far_from_training_and_router_falls_back():
    torch.manual_seed(0)
    train = torch.randn(200, 8)
    batches = [train[i:i + 50] for i in range(0, 200, 50)]
    knn = EmbeddingKNN(k=5).fit(lambda b: SceneFeatures(center=b), batches)
    near, far = SceneFeatures(center=torch.randn(10, 8)), SceneFeatures(center=torch.randn(10, 8) + 8.0)
    assert (knn.score(far, None) > knn.score(near, None).max()).all()
    router = SupportAwareRouter(PreferDeep(), knn, quantile=0.9).calibrate(
        lambda b: SceneFeatures(center=b), [torch.randn(100, 8)])
    both = SceneFeatures(center=torch.cat([near.center, far.center]))
    choice = router.select(both, None, _cands(20)).choice
    assert (choice[10:] == 1).all()  # outside the support: the rule expert (last candidate)
    assert (choice[:10] == 0).float().mean() >= 0.7  # inside: the inner router's choice
    with pytest.raises(RuntimeError, match="calibrate"):
        SupportAwareRouter(PreferDeep(), knn).select(both, None, _cands(20))


def test_kinematic_range_is_zero_inside_and_grows_outside():
    batch = random_batch(16, past_len=11, future_len=8, seed=1)
    kin = KinematicRange().fit(None, [batch])
    assert torch.equal(kin.score(None, batch), torch.zeros(16))
    fast = random_batch(16, past_len=11, future_len=8, seed=1)
    d = fast["input_dict"]
    d["obj_trajs"] = d["obj_trajs"].clone()
    from apekit.data.layout import AgentColumns

    cols = AgentColumns.of(d["obj_trajs"])
    d["obj_trajs"][..., cols.velocity] *= 10.0  # ten times faster than anything seen
    assert (history_kinematics(fast)[:, 0] >= history_kinematics(batch)[:, 0]).all()
    assert (kin.score(None, fast) > 0).float().mean() > 0.5


def test_mix_takes_the_most_probable_joint_modes_and_renormalises():
    c = _cands(5, E=2, K=3)
    scores = torch.tensor([[10.0, -10.0]]).expand(5, 2)
    mixed = mix_candidates(c, scores, 3)
    # expert 0 has (almost) all the weight: its modes, by probability
    order = c.probabilities[:, 0].argsort(dim=1, descending=True)
    assert torch.equal(mixed.trajectories, c.trajectories[torch.arange(5)[:, None], 0, order])
    assert torch.allclose(mixed.probabilities.sum(1), torch.ones(5))
    with pytest.raises(ValueError):
        mix_candidates(c, scores, 7)


def test_aggregate_rows_and_paired_interval():
    rows = [[{"method": "a", "test": "t", "train": "s", "minADE": 1.0, "mAP": None}],
            [{"method": "a", "test": "t", "train": "s", "minADE": 3.0, "mAP": None}]]
    agg = aggregate_rows(rows)
    assert agg[0]["minADE"] == 2.0 and agg[0]["minADE_std"] == 1.0 and agg[0]["seeds"] == 2 and agg[0]["mAP"] is None
    rng = np.random.default_rng(0)
    mean, lo, hi = paired_interval([rng.normal(-1.0, 0.1, 200), rng.normal(-1.0, 0.1, 200)])
    assert lo < mean < hi < 0
    mean, lo, hi = paired_interval([rng.normal(0.0, 1.0, 50)])
    assert lo < 0 < hi


def test_net_kinematics_shrug_off_position_noise_that_inflates_step_speeds():
    from apekit.data.layout import AgentColumns
    from apekit.routing.novelty import net_kinematics

    clean = random_batch(32, past_len=11, future_len=8, seed=4)
    noisy = random_batch(32, past_len=11, future_len=8, seed=4)
    d = noisy["input_dict"]
    cols = AgentColumns.of(d["obj_trajs"])
    d["obj_trajs"] = d["obj_trajs"].clone()
    g = torch.Generator().manual_seed(0)
    d["obj_trajs"][..., cols.xy] += 0.5 * torch.randn(d["obj_trajs"][..., cols.xy].shape, generator=g)
    net_err = (net_kinematics(noisy)[:, 0] - net_kinematics(clean)[:, 0]).abs().median()
    path_err = (history_kinematics(noisy)[:, 4] - history_kinematics(clean)[:, 4]).abs().median()
    assert net_err < 1.0  # m/s: noise of 0.5 m over ~1 s of history
    assert path_err > 3.0  # m: the summed step lengths pick up the noise at every step


class _ForecastAt:
    """A stand-in deep expert whose modes all move along +x at ``speed`` m/s."""

    def __init__(self, speed, K=3, F=20, dt=0.1):
        self.speed, self.K, self.F, self.dt = speed, K, F, dt

    def decode(self, features, batch):
        from apekit.interfaces import Prediction

        B = features.center.shape[0]
        t = torch.arange(1, self.F + 1, dtype=torch.float32) * self.dt
        traj = torch.zeros(B, self.K, self.F, 2)
        traj[..., 0] = self.speed[:, None, None] * t
        return Prediction(traj, torch.full((B, self.K), 1.0 / self.K), expert="stub")


def test_forecast_consistency_flags_forecasts_that_ignore_the_observed_speed():
    from apekit.routing.novelty import ForecastConsistency, net_kinematics

    batch = random_batch(16, past_len=11, future_len=20, seed=2)
    observed = net_kinematics(batch)[:, 0]
    feats = SceneFeatures(center=torch.zeros(16, 4))
    follows = ForecastConsistency(_ForecastAt(observed)).score(feats, batch)
    assert follows.max() < 1e-3  # some mode continues the observed speed: consistent
    slow = ForecastConsistency(_ForecastAt(observed * 0.3)).score(feats, batch)
    expected = 0.7 * observed / (observed + 1.0)
    assert torch.allclose(slow, expected, atol=1e-4)  # dimensionless: |v_k − v| / (v + 1 m/s)
    with pytest.raises(ValueError, match="horizons_s"):
        ForecastConsistency(_ForecastAt(observed), horizons_s=0.0)
    with pytest.raises(ValueError, match="SceneFeatures"):
        ForecastConsistency(_ForecastAt(observed)).score(None, batch)


class _Fixed:
    def __init__(self, name, values):
        self.name, self.values = name, values

    def score(self, features, batch):
        return self.values


def test_joined_support_falls_back_when_any_score_is_outside():
    from apekit.routing.novelty import make_novelties

    a = _Fixed("a", torch.tensor([0.0, 5.0, 0.0, 0.0]))
    b = _Fixed("b", torch.tensor([0.0, 0.0, 5.0, 0.0]))
    router = SupportAwareRouter(PreferDeep(), [a, b], quantile=1.0)
    assert router.name == "deep+a+b"
    router.thresholds = [1.0, 1.0]
    assert router.select(None, None, _cands(4)).choice.tolist() == [0, 1, 1, 0]
    with pytest.raises(ValueError, match="known"):
        make_novelties("kin+")
    with pytest.raises(ValueError, match="unknown novelty"):
        make_novelties("kin+nope")
    assert [n.name for n in make_novelties("kin+net")] == ["kin", "net"]
