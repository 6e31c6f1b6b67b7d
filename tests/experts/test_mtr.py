"""Tests of the MTR expert (apekit_plugins.mtr): building blocks against references, the expert
contract (shapes, masking, invariance, determinism, checkpoints, gradients) and training."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
import torch

from apekit.errors import InvalidValueError, MissingFieldError
from apekit.interfaces import DeepExpert
from apekit.testing import random_batch
from apekit_plugins.mtr import (
    PRESETS,
    MTRExpert,
    create_mtr,
    default_intention_points,
    endpoints_from_batches,
    fit_intention_points,
    resolve_config,
)
from apekit_plugins.mtr.decoder import map_neighbor_mask, nms_select
from apekit_plugins.mtr.layers import PolylineEncoder, knn_neighbors, local_attention, local_attention_pattern
from apekit_plugins.mtr.loss import gmm_nll, positive_queries

torch.set_num_threads(1)

F_TEST = 12
TINY = dict(
    d_model=32, decoder_d_model=32, num_attn_heads=4, num_encoder_layers=2, num_decoder_layers=2,
    num_attn_neighbors=6, num_map_neighbors=5, num_intention_points=16, future_len=F_TEST,
    agent_mlp_channels=32, map_mlp_channels=16,
)


def tiny(**kw) -> MTRExpert:
    return create_mtr("small", **{**TINY, **kw})


def batch(B=3, N=5, R=7, P=6, seed=0, **kw):
    return random_batch(B, num_agents=N, past_len=21, future_len=F_TEST, num_roads=R, num_points=P, seed=seed, **kw)


def slice_batch(b, i):
    """Sample ``i`` of a batch as a batch of one."""
    d = {k: (v[i : i + 1] if isinstance(v, (torch.Tensor, list)) else v) for k, v in b["input_dict"].items()}
    return {"batch_size": 1, "input_dict": d}


# --------------------------------------------------------------------------- building blocks
def test_knn_neighbors_nearest_valid_first():
    g = torch.Generator().manual_seed(1)
    pos = torch.randn(2, 10, 2, generator=g) * 10
    valid = torch.ones(2, 10, dtype=torch.bool)
    valid[0, 3] = valid[1, 7] = False
    idx, ok = knn_neighbors(pos, valid, 4)
    d = torch.cdist(pos, pos)
    for b in range(2):
        for s in range(10):
            if not valid[b, s]:
                assert not ok[b, s].any()
                continue
            cand = [j for j in torch.argsort(d[b, s]).tolist() if valid[b, j]][:4]
            assert idx[b, s].tolist() == cand
            assert idx[b, s, 0] == s and ok[b, s].all()


def _dense_local_reference(q, k, v, idx, ok, H):
    B, S, D = q.shape
    mask = torch.zeros(B, S, S, dtype=torch.bool)
    mask.scatter_(2, idx, ok)
    qh, kh, vh = (t.view(B, S, H, -1).transpose(1, 2) for t in (q, k, v))
    scores = qh @ kh.transpose(-1, -2) / math.sqrt(D // H)
    scores = scores.masked_fill(~mask[:, None], float("-inf"))
    attn = torch.nan_to_num(scores.softmax(-1), nan=0.0)
    return (attn @ vh).transpose(1, 2).reshape(B, S, D)


def test_local_attention_matches_dense_masked_attention():
    g = torch.Generator().manual_seed(2)
    B, S, D, H = 2, 9, 8, 2
    q, k, v = (torch.randn(B, S, D, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(3))
    valid = torch.ones(B, S, dtype=torch.bool)
    valid[1, 5:] = False  # fewer valid tokens than K for sample 1
    idx, ok = knn_neighbors(torch.randn(B, S, 2, generator=g, dtype=torch.float64), valid, 6)
    out = local_attention(q, k, v, local_attention_pattern(idx, ok, H))
    ref = _dense_local_reference(q, k, v, idx, ok, H)
    assert torch.allclose(out, ref, atol=1e-10)
    assert out[1, 5:].abs().max() == 0  # invalid queries: zero, not NaN
    w = torch.randn(B, S, D, generator=g, dtype=torch.float64)
    grads = torch.autograd.grad((out * w).sum(), (q, k, v))
    grads_ref = torch.autograd.grad((ref * w).sum(), (q, k, v))
    for a, r in zip(grads, grads_ref):
        assert torch.allclose(a, r, atol=1e-10)


def test_polyline_encoder_ignores_masked_points_and_zeroes_empty():
    torch.manual_seed(0)
    enc = PolylineEncoder(5, 8, 3, 1, 12)
    pts = torch.randn(2, 4, 6, 5)
    mask = torch.rand(2, 4, 6) > 0.4
    mask[0, 2] = False
    tok, valid = enc(pts, mask)
    pts2 = pts.clone()
    pts2[~mask] = 1e3 * torch.randn(int((~mask).sum()), 5)
    tok2, _ = enc(pts2, mask)
    assert torch.allclose(tok, tok2)
    assert not valid[0, 2] and tok[0, 2].abs().max() == 0
    assert tok.shape == (2, 4, 12)


def test_map_neighbor_mask_picks_nearest_valid():
    g = torch.Generator().manual_seed(3)
    pts = torch.randn(2, 4, 2, generator=g) * 5
    centers = torch.randn(2, 10, 2, generator=g) * 5
    valid = torch.rand(2, 10, generator=g) > 0.3
    valid[1] = False
    valid[1, 0] = True  # one valid polyline only
    m = map_neighbor_mask(pts, centers, valid, 3)
    d = torch.cdist(pts, centers).masked_fill(~valid[:, None], float("inf"))
    for b in range(2):
        for q in range(4):
            n = min(3, int(valid[b].sum()))
            want = set(torch.argsort(d[b, q])[:n].tolist())
            assert set(m[b, q].nonzero().flatten().tolist()) == want


def test_nms_select_suppresses_near_endpoints():
    # endpoints: 0 and 1 are 1 m apart, 2 is far, 3 near 2; scores descending 0 > 1 > 2 > 3
    end = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [10.0, 2.0], [30.0, 0.0]]])
    scores = torch.tensor([[0.4, 0.3, 0.15, 0.1, 0.05]])
    assert nms_select(end, scores, 3, 2.5).tolist() == [[0, 2, 4]]
    # more picks than survivors: filled with the best suppressed, by score
    assert nms_select(end, scores, 5, 2.5).tolist() == [[0, 2, 4, 1, 3]]
    assert nms_select(end, scores, 3, 0.0).tolist() == [[0, 1, 2]]
    # batched: each sample is suppressed on its own
    end2 = torch.cat([end, end.flip(1)])
    scores2 = torch.cat([scores, torch.tensor([[0.05, 0.1, 0.15, 0.3, 0.4]])])
    assert nms_select(end2, scores2, 3, 2.5).tolist() == [[0, 2, 4], [4, 2, 0]]


def test_gmm_nll_matches_torch_distributions():
    g = torch.Generator().manual_seed(4)
    gmm = torch.randn(50, 5, generator=g, dtype=torch.float64)
    gmm[:, 4] = 0.9 * torch.tanh(gmm[:, 4])
    x = torch.randn(50, 2, generator=g, dtype=torch.float64) * 3
    sx, sy, r = gmm[:, 2].exp(), gmm[:, 3].exp(), gmm[:, 4]
    cov = torch.stack([torch.stack([sx * sx, r * sx * sy], -1), torch.stack([r * sx * sy, sy * sy], -1)], -2)
    ref = -torch.distributions.MultivariateNormal(gmm[:, :2], covariance_matrix=cov).log_prob(x)
    assert torch.allclose(gmm_nll(gmm, x), ref, atol=1e-9)


def test_positive_query_uses_last_valid_step():
    ip = torch.tensor([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    gt = torch.zeros(2, 4, 4)
    gt[:, :, 0] = torch.tensor([5.0, 10.0, 15.0, 21.0])
    mask = torch.ones(2, 4, dtype=torch.bool)
    mask[1, 2:] = False  # sample 1 ends at x = 10
    assert positive_queries(gt, mask, ip).tolist() == [2, 1]


# --------------------------------------------------------------------------- intention points
def test_fit_intention_points_recovers_clusters_deterministically():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [40.0, 5.0], [20.0, -30.0]])
    pts = np.concatenate([c + rng.normal(0, 0.5, (200, 2)) for c in centres])
    got = fit_intention_points(pts, k=3, seed=0)
    assert got.shape == (3, 2) and got.dtype == np.float32
    want = centres[np.lexsort((centres[:, 1], centres[:, 0]))]
    assert np.abs(got - want).max() < 0.2
    assert np.array_equal(got, fit_intention_points(pts[::-1], k=3, seed=0))


def test_fit_intention_points_pads_when_too_few():
    pts = np.array([[1.0, 2.0], [1.0, 2.0], [5.0, 0.0]])
    got = fit_intention_points(pts, k=6)
    assert got.shape == (6, 2)
    assert len(np.unique(got, axis=0)) == 6
    for p in ([1.0, 2.0], [5.0, 0.0]):
        assert np.any(np.all(got == np.float32(p), axis=1))
    assert np.array_equal(got, fit_intention_points(pts, k=6))
    with pytest.raises(InvalidValueError):
        fit_intention_points(np.zeros((0, 2)))
    with pytest.raises(InvalidValueError):
        fit_intention_points(np.array([[np.nan, 0.0]]), k=1)
    with pytest.raises(InvalidValueError):
        fit_intention_points(np.zeros((4, 3)), k=2)


def test_endpoints_from_batches_skips_invalid_last_step():
    b1, b2 = batch(B=3, seed=1), batch(B=2, seed=2)
    b1["input_dict"]["center_gt_trajs_mask"][1, -1] = False
    ends = endpoints_from_batches([b1, b2["input_dict"]])
    assert ends.shape == (4, 2)
    np.testing.assert_allclose(ends[1], b1["input_dict"]["center_gt_trajs"][2, -1, :2].numpy())
    with pytest.raises(MissingFieldError):
        endpoints_from_batches([{"input_dict": {}}])


def test_default_intention_points_fan():
    pts = default_intention_points(64, future_len=60)
    assert pts.shape == (64, 2) and np.all(pts[0] == 0)
    assert len(np.unique(pts, axis=0)) == 64
    assert pts[:, 0].max() <= 25.0 * 6.0 + 1e-3 and np.all(pts[1:, 0] > 0)
    assert default_intention_points(5, 10).shape == (5, 2)


# --------------------------------------------------------------------------- configuration
def test_config_presets_and_validation():
    paper = resolve_config("paper")
    assert (paper["d_model"], paper["num_encoder_layers"], paper["future_len"]) == (256, 6, 80)
    assert (paper["agent_mlp_channels"], paper["agent_mlp_layers"], paper["decoder_d_model"]) == (256, 3, 512)
    small = resolve_config("small", {"num_modes": 4})
    assert small["num_modes"] == small["num_motion_modes"] == 4 and small["variant"] == "small"
    assert len(small["intention_points"]) == 64
    json.dumps(paper)  # plain JSON
    with pytest.raises(ValueError, match="num_attn_neigbors"):
        create_mtr("small", num_attn_neigbors=8)
    with pytest.raises(ValueError, match="unknown MTR variant"):
        create_mtr("huge")
    with pytest.raises(ValueError, match="num_motion_modes"):
        resolve_config("small", {"num_motion_modes": 65})
    with pytest.raises(ValueError):
        resolve_config("small", {"num_modes": 3, "num_motion_modes": 4})
    with pytest.raises(InvalidValueError):
        resolve_config("small", {"num_intention_points": 8, "intention_points": [[0.0, 0.0]] * 7})
    assert set(PRESETS) == {"small", "paper"}


# --------------------------------------------------------------------------- the expert
def test_shapes_probabilities_and_contract():
    torch.manual_seed(0)
    m = tiny()
    assert isinstance(m, DeepExpert) and m.embedding_dim == 32
    b = batch()
    feats = m.encode(b)
    assert feats.center.shape == (3, 32)
    assert feats.tokens.shape == (3, 5 + 7, 32) and feats.token_mask.shape == (3, 12)
    p = m.decode(feats, b)
    assert p.expert == "mtr"
    assert p.trajectories.shape == (3, 6, F_TEST, 2) and p.gmm.shape == (3, 6, F_TEST, 5)
    assert p.logits.shape == (3, 6) and p.probabilities.shape == (3, 6)
    assert torch.allclose(p.probabilities.sum(-1), torch.ones(3))
    assert torch.equal(p.gmm[..., :2], p.trajectories)
    assert len(p.extras["layers"]) == 2
    for layer in p.extras["layers"]:
        assert layer["gmm"].shape == (3, 16, F_TEST, 5) and layer["logits"].shape == (3, 16)
    assert p.extras["dense_future"].shape == (3, 5, F_TEST, 4)
    sel = p.extras["selected"]
    assert all(len(set(r)) == 6 for r in sel.tolist())
    last = p.extras["layers"][-1]
    assert torch.equal(p.logits, torch.take_along_dim(last["logits"], sel, 1))
    # σ, ρ within the documented bounds
    assert p.gmm[..., 2:4].min() >= -1.609 - 1e-6 and p.gmm[..., 4].abs().max() <= 0.5
    assert m.predict(b).trajectories.shape == (3, 6, F_TEST, 2)


def test_bad_batches_raise_typed_errors():
    m = tiny()
    b = batch()
    b["input_dict"]["obj_trajs"] = b["input_dict"]["obj_trajs"][..., :-1]
    with pytest.raises(InvalidValueError, match="num_input_attr_agent"):
        m(b)
    b = batch()
    del b["input_dict"]["map_polylines_center"]
    with pytest.raises(MissingFieldError, match="map_polylines_center"):
        m(b)
    b = batch()
    p = m(b)
    b["input_dict"]["center_gt_trajs"] = b["input_dict"]["center_gt_trajs"][:, :-1]
    with pytest.raises(InvalidValueError, match="future_len"):
        m.loss(b, p)


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    m = tiny()
    b = batch()
    m.loss(b, m(b))["loss"].backward()
    missing = [n for n, p in m.named_parameters() if p.grad is None]
    assert not missing, missing
    assert all(torch.isfinite(p.grad).all() for p in m.parameters())


def test_overfits_one_batch():
    torch.manual_seed(0)
    m = tiny(dropout=0.0)
    b = batch(B=4)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    hist = []
    for _ in range(20):
        losses = m.loss(b, m(b))
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        hist.append({k: float(v.detach()) for k, v in losses.items()})
    assert all(math.isfinite(h["loss"]) for h in hist)
    assert hist[-1]["loss"] < 0.8 * hist[0]["loss"]
    assert hist[-1]["loss_gmm"] < 0.6 * hist[0]["loss_gmm"]
    assert hist[-1]["loss_cls"] < hist[0]["loss_cls"]
    assert hist[-1]["loss_dense"] < hist[0]["loss_dense"]


def _empty_scene(b, *, no_map=True, only_center=True, no_gt_sample=None):
    d = b["input_dict"]
    if no_map:
        d["map_polylines_mask"][:] = False
        d["map_polylines"][:] = 0
    if only_center:
        d["obj_trajs_mask"][:, 1:] = False
        d["obj_trajs"][:, 1:] = 0
    if no_gt_sample is not None:
        d["center_gt_trajs_mask"][no_gt_sample] = False
        d["center_gt_trajs"][no_gt_sample] = float("nan")  # invalid ground truth may be anything
        d["obj_trajs_future_mask"][no_gt_sample, 1] = False
        d["obj_trajs_future_state"][no_gt_sample, 1] = float("nan")
    return b


@pytest.mark.parametrize(
    "make",
    [
        lambda: _empty_scene(batch()),  # no valid polyline, only the centre agent
        lambda: _empty_scene(batch(N=1), only_center=False),  # no agent slot besides the centre
        lambda: _empty_scene(batch(), no_map=False, only_center=False, no_gt_sample=1),  # no ground truth
    ],
)
def test_masked_inputs_give_finite_outputs_losses_and_grads(make):
    torch.manual_seed(0)
    m = tiny()
    b = make()
    p = m(b)
    for t in (p.trajectories, p.probabilities, p.gmm, p.logits, p.extras["dense_future"]):
        assert torch.isfinite(t).all()
    losses = m.loss(b, p)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in m.parameters())


def test_masked_agents_and_polylines_do_not_change_the_prediction():
    torch.manual_seed(0)
    m = tiny().eval()
    b = batch(B=2)
    d = b["input_dict"]
    d["obj_trajs_mask"][:, 3] = False
    d["map_polylines_mask"][:, 2] = False
    with torch.no_grad():
        ref = m(b)
        d["obj_trajs"][:, 3] = 50 * torch.randn_like(d["obj_trajs"][:, 3])
        d["obj_trajs_last_pos"][:, 3] = 1.0
        d["map_polylines"][:, 2] = 50 * torch.randn_like(d["map_polylines"][:, 2])
        d["map_polylines_center"][:, 2] = 0.5
        d["map_polylines"][~d["map_polylines_mask"]] = 77.0
        out = m(b)
    assert torch.allclose(ref.gmm, out.gmm, atol=1e-5) and torch.allclose(ref.probabilities, out.probabilities, atol=1e-6)


def test_non_finite_padding_is_ignored():
    torch.manual_seed(0)
    m = tiny().eval()
    b = batch(B=2)
    d = b["input_dict"]
    d["obj_trajs_mask"][:, 4] = False
    d["obj_trajs"][:, 4] = 0
    d["map_polylines_mask"][:, 6] = False
    d["map_polylines"][:, 6] = 0
    with torch.no_grad():
        ref = m(b)
        d["obj_trajs"][~d["obj_trajs_mask"]] = float("nan")
        d["obj_trajs_last_pos"][:, 4] = float("nan")
        d["map_polylines"][~d["map_polylines_mask"]] = float("nan")
        d["map_polylines_center"][:, 6] = float("nan")
        out = m(b)
    assert torch.isfinite(out.gmm).all()
    assert torch.allclose(ref.gmm, out.gmm, atol=1e-5)


def test_batch_size_invariance_in_eval():
    torch.manual_seed(0)
    m = tiny().eval()
    b = batch(B=4, seed=5)
    b["input_dict"]["obj_trajs_mask"][2, 2:] = False  # samples differ in validity too
    with torch.no_grad():
        full = m(b)
        for i in range(4):
            one = m(slice_batch(b, i))
            assert torch.allclose(one.gmm[0], full.gmm[i], atol=1e-4)
            assert torch.allclose(one.probabilities[0], full.probabilities[i], atol=1e-5)


def _train_step_state(seed):
    torch.manual_seed(seed)
    m = tiny(dropout=0.2)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    b = batch()
    loss = m.loss(b, m(b))["loss"]
    loss.backward()
    opt.step()
    return float(loss.detach()), {k: v.clone() for k, v in m.state_dict().items()}


def test_construction_and_training_step_are_deterministic():
    l1, s1 = _train_step_state(7)
    l2, s2 = _train_step_state(7)
    assert l1 == l2
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    l3, _ = _train_step_state(8)
    assert l3 != l1


def test_checkpoint_round_trip_and_intention_points(tmp_path):
    torch.manual_seed(0)
    m = tiny()
    new_points = fit_intention_points(np.random.default_rng(0).normal(0, 20, (300, 2)), k=16)
    m.set_intention_points(new_points)
    assert np.allclose(np.array(m.config["intention_points"]), new_points)
    with pytest.raises(InvalidValueError):
        m.set_intention_points(new_points[:5])
    path = tmp_path / "mtr.pt"
    torch.save(m.state_dict(), path)
    cfg = json.loads(json.dumps(m.config))
    rebuilt = MTRExpert(**cfg)
    assert torch.equal(rebuilt.intention_points, m.intention_points)  # from the config alone
    rebuilt.load_state_dict(torch.load(path, weights_only=True))
    other = create_mtr(**{k: v for k, v in cfg.items() if k != "intention_points"})  # default fan
    other.load_state_dict(torch.load(path, weights_only=True))
    assert np.allclose(np.array(other.config["intention_points"]), new_points)  # buffer → config
    b = batch()
    m.eval(), rebuilt.eval(), other.eval()
    with torch.no_grad():
        a, r, o = m(b), rebuilt(b), other(b)
    assert torch.equal(a.gmm, r.gmm) and torch.equal(a.gmm, o.gmm)
    assert torch.equal(a.probabilities, r.probabilities)
    buf = io.BytesIO()
    torch.save(rebuilt.state_dict(), buf)
    assert "intention_points" in torch.load(io.BytesIO(buf.getvalue()), weights_only=True)


# --------------------------------------------------------------------------- data priors and geometry
def _endpoint_batches():
    """Three batches whose centre agents end at spread-out points (one last step invalid)."""
    out = []
    for s in range(3):
        b = batch(B=12, seed=10 + s)
        gt = b["input_dict"]["center_gt_trajs"]
        gt[:, -1, 1] = torch.from_numpy(np.random.default_rng(s).normal(0.0, 15.0, 12)).float()
        out.append(b)
    out[1]["input_dict"]["center_gt_trajs_mask"][4, -1] = False  # skipped, as in MTR's clustering
    return out


def test_fit_data_priors_fits_kmeans_intention_points():
    from sklearn.cluster import KMeans

    torch.manual_seed(0)
    m = tiny()
    default = m.intention_points.clone()
    assert np.allclose(default.numpy(), default_intention_points(16, F_TEST))  # the fan until fitted
    batches = _endpoint_batches()
    assert m.fit_data_priors(iter(batches), min_endpoints_per_point=2) is m  # one pass over an iterator
    ends = np.concatenate([b["input_dict"]["center_gt_trajs"][b["input_dict"]["center_gt_trajs_mask"][:, -1], -1, :2]
                           .numpy() for b in batches])
    assert ends.shape == (35, 2)
    direct = KMeans(n_clusters=16, random_state=0, n_init=10).fit(ends.astype(np.float64)).cluster_centers_
    direct = direct[np.lexsort((direct[:, 1], direct[:, 0]))]
    got = m.intention_points.numpy()
    assert not np.allclose(got, default.numpy())
    np.testing.assert_allclose(got, direct, atol=1e-4)
    assert np.array_equal(np.asarray(m.config["intention_points"], np.float32), got)  # config follows
    torch.manual_seed(1)
    again = tiny().fit_data_priors(_endpoint_batches(), min_endpoints_per_point=2)
    assert torch.equal(again.intention_points, m.intention_points)  # deterministic
    rebuilt = MTRExpert(**json.loads(json.dumps(m.config)))  # a checkpoint's config carries them
    assert torch.equal(rebuilt.intention_points, m.intention_points)


def test_fit_data_priors_keeps_the_fan_with_too_few_endpoints_per_point():
    m = tiny()  # 16 intention points; 35 endpoints are fewer than 5 per point
    default = m.intention_points.clone()
    with pytest.warns(UserWarning, match="35 training endpoints for 16 intention points"):
        assert m.fit_data_priors(_endpoint_batches()) is m
    assert torch.equal(m.intention_points, default)
    m.fit_data_priors(_endpoint_batches(), min_endpoints_per_point=2)  # 35 >= 2 x 16: fitted
    assert not torch.equal(m.intention_points, default)


def test_fit_data_priors_without_endpoints_raises():
    b = batch()
    b["input_dict"]["center_gt_trajs_mask"][:, -1] = False
    with pytest.raises(InvalidValueError, match="endpoint"):
        tiny().fit_data_priors([b])


def test_geometry_sets_sizes_and_round_trips():
    from apekit.data.config import builder_config
    from apekit.data.geometry import BatchGeometry

    g = BatchGeometry(past_len=7, future_len=F_TEST, max_num_agents=5, max_num_roads=7, num_points_per_polyline=6)
    m = tiny(geometry=g)
    assert (m.config["num_input_attr_agent"], m.config["num_input_attr_map"], m.future_len) == (25, 29, F_TEST)
    assert m.geometry == g and m.config["geometry"] == g.to_dict()
    cfg = json.loads(json.dumps(m.config))
    assert create_mtr(**cfg).config == m.config
    assert tiny(geometry=g.to_dict(), num_input_attr_agent=25).config == m.config  # agreeing keyword
    with pytest.raises(ValueError, match="num_input_attr_agent"):
        tiny(geometry=g, num_input_attr_agent=39)
    assert tiny().config["geometry"] is None
    small = builder_config("small")
    big = create_mtr("small", geometry=BatchGeometry.from_builder(small))
    assert (big.config["num_input_attr_agent"], big.future_len) == (18 + small.past_len, small.future_len)
    b = random_batch(2, seed=0, geometry=g)
    m.eval()
    with torch.no_grad():
        assert m(b).trajectories.shape == (2, 6, F_TEST, 2)
