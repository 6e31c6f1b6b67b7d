"""Support-aware routing (novelty scores, calibrated fallback), the mixed prediction and the
multi-seed aggregation of the bench."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import apekit
from apekit.bench.seeds import aggregate_rows, paired_interval
from apekit.interfaces import SceneFeatures
from apekit.routing.base import Candidates, Router
from apekit.routing.ensemble import APE, APEOutput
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


def test_forecast_consistency_reads_the_routed_candidates_instead_of_decoding_again():
    """Inside the router the deep expert's forecast is already among the candidates: the score
    reads it there (padded modes and all) and equals the decoded one; the expert is not run."""
    from apekit.routing.base import stack_candidates
    from apekit.routing.novelty import ForecastConsistency, net_kinematics

    batch = random_batch(12, past_len=11, future_len=20, seed=4)
    observed = net_kinematics(batch)[:, 0]
    feats = SceneFeatures(center=torch.zeros(12, 4))
    expert = _ForecastAt(observed * torch.linspace(0.2, 1.5, 12), K=3)
    expert.name = "stub"
    deep = expert.decode(feats, batch)
    rule = _ForecastAt(observed, K=6).decode(feats, batch)  # pads the stub's modes to 6
    rule.expert = "constvel"
    cands = stack_candidates([deep, rule])
    decoded = ForecastConsistency(expert).score(feats, batch)
    calls = []
    expert.decode = lambda *a: calls.append(a)  # would return None: must not be called
    from_candidates = ForecastConsistency(expert).score(None, batch, cands)
    assert not calls
    assert torch.equal(from_candidates, decoded) and decoded.max() > 0.1


class _ForecastAlong(_ForecastAt):
    """A stand-in deep expert whose modes all move at constant ``velocity`` ([B, 2] m/s)."""

    def __init__(self, velocity, **kw):
        super().__init__(velocity.norm(dim=-1), **kw)
        self.velocity = velocity

    def decode(self, features, batch):
        p = super().decode(features, batch)
        t = torch.arange(1, self.F + 1, dtype=torch.float32) * self.dt
        p.trajectories[...] = self.velocity[:, None, None, :] * t[None, None, :, None]
        return p


def test_direction_aware_consistency_flags_the_right_speed_in_the_wrong_direction():
    from apekit.routing.novelty import ForecastConsistency, make_novelty, net_kinematics, net_velocity

    batch = random_batch(16, past_len=11, future_len=20, seed=2)
    v = net_velocity(batch)
    assert torch.allclose(v.norm(dim=-1), net_kinematics(batch)[:, 0], atol=1e-5)
    feats = SceneFeatures(center=torch.zeros(16, 4))
    dcons = make_novelty("dcons", expert=_ForecastAlong(v))
    assert dcons.name == "dcons" and dcons.direction
    assert dcons.score(feats, batch).max() < 1e-3  # continues the observed velocity
    turned = torch.stack([-v[:, 1], v[:, 0]], dim=1)  # same speed, 90 degrees off
    speed_only = ForecastConsistency(_ForecastAlong(turned)).score(feats, batch)
    vector = ForecastConsistency(_ForecastAlong(turned), direction=True).score(feats, batch)
    speed = v.norm(dim=-1)
    assert speed_only.max() < 1e-3  # `cons` sees nothing wrong
    assert torch.allclose(vector, 2 ** 0.5 * speed / (speed + 1.0), atol=1e-4)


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
    from apekit.routing.novelty import needs_bootstrap

    assert needs_bootstrap(["kin", "cons+bs"]) and not needs_bootstrap(["kin", "cons", "bsx"])


def _loop_history(batch):
    """Plain-loop reference of history_kinematics and net_kinematics for the centre agents."""
    import math

    from apekit.data.layout import AgentColumns, dt_s

    d = batch["input_dict"]
    cols = AgentColumns.of(d["obj_trajs"])
    dts = dt_s(batch)
    hist, net = [], []
    for b in range(d["obj_trajs"].shape[0]):
        i = int(d["track_index_to_predict"][b])
        rows, valid, dt = d["obj_trajs"][b, i], d["obj_trajs_mask"][b, i].bool(), float(dts[b])
        T = rows.shape[0]
        v = [float(rows[t, cols.velocity].norm()) if valid[t] else 0.0 for t in range(T)]
        ts = [t for t in range(T) if valid[t]]
        current = v[ts[-1]] if ts else v[0]
        pairs = [t for t in range(1, T) if valid[t] and valid[t - 1]]
        acc = sum(abs(v[t] - v[t - 1]) / dt for t in pairs) / max(len(pairs), 1)
        h = [math.atan2(float(rows[t, cols.heading_sin]), float(rows[t, cols.heading_cos])) for t in range(T)]
        yaw = max([abs((h[t] - h[t - 1] + math.pi) % (2 * math.pi) - math.pi) / dt
                   for t in pairs if v[t] > 0.5 and v[t - 1] > 0.5] or [0.0])
        path = sum(float((rows[t, cols.xy] - rows[t - 1, cols.xy]).norm()) for t in pairs)
        hist.append([current, max(v), acc, yaw, path])
        first, last = (ts[0], ts[-1]) if ts else (T - 1, 0)
        first, last = min(first, T - 1), max(last, 0)
        mids = [t for t in ts if t <= (first + last) // 2]
        mid = mids[-1] if mids else 0
        p0, pm, p1 = rows[first, cols.xy], rows[mid, cols.xy], rows[last, cols.xy]
        elapsed = max(last - first, 1) * dt
        a, c = pm - p0, p1 - pm
        turn = abs(math.atan2(float(a[0] * c[1] - a[1] * c[0]), float((a * c).sum())))
        if not (float(a.norm()) > 0.5 and float(c.norm()) > 0.5):
            turn = 0.0
        net.append([float((p1 - p0).norm()) / elapsed, turn / elapsed])
    return torch.tensor(hist), torch.tensor(net)


def test_history_and_net_kinematics_match_a_plain_loop():
    from apekit.routing.novelty import net_kinematics

    batch = random_batch(12, past_len=11, future_len=8, seed=9)
    d = batch["input_dict"]
    mask = d["obj_trajs_mask"].clone()
    mask[0, :, :3] = False  # late start
    mask[1, :, -2:] = False  # early end: the last valid step is not the current one
    mask[2, :, 4] = False  # a hole
    d["obj_trajs_mask"] = mask
    d["dt_s"] = torch.full((12,), 0.2)
    hist, net = _loop_history(batch)
    assert torch.allclose(history_kinematics(batch), hist, atol=1e-4, rtol=1e-4)
    assert torch.allclose(net_kinematics(batch), net, atol=1e-4, rtol=1e-4)


def test_consistency_reads_the_forecast_at_each_horizon_in_steps_of_dt():
    from apekit.routing.novelty import ForecastConsistency, net_kinematics

    batch = random_batch(6, past_len=11, future_len=40, seed=2)
    batch["input_dict"]["dt_s"] = torch.full((6,), 0.2)
    v = net_kinematics(batch)[:, 0]

    class Accelerating(_ForecastAt):  # speed v for 1 s, then twice as fast
        def decode(self, features, batch):
            p = super().decode(features, batch)
            t = torch.arange(1, self.F + 1, dtype=torch.float32) * self.dt
            x = torch.where(t <= 1.0, self.speed[:, None] * t, self.speed[:, None] * (2 * t - 1.0))
            p.trajectories[..., 0] = x[:, None, :]
            return p

    expert = Accelerating(v, F=40, dt=0.2)
    feats = SceneFeatures(center=torch.zeros(6, 4))
    assert ForecastConsistency(expert, horizons_s=(1.0,)).score(feats, batch).max() < 1e-4  # 5 steps of 0.2 s
    at3 = ForecastConsistency(expert, horizons_s=(3.0,)).score(feats, batch)  # mean speed 5/3 v over 3 s
    assert torch.allclose(at3, (2.0 / 3.0) * v / (v + 1.0), atol=1e-4)
    both = ForecastConsistency(expert, horizons_s=(1.0, 3.0)).score(feats, batch)
    assert torch.allclose(both, at3, atol=1e-6)  # the worst horizon counts


def test_support_router_validates_quantile_and_calibration_input():
    knn = EmbeddingKNN(k=2).fit(lambda b: SceneFeatures(center=b), [torch.randn(10, 3)])
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="quantile"):
            SupportAwareRouter(PreferDeep(), knn, quantile=bad)
    for ok in (0.0, 1.0):
        SupportAwareRouter(PreferDeep(), knn, quantile=ok)
    with pytest.raises(ValueError, match="no samples"):
        SupportAwareRouter(PreferDeep(), [knn, knn]).calibrate(lambda b: SceneFeatures(center=b), [])
    with pytest.raises(ValueError, match="at least one"):
        SupportAwareRouter(PreferDeep(), [])


def test_mix_weights_experts_by_the_tempered_softmax_times_mode_probability():
    """Against a hand computation: joint weight softmax(scores / T)_e · p_ek (p renormalised per
    expert), the k largest kept and renormalised; k is checked against E·K."""
    traj = torch.arange(2 * 2 * 3 * 2, dtype=torch.float32).reshape(1, 2, 2, 3, 2)
    probs = torch.tensor([[[0.6, 0.2], [0.9, 0.1]]])  # expert 0's modes sum to 0.8: renormalised
    cands = Candidates(traj, probs, ("deep", "rule"))
    scores = torch.tensor([[1.0, 0.0]])
    for temperature in (1.0, 0.5, 3.0):
        w = torch.softmax(scores / temperature, dim=1)[0]
        joint = torch.stack([w[0] * 0.75, w[0] * 0.25, w[1] * 0.9, w[1] * 0.1])
        order = joint.argsort(descending=True)[:3]
        mixed = mix_candidates(cands, scores, 3, temperature=temperature)
        assert torch.allclose(mixed.probabilities[0], joint[order] / joint[order].sum(), atol=1e-6)
        assert torch.equal(mixed.trajectories[0], traj.reshape(4, 3, 2)[order])
    for bad in (0, 5):
        with pytest.raises(ValueError, match=r"k must be in \[1, 4\]"):
            mix_candidates(cands, scores, bad)
    with pytest.raises(ValueError, match="temperature"):
        mix_candidates(cands, scores, 2, temperature=0.0)
    # the default temperature is 1: the plain softmax of the scores
    w = torch.softmax(scores, dim=1)[0]
    joint = torch.stack([w[0] * 0.75, w[0] * 0.25, w[1] * 0.9, w[1] * 0.1])
    order = joint.argsort(descending=True)[:3]
    assert torch.allclose(mix_candidates(cands, scores, 3).probabilities[0], joint[order] / joint[order].sum(), atol=1e-6)


def test_mix_gives_an_expert_without_probability_mass_no_weight():
    """An expert whose modes all carry probability 0 (a failed or empty prediction) adds no
    weight and no NaN: the output comes from the other expert."""
    traj = torch.randn(2, 2, 2, 3, 2)
    probs = torch.tensor([[[0.0, 0.0], [0.7, 0.3]], [[0.5, 0.5], [0.0, 0.0]]])
    mixed = mix_candidates(Candidates(traj, probs, ("deep", "rule")), torch.zeros(2, 2), 2)
    assert torch.isfinite(mixed.probabilities).all()
    assert torch.allclose(mixed.probabilities, torch.tensor([[0.7, 0.3], [0.5, 0.5]]))
    assert torch.equal(mixed.trajectories[0], traj[0, 1]) and torch.equal(mixed.trajectories[1], traj[1, 0])


def test_knn_score_equals_a_brute_force_reference_over_chunks_and_a_strided_reference():
    """Mean distance to the k nearest standardised training embeddings, computed by hand; the
    same for any chunk size; a reference larger than max_reference is strided evenly (first and
    last kept); k is capped by the reference size; the score comes back on the input's device."""
    torch.manual_seed(1)
    train = torch.randn(37, 4) * torch.tensor([1.0, 5.0, 0.2, 3.0]) + 2.0
    query = torch.randn(9, 4) * 3.0
    enc = lambda b: SceneFeatures(center=b)  # noqa: E731
    mean, std = train.mean(0), train.std(0)
    ref, q = (train - mean) / std, (query - mean) / std
    dist = ((q[:, None, :] - ref[None, :, :]) ** 2).sum(-1).sqrt()
    expected = dist.sort(dim=1).values[:, :4].mean(1)
    for chunk in (1, 4, 1024):
        knn = EmbeddingKNN(k=4, chunk=chunk).fit(enc, [train[:20], train[20:]])
        got = knn.score(SceneFeatures(center=query), None)
        assert torch.allclose(got, expected, atol=1e-5) and got.shape == (9,)
    strided = EmbeddingKNN(k=2, max_reference=5).fit(enc, [train])
    idx = torch.linspace(0, 36, 5).long()
    assert strided.reference.shape == (5, 4)
    sub = train[idx]
    assert torch.allclose(strided.reference, (sub - sub.mean(0)) / sub.std(0), atol=1e-6)
    capped = EmbeddingKNN(k=50).fit(enc, [train[:3]])  # k > reference: all 3 are averaged
    r3 = (train[:3] - train[:3].mean(0)) / train[:3].std(0)
    q3 = (query - train[:3].mean(0)) / train[:3].std(0)
    assert torch.allclose(capped.score(SceneFeatures(center=query), None),
                          ((q3[:, None] - r3[None]) ** 2).sum(-1).sqrt().mean(1), atol=1e-5)
    assert EmbeddingKNN().fit(enc, [train]).score(SceneFeatures(center=torch.zeros(0, 4)), None).shape == (0,)
    with pytest.raises(RuntimeError, match="before fit"):
        EmbeddingKNN().score(SceneFeatures(center=query), None)
    with pytest.raises(ValueError, match="SceneFeatures"):
        EmbeddingKNN().fit(enc, [train]).score(None, None)


def test_kinematic_range_score_is_the_largest_excess_in_training_standard_deviations():
    feats = {}

    def features(batch):
        return feats[batch]

    feats["train"] = torch.tensor([[0.0, 10.0], [2.0, 20.0], [4.0, 30.0]])  # std 2 and 10
    feats["query"] = torch.tensor([[1.0, 15.0],    # inside both: 0
                                   [7.0, 25.0],    # 3 above the first max: 1.5 std
                                   [3.0, -10.0],   # 20 below the second min: 2 std
                                   [-2.0, 45.0]])  # 1 std below, 1.5 std above: the larger
    kin = KinematicRange(features, name="custom").fit(None, ["train"])
    assert torch.allclose(kin.score(None, "query"), torch.tensor([0.0, 1.5, 2.0, 1.5]))
    feats["flat"] = torch.ones(4, 2)
    flat = KinematicRange(features).fit(None, ["flat"])
    assert torch.allclose(flat.scale, torch.full((2,), 1e-3))  # a constant feature: floor of the scale
    with pytest.raises(RuntimeError, match="before fit"):
        KinematicRange(features).score(None, "query")


def test_calibrated_threshold_is_the_quantile_and_a_score_at_it_stays_inside():
    class Value:
        name = "v"

        def score(self, features, batch):
            return features.center[:, 0]

    router = SupportAwareRouter(PreferDeep(), Value(), quantile=0.75)
    router.calibrate(lambda b: SceneFeatures(center=b), [torch.arange(0.0, 5.0)[:, None], torch.arange(5.0, 9.0)[:, None]])
    assert router.threshold == pytest.approx(6.0) and router.thresholds == [pytest.approx(6.0)]
    assert router.novelty.name == "v" and router.config == {"quantile": 0.75, "novelty": "v", "per_sample": True}
    feats = SceneFeatures(center=torch.tensor([[5.9], [6.0], [6.1]]))
    assert router.novel(feats, None).tolist() == [False, False, True]  # above, not at, the threshold
    scores = router.score(feats, None, _cands(3))
    assert torch.equal(scores.argmax(1), torch.tensor([0, 0, 1]))
    assert scores[2, 1] == pytest.approx(2.0)  # lifted to the inner router's best + 1


def test_make_novelty_builds_each_family_and_names_what_it_needs():
    from apekit.routing.novelty import (NOVELTY_SCORES, EnsembleDisagreement, ForecastConsistency, make_novelty,
                                        net_kinematics)

    expert = object()
    assert make_novelty("knn").name == "knn" and isinstance(make_novelty("knn"), EmbeddingKNN)
    kin, net = make_novelty("kin"), make_novelty("net")
    assert kin.features is history_kinematics and net.features is net_kinematics and net.name == "net"
    cons, dcons = make_novelty("cons", expert=expert), make_novelty("dcons", expert=expert)
    assert isinstance(cons, ForecastConsistency) and not cons.direction and cons.expert is expert
    assert dcons.direction and dcons.name == "dcons" and cons.name == "cons"
    bs = make_novelty("bs", bootstrap_router="members")
    assert isinstance(bs, EnsembleDisagreement) and bs.router == "members"
    for name, match in (("cons", "deep expert"), ("dcons", "deep expert"), ("bs", "bootstrap router"),
                        ("nope", "unknown novelty")):
        with pytest.raises(ValueError, match=match):
            make_novelty(name)
    assert set(NOVELTY_SCORES) == {"knn", "kin", "net", "bs", "cons", "dcons"}


def _editable_history(B: int, seed: int):
    """A random batch whose agent features and mask may be edited in place; returns
    ``(batch, obj_trajs, obj_trajs_mask, columns, dt seconds, centre track indices)``."""
    from apekit.data.layout import AgentColumns, dt_s

    batch = random_batch(B, past_len=11, future_len=8, seed=seed)
    d = batch["input_dict"]
    obj, mask = d["obj_trajs"].clone(), d["obj_trajs_mask"].clone()
    d["obj_trajs"], d["obj_trajs_mask"] = obj, mask
    return batch, obj, mask, AgentColumns.of(obj), float(dt_s(batch)[0]), d["track_index_to_predict"].long()


def test_net_turn_rate_yaw_rate_and_a_single_valid_step_on_known_histories():
    """Sample 0 drives along (1, 1) at 10 m/s to step 5, then turns 90° left for 5 more steps,
    seen from step 1: net turn π/2 over 9 steps, yaw rate π/2 per step, net speed |Δp| / 9 dt. Sample 1 is seen at its
    first history step only: no motion, whatever the zeroed invalid steps hold."""
    from apekit.routing.novelty import net_kinematics, net_velocity

    batch, obj, mask, cols, dt, idx = _editable_history(2, seed=3)
    u, v = torch.tensor([1.0, 1.0]) / 2 ** 0.5, torch.tensor([-1.0, 1.0]) / 2 ** 0.5
    step = 10.0 * dt
    xy = torch.stack([u * step * k if k <= 5 else u * step * 5 + v * step * (k - 5) for k in range(11)])
    heading = torch.tensor([torch.pi / 4 if k <= 5 else 3 * torch.pi / 4 for k in range(11)])
    vel = torch.stack([u * 10.0 if k <= 5 else v * 10.0 for k in range(11)])
    row = obj[0, idx[0]]
    row[:, cols.xy], row[:, cols.velocity] = xy, vel
    row[:, cols.heading_sin], row[:, cols.heading_cos] = heading.sin(), heading.cos()
    mask[0, idx[0]] = True
    mask[0, idx[0], 0] = False  # first valid step 1: 9 steps of history (an elapsed time other than 1 s)
    obj[1, idx[1], :] = 0.0
    obj[1, idx[1], 0, cols.xy] = torch.tensor([3.0, 4.0])
    mask[1, idx[1]] = False
    mask[1, idx[1], 0] = True
    net = net_kinematics(batch)
    elapsed = 9 * dt
    assert net[0, 0] == pytest.approx(float((xy[10] - xy[1]).norm()) / elapsed, rel=1e-5)
    assert net[0, 1] == pytest.approx((torch.pi / 2) / elapsed, rel=1e-5)
    assert history_kinematics(batch)[0, 3] == pytest.approx((torch.pi / 2) / dt, rel=1e-4)
    assert torch.allclose(net_velocity(batch)[1], torch.zeros(2)) and net[1, 0] == 0.0


class _FirstColumn:
    """A novelty score: the first embedding column."""

    name = "v"

    def score(self, features, batch):
        return features.center[:, 0]


class _FixedScores(Router):
    """Two samples' fixed scores over three candidates."""

    name = "fixed"

    def score(self, features, batch, candidates):
        return torch.tensor([[3.0, 1.0, 2.0], [0.5, 4.0, -1.0]])


def test_support_router_keeps_every_inner_score_inside_and_lifts_only_the_rule_outside():
    router = SupportAwareRouter(_FixedScores(), _FirstColumn(), quantile=1.0)
    router.thresholds = [0.0]
    cands = Candidates(torch.zeros(2, 3, 1, 4, 2), torch.ones(2, 3, 1), ("mtr", "wayformer", "constvel"))
    scores = router.score(SceneFeatures(center=torch.tensor([[-1.0], [1.0]])), None, cands)
    assert torch.equal(scores[0], torch.tensor([3.0, 1.0, 2.0]))  # inside: the inner router's scores
    assert torch.equal(scores[1], torch.tensor([0.5, 4.0, 5.0]))  # outside: the rule lifted above the best


def test_the_set_level_only_router_keeps_the_inner_choices_and_reports_the_same_flags():
    per_sample = SupportAwareRouter(_FixedScores(), _FirstColumn(), quantile=1.0)
    with pytest.raises(RuntimeError, match="calibrate"):
        per_sample.set_level_only().select(SceneFeatures(center=torch.zeros(2, 1)), None, None)
    per_sample.thresholds = [0.0]
    only = per_sample.set_level_only()
    assert only.name == "fixed+v@set-only" and not only.per_sample and only.thresholds == [0.0]
    assert only.thresholds is not per_sample.thresholds  # a copy: recalibrating one leaves the other
    cands = Candidates(torch.zeros(2, 3, 1, 4, 2), torch.ones(2, 3, 1), ("mtr", "wayformer", "constvel"))
    features = SceneFeatures(center=torch.tensor([[-1.0], [1.0]]))
    a, b = per_sample.select(features, None, cands), only.select(features, None, cands)
    assert a.choice.tolist() == [0, 2] and b.choice.tolist() == [0, 1]  # the inner router's argmax
    assert torch.equal(b.scores, torch.tensor([[3.0, 1.0, 2.0], [0.5, 4.0, -1.0]]))
    assert torch.equal(a.outside_support, b.outside_support) and b.outside_support.tolist() == [False, True]


def test_mean_acceleration_is_the_mean_speed_change_over_dt():
    batch, obj, mask, cols, dt, idx = _editable_history(1, seed=5)
    i = int(idx[0])
    mask[0, i] = True
    obj[0, i, :, cols.velocity] = torch.stack([torch.arange(11.0) * 0.25, torch.zeros(11)], dim=1)  # +0.25 m/s a step
    kin = history_kinematics(batch)[0]
    assert kin[0] == pytest.approx(2.5) and kin[1] == pytest.approx(2.5)  # current and max speed
    assert kin[2] == pytest.approx(0.25 / dt, rel=1e-5)  # m/s²


def test_net_turn_rate_splits_the_seen_history_at_its_middle_step():
    """Seen from step 2 to step 10 (middle step 6): along u to step 6, then along v ⟂ u — the
    two halves are 90° apart. Splitting at step 5 instead would give atan(4) ≈ 1.33 rad."""
    from apekit.routing.novelty import net_kinematics

    batch, obj, mask, cols, dt, idx = _editable_history(1, seed=4)
    u, v = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])
    step = 10.0 * dt
    xy = torch.stack([u * step * k if k <= 6 else u * step * 6 + v * step * (k - 6) for k in range(11)])
    xy = xy - xy[10]  # the centre agent at the origin at its current step
    row = obj[0, idx[0]]
    row[:, cols.xy] = xy
    mask[0, idx[0]] = True
    mask[0, idx[0], :2] = False
    row[:2] = 0.0
    elapsed = 8 * dt
    assert net_kinematics(batch)[0, 1] == pytest.approx((torch.pi / 2) / elapsed, rel=1e-5)


def _stand_in_deep(future_len: int):
    """A deep expert whose scene embedding is the centre agent's current velocity and whose one
    mode stays put."""
    from apekit.interfaces import DeepExpert, Prediction

    class StandInDeep(DeepExpert):
        name, num_modes, embedding_dim = "deep", 1, 2

        def __init__(self) -> None:
            super().__init__()
            self.future_len, self.config = future_len, {}
            self.w = torch.nn.Parameter(torch.ones(()))

        def encode(self, batch):
            from apekit.data.layout import AgentColumns

            obj = batch["input_dict"]["obj_trajs"]
            return SceneFeatures(center=obj[:, 0, -1, AgentColumns.of(obj).velocity].float() * self.w)

        def decode(self, features, batch):
            B = features.center.shape[0]
            return Prediction(torch.zeros(B, 1, future_len, 2) * self.w, torch.ones(B, 1), expert=self.name)

        def loss(self, batch, prediction):
            return {"loss": prediction.trajectories.sum() * 0.0}

    return StandInDeep()


def test_support_aware_calibrates_on_batch_lists_or_factories_and_needs_a_deep_expert():
    import apekit
    from apekit.routing.ensemble import APE
    from apekit.routing.novelty import support_aware

    train = [random_batch(12, past_len=11, future_len=8, seed=s) for s in (1, 2)]
    val = [random_batch(12, past_len=11, future_len=8, seed=s) for s in (3, 4)]
    ape = APE([_stand_in_deep(8), apekit.create_expert("constvel", future_len=8)], PreferDeep())
    from_lists = support_aware(ape, "knn+kin", train_batches=train, val_batches=val, quantile=0.95)
    from_factories = support_aware(ape, "knn+kin", train_batches=lambda: iter(train), val_batches=lambda: iter(val),
                                   quantile=0.95)
    assert from_lists.thresholds == from_factories.thresholds
    assert from_lists.thresholds[0] > 0.0 == from_lists.thresholds[1]  # kNN distances; kin in range at 0.95
    from apekit.routing.novelty import DEFAULT_SUPPORT_QUANTILE

    assert support_aware(ape, "kin", train_batches=train, val_batches=val).quantile == DEFAULT_SUPPORT_QUANTILE == 0.99
    assert from_lists.threshold == from_lists.thresholds[0]  # the first score's
    rules = APE([apekit.create_expert("constvel", future_len=8), apekit.create_expert("constacc", future_len=8)],
                PreferDeep())
    with pytest.raises(ValueError, match="needs a deep expert"):
        support_aware(rules, "kin", train_batches=train, val_batches=val)


def test_a_support_aware_decision_reports_which_samples_were_outside():
    router = SupportAwareRouter(PreferDeep(), _Fixed("v", torch.tensor([0.5, 2.0, 1.0, 3.0])), quantile=1.0)
    router.thresholds = [1.0]
    cands = _cands(4)
    dec = router.select(None, None, cands)
    assert dec.outside_support.tolist() == [False, True, False, True]  # above, not at, the threshold
    assert dec.choice.tolist() == [0, 1, 0, 1]
    assert torch.equal(dec.scores, router.score(None, None, cands))
    assert torch.equal(dec.prediction.trajectories, cands.trajectories[torch.arange(4), dec.choice])
    assert PreferDeep().select(None, None, cands).outside_support is None


def test_a_predictions_mixed_modes_are_the_benchs_mix_of_its_candidates_and_scores():
    """``APEOutput.mixed()`` (what a user gets from ``APE.predict``) is ``mix_candidates`` of the
    output's own candidates and router scores — the function the bench's ``APE (<deep>, mix)`` row
    scores — with k defaulting to the candidates' K; the rule expert's one real mode enters the
    six output modes when the router prefers it."""
    torch.manual_seed(0)
    F = 12
    mtr = apekit.create_expert("mtr", variant="small", future_len=F, num_input_attr_agent=18 + 11)
    cv = apekit.create_expert("constvel", future_len=F)
    router = apekit.create_router("learned", embedding_dim=mtr.embedding_dim, future_len=F, num_modes=6, width=16)
    out = APE([mtr, cv], router).predict(random_batch(5, past_len=11, future_len=F, seed=3))
    mixed = out.mixed()
    ref = mix_candidates(out.candidates, out.scores, 6)
    assert mixed.trajectories.shape == (5, 6, F, 2) and mixed.probabilities.shape == (5, 6)
    assert torch.equal(mixed.trajectories, ref.trajectories) and torch.equal(mixed.probabilities, ref.probabilities)
    assert torch.allclose(mixed.probabilities.sum(1), torch.ones(5))
    assert out.mixed(3, temperature=0.5).trajectories.shape == (5, 3, F, 2)
    # the router strongly prefers the rule expert: its mode (probability 1) is the first output mode
    prefer_rule = type(out)(out.prediction, out.choice, torch.tensor([[-5.0, 5.0]]).expand(5, 2), out.candidates,
                            out.features, out.deep_prediction).mixed()
    assert torch.equal(prefer_rule.trajectories[:, 0], out.candidates.trajectories[:, 1, 0])


def test_compose_output_is_the_mix_except_where_it_falls_back_to_the_rule_expert():
    """``compose_output``: the composed modes where ``fallback`` is false, the rule expert's (the
    last candidate's) own modes and probabilities where it is true; shapes checked."""
    from apekit.routing.output_mode import compose_output

    torch.manual_seed(1)
    cands = Candidates(torch.randn(4, 2, 3, 5, 2), torch.rand(4, 2, 3) + 0.1, ("deep", "rule"))
    scores = torch.randn(4, 2)
    mixed = mix_candidates(cands, scores, 3)
    fallback = torch.tensor([True, False, True, False])
    out = compose_output(cands, scores, fallback=fallback)
    assert torch.equal(out.trajectories[fallback], cands.trajectories[fallback, -1])
    assert torch.equal(out.probabilities[fallback], cands.probabilities[fallback, -1])
    assert torch.equal(out.trajectories[~fallback], mixed.trajectories[~fallback])
    assert torch.equal(compose_output(cands, scores, fallback=torch.zeros(4, dtype=torch.bool)).trajectories,
                       mixed.trajectories)
    assert compose_output(cands, scores, 2).trajectories.shape == (4, 2, 5, 2)
    with pytest.raises(ValueError, match="k = its 3 modes"):
        compose_output(cands, scores, 2, fallback=fallback)
    with pytest.raises(ValueError, match=r"fallback must be \[B\]"):
        compose_output(cands, scores, fallback=torch.ones(3, dtype=torch.bool))


def test_output_names_parse_and_fall_back_per_sample_per_set_or_never():
    from apekit.routing.output_mode import DEFAULT_OUTPUT, composed_choice, fallback_for, parse_output

    spec = parse_output(DEFAULT_OUTPUT)
    assert (spec.compose, spec.support.spec, spec.support.at_set, spec.support.per_sample) == ("mix", "cons", True, False)
    assert spec.name == "mix+cons@set-only" and spec.inside.name == "mix"
    assert parse_output("mix+cons@set").inside.name == "mix+cons"
    assert parse_output("learned+cons@set").inside.name == "learned+cons"
    assert parse_output("mix").support is None and parse_output("bootstrap").compose == "argmax"
    with pytest.raises(ValueError, match="mix\\+<support entry>"):
        parse_output("mix+")
    outside = np.array([True, False, False, False])
    assert fallback_for(None, outside) is None
    assert fallback_for(parse_output("mix+cons").support, outside).tolist() == outside.tolist()
    only = parse_output("mix+cons@set-only").support
    assert not fallback_for(only, outside, max_share=0.45).any()
    assert fallback_for(only, outside, max_share=0.2).all()
    assert fallback_for(parse_output("mix+cons@set").support, outside, max_share=0.45).tolist() == outside.tolist()
    with pytest.raises(ValueError, match="outside-the-support flags"):
        fallback_for(only, None)
    assert composed_choice(np.array([[0.0, 1.0], [2.0, 1.0]]), np.array([False, True])).tolist() == [1, 1]
    assert composed_choice(np.array([[0.0, 1.0], [2.0, 1.0]]), None).tolist() == [1, 0]


def test_a_deployment_streams_the_default_ape_with_the_support_share_monitor():
    """The default APE batch by batch (``docs/routing.md``): the support-aware router's own
    scores and flags (``set_level_only``), a :class:`SupportShareMonitor` deciding per domain,
    ``APEOutput.mixed(fallback=...)``: the mix while the domain stays, the rule expert's
    prediction for every sample once it falls back."""
    from apekit.routing.set_fallback import SupportShareMonitor

    router = SupportAwareRouter(PreferDeep(), _Fixed("v", torch.tensor([0.5, 2.0, 3.0, 4.0])), quantile=1.0)
    router.thresholds = [1.0]
    only = router.set_level_only()
    cands = _cands(4)
    dec = only.select(None, None, cands)
    assert dec.outside_support.tolist() == [False, True, True, True] and dec.choice.tolist() == [0, 0, 0, 0]
    monitor = SupportShareMonitor(min_samples=8)
    assert not monitor.update(dec.outside_support).falls_back  # 4 seen: too few to decide
    assert not monitor.fallback(dec.outside_support).any()
    assert monitor.fallback(dec.outside_support, per_sample=True).tolist() == [False, True, True, True]
    assert monitor.update(dec.outside_support).falls_back  # 6 of 8 outside > 0.45
    mask = monitor.fallback(dec.outside_support)
    assert mask.all()
    out = APEOutput(dec.prediction, dec.choice, dec.scores, cands, None, None, dec.outside_support)
    assert torch.equal(out.mixed(fallback=mask).trajectories, cands.trajectories[:, -1])
    assert torch.equal(out.mixed(fallback=torch.zeros(4, dtype=torch.bool)).trajectories, out.mixed().trajectories)
