"""Tests of the Wayformer deep expert (apekit_plugins.wayformer) on tiny configurations."""

from __future__ import annotations

import copy
import io
import json
import math

import pytest
import torch
import torch.nn.functional as F

from apekit.data.layout import FUTURE, agent_columns
from apekit.errors import MissingFieldError
from apekit.interfaces import Prediction, SceneFeatures
from apekit.testing.batches import random_batch
from apekit_plugins.wayformer import (
    VARIANTS,
    WayformerExpert,
    count_parameters,
    create_wayformer,
    gmm_min_ade_loss,
    resolve_config,
)
from apekit_plugins.wayformer.layers import compact_valid, masked_attention

torch.set_num_threads(1)

TINY = dict(
    hidden_size=32,
    tx_num_heads=4,
    tx_hidden_size=64,
    num_encoder_layers=1,
    num_decoder_layers=1,
    num_queries_enc=8,
    num_queries_dec=8,
    num_modes=6,
    max_num_agents=8,
    max_num_roads=12,
    max_points_per_lane=10,
    past_len=11,
    future_len=12,
)
SHAPE = dict(num_agents=6, past_len=11, future_len=12, num_roads=8, num_points=10)


def tiny(**kw) -> WayformerExpert:
    torch.manual_seed(0)
    return create_wayformer("small", **{**TINY, **kw})


def batch(b: int = 4, seed: int = 0, **kw):
    return random_batch(b, seed=seed, **{**SHAPE, **kw})


def select(batch_, idx):
    """Sub-batch with the samples ``idx`` (tensors sliced on dim 0, lists picked)."""
    d = {}
    for k, v in batch_["input_dict"].items():
        d[k] = v[idx] if torch.is_tensor(v) else [v[i] for i in idx]
    return {"batch_size": len(idx), "input_dict": d}


def all_finite(pred: Prediction) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in (pred.trajectories, pred.probabilities, pred.gmm, pred.logits))


# --------------------------------------------------------------------------- configuration
def test_variants_sizes_and_config_keys():
    unitraj = create_wayformer("unitraj")
    n = count_parameters(unitraj)
    assert 15.0e6 < n < 15.4e6, n  # UniTraj's Wayformer has 15.2 M parameters
    small = create_wayformer("small")
    assert count_parameters(small) < 1e6
    paper = create_wayformer("paper").config
    assert paper["num_encoder_layers"] == 6 and paper["hidden_size"] == 256
    assert paper["input_mlp_layers"] == 3 and paper["factorized_time_agent"] is True
    for model in (small, unitraj):
        cfg = model.config
        assert cfg["d_model"] == cfg["hidden_size"] == model.embedding_dim
        for key in ("future_len", "num_modes", "variant", "num_queries_enc", "tx_num_heads"):
            assert key in cfg
        json.dumps(cfg)  # plain JSON-able
    assert unitraj.config["variant"] == "unitraj" and not unitraj.config["factorized_time_agent"]
    assert not any(name.startswith("factorized") for name, _ in unitraj.named_parameters())


@pytest.mark.parametrize(
    "overrides, words",
    [
        ({"num_layers": 2}, ["num_layers"]),
        ({"d_model": 64, "hidden_size": 32}, ["d_model", "hidden_size"]),
        ({"hidden_size": 30, "tx_num_heads": 4}, ["tx_num_heads"]),
        ({"num_queries_dec": 3}, ["num_queries_dec", "num_modes"]),
        ({"num_modes": 0}, ["num_modes"]),
        ({"past_len": 2.5}, ["past_len"]),
        ({"dropout": 1.5}, ["dropout"]),
        ({"factorized_time_agent": 1}, ["factorized_time_agent"]),
    ],
)
def test_bad_config_raises_value_error_naming_key(overrides, words):
    with pytest.raises(ValueError) as err:
        create_wayformer("small", **overrides)
    for w in words:
        assert w in str(err.value)


def test_unknown_variant_and_d_model_alias():
    with pytest.raises(ValueError, match="huge"):
        create_wayformer("huge")
    cfg = resolve_config("small", d_model=48, tx_num_heads=4)
    assert cfg["hidden_size"] == cfg["d_model"] == 48
    assert set(VARIANTS) == {"small", "paper", "unitraj"}


# --------------------------------------------------------------------------- forward
@pytest.mark.parametrize("factorized", [True, False])
def test_shapes_probabilities_and_features(factorized):
    model = tiny(factorized_time_agent=factorized).eval()
    b = batch(3)
    feats = model.encode(b)
    assert isinstance(feats, SceneFeatures)
    assert feats.center.shape == (3, 32)
    assert feats.tokens.shape == (3, 8, 32) and feats.token_mask.all()
    assert torch.allclose(feats.center, feats.tokens.mean(dim=1))
    assert feats.extras["center_agent_token"].shape == (3, 32)
    pred = model.decode(feats, b)
    assert pred.expert == "wayformer"
    assert pred.trajectories.shape == (3, 6, 12, 2)
    assert pred.gmm.shape == (3, 6, 12, 5) and pred.logits.shape == (3, 6)
    assert torch.allclose(pred.probabilities.sum(dim=1), torch.ones(3))
    assert torch.equal(pred.trajectories, pred.gmm[..., :2])
    assert torch.allclose(pred.probabilities, torch.softmax(pred.logits, dim=1))
    log_std, rho = pred.gmm[..., 2:4], pred.gmm[..., 4]
    assert log_std.min() >= -1.609 - 1e-6 and log_std.max() <= 5.0 + 1e-6
    assert rho.abs().max() <= 0.5
    assert all_finite(pred)


def test_predict_matches_forward_in_eval_and_restores_mode():
    model = tiny()
    b = batch(2)
    out = model.predict(b)
    assert model.training  # predict() restores train mode
    model.eval()
    with torch.no_grad():
        assert torch.allclose(model(b).trajectories, out.trajectories)


def test_smaller_inputs_work_and_larger_ones_name_the_key():
    model = tiny().eval()
    # fewer agents, steps, polylines and points than the configured maxima
    small = random_batch(2, num_agents=3, past_len=5, future_len=12, num_roads=4, num_points=6)
    assert all_finite(model.predict(small))
    cases = [
        (dict(num_agents=9), "max_num_agents"),
        (dict(past_len=12), "past_len"),
        (dict(num_roads=13), "max_num_roads"),
        (dict(num_points=11), "max_points_per_lane"),
    ]
    for kw, key in cases:
        with pytest.raises(ValueError, match=key):
            model.predict(batch(2, **kw))


def test_bad_batch_fields_raise():
    model = tiny()
    b = batch(2)
    b["input_dict"]["track_index_to_predict"] = torch.tensor([0, 6])
    with pytest.raises(ValueError, match="track_index_to_predict"):
        model.predict(b)
    b = batch(2)
    del b["input_dict"]["map_polylines_mask"]
    with pytest.raises(MissingFieldError, match="map_polylines_mask"):
        model.predict(b)
    b = batch(2, future_len=10)
    with pytest.raises(ValueError, match="center_gt_trajs"):
        model.loss(b, model(b))


def test_centre_agent_index_is_used():
    """The centre agent goes through its own projection: moving the index changes the output."""
    model = tiny().eval()
    b = batch(2)
    p0 = model.predict(b).trajectories
    b["input_dict"]["track_index_to_predict"] = torch.tensor([0, 2])
    p1 = model.predict(b).trajectories
    assert torch.allclose(p0[0], p1[0], atol=1e-5)
    assert not torch.allclose(p0[1], p1[1], atol=1e-4)


# --------------------------------------------------------------------------- robustness
def _masked_cases():
    cases = {}
    b = batch(3)
    b["input_dict"]["map_polylines_mask"][:] = False
    b["input_dict"]["map_polylines"][:] = 0.0
    cases["no_map"] = b
    b = batch(3)
    b["input_dict"]["obj_trajs_mask"][:, 1:] = False
    b["input_dict"]["obj_trajs"][:, 1:] = 0.0
    cases["only_centre_valid"] = b
    cases["no_other_agents"] = batch(3, num_agents=1)
    b = batch(3, num_agents=1)
    b["input_dict"]["map_polylines_mask"][:] = False
    b["input_dict"]["obj_trajs_mask"][:, 0, :-1] = False  # centre: current step only
    b["input_dict"]["center_gt_trajs_mask"][1] = False  # no valid future for sample 1
    cases["near_empty"] = b
    b = batch(3)
    b["input_dict"]["obj_trajs_mask"][:] = False  # nothing valid at all
    b["input_dict"]["map_polylines_mask"][:] = False
    b["input_dict"]["center_gt_trajs_mask"][:] = False
    cases["everything_masked"] = b
    return cases


@pytest.mark.parametrize("case", list(_masked_cases()))
def test_heavily_masked_inputs_stay_finite(case):
    model = tiny()
    b = _masked_cases()[case]
    pred = model(b)
    assert all_finite(pred)
    losses = model.loss(b, pred)
    assert all(bool(torch.isfinite(v)) for v in losses.values())
    losses["loss"].backward()
    for name, p in model.named_parameters():
        assert p.grad is None or bool(torch.isfinite(p.grad).all()), name


def test_batch_size_invariance_in_eval():
    model = tiny(dropout=0.3).eval()
    b = batch(4, valid_fraction=0.7)
    b["input_dict"]["map_polylines_mask"][2] = False  # samples of very different map sizes
    full = model.predict(b)
    for i in range(4):
        one = model.predict(select(b, [i]))
        assert torch.allclose(one.trajectories[0], full.trajectories[i], atol=1e-4, rtol=1e-4)
        assert torch.allclose(one.probabilities[0], full.probabilities[i], atol=1e-5)
    pair = model.predict(select(b, [3, 1]))
    assert torch.allclose(pair.gmm, full.gmm[[3, 1]], atol=1e-4, rtol=1e-4)


# --------------------------------------------------------------------------- training
@pytest.mark.parametrize("factorized", [True, False])
def test_gradients_reach_every_parameter(factorized):
    model = tiny(factorized_time_agent=factorized, num_queries_dec=10)
    b = batch(3)
    losses = model.loss(b, model(b))
    assert set(losses) == {"loss", "loss_nll", "loss_cls"}
    assert torch.allclose(losses["loss"], losses["loss_nll"] + losses["loss_cls"])
    losses["loss"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, missing
    zero = [n for n, p in model.named_parameters() if not bool(p.grad.abs().sum() > 0)]
    assert not zero, zero


def test_overfits_one_batch():
    model = tiny(dropout=0.0)
    b = batch(4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    history = []
    for _ in range(20):
        losses = model.loss(b, model(b))
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        history.append(float(losses["loss"].detach()))
    assert all(math.isfinite(x) for x in history)
    assert history[-1] < 0.3 * history[0], history
    assert history[-1] < 0.5 * history[5], history  # keeps fitting after the σ scale adapts
    assert min(history[-5:]) < min(history[:5])


def _train_step(seed: int):
    torch.manual_seed(seed)
    model = create_wayformer("small", **TINY)  # dropout 0.1: the RNG is part of the check
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    b = batch(3)
    for _ in range(2):
        loss = model.loss(b, model(b))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(loss.detach()), {k: v.clone() for k, v in model.state_dict().items()}


def test_determinism():
    loss_a, state_a = _train_step(7)
    loss_b, state_b = _train_step(7)
    assert loss_a == loss_b
    assert all(torch.equal(state_a[k], state_b[k]) for k in state_a)
    loss_c, _ = _train_step(8)
    assert loss_c != loss_a


def test_checkpoint_round_trip(tmp_path):
    model = tiny(factorized_time_agent=True, input_mlp_layers=2).eval()
    config = json.loads(json.dumps(model.config))  # through JSON, as a checkpoint stores it
    path = tmp_path / "wayformer.pt"
    torch.save(model.state_dict(), path)
    state = torch.load(path, weights_only=True)
    b = batch(2)
    ref = model.predict(b)
    for build in (lambda: WayformerExpert(**config), lambda: create_wayformer(**config)):
        torch.manual_seed(123)  # different init: the weights must come from the checkpoint
        clone = build()
        assert clone.config == model.config
        clone.load_state_dict(state)
        out = clone.eval().predict(b)
        assert torch.equal(out.gmm, ref.gmm) and torch.equal(out.logits, ref.logits)
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    other = create_wayformer(**{**config, "hidden_size": 64, "d_model": 64})
    with pytest.raises(RuntimeError):
        other.load_state_dict(torch.load(buf, weights_only=True))


# --------------------------------------------------------------------------- loss and layers
def test_loss_picks_closest_mode_and_matches_closed_form():
    b, k, f = 2, 3, 4
    gt = torch.zeros(b, f, FUTURE.dim)
    gt[..., FUTURE.x] = torch.arange(1.0, f + 1)
    mask = torch.ones(b, f, dtype=torch.bool)
    mask[1, 2:] = False
    gmm = torch.zeros(b, k, f, 5)
    gmm[:, 0, :, 0] = gt[..., FUTURE.x] + 5.0  # far
    gmm[:, 1, :, 0] = gt[..., FUTURE.x] + 1.0  # closest: residual dx = -1 at every step
    gmm[:, 2, :, 1] = 3.0
    gmm[1, 2, 2:, 0] = gt[1, 2:, FUTURE.x]  # mode 2 exact on sample 1's *invalid* steps: ignored
    logits = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 0.0]])
    pred = Prediction(trajectories=gmm[..., :2], probabilities=logits.softmax(-1), gmm=gmm, logits=logits)
    out = gmm_min_ade_loss(pred, gt, mask.float())
    # σ = 1, ρ = 0: nll per valid step = 0.5 · dx² = 0.5
    expected_nll = (0.5 * 4 + 0.5 * 2) / 2
    expected_cls = F.cross_entropy(logits, torch.tensor([1, 1]))
    assert torch.allclose(out["loss_nll"], torch.tensor(expected_nll))
    assert torch.allclose(out["loss_cls"], expected_cls)
    assert torch.allclose(out["loss"], out["loss_nll"] + out["loss_cls"])
    # a correlated Gaussian: compare with torch.distributions (minus the log 2π constant)
    g2 = gmm.clone()
    g2[:, 1, :, 2] = 0.3
    g2[:, 1, :, 3] = -0.2
    g2[:, 1, :, 4] = 0.4
    pred2 = Prediction(trajectories=g2[..., :2], probabilities=pred.probabilities, gmm=g2, logits=logits)
    out2 = gmm_min_ade_loss(pred2, gt, mask)
    sx, sy, r = math.exp(0.3), math.exp(-0.2), 0.4
    cov = torch.tensor([[sx * sx, r * sx * sy], [r * sx * sy, sy * sy]])
    dist = torch.distributions.MultivariateNormal(torch.zeros(2), covariance_matrix=cov)
    per_step = -dist.log_prob(torch.tensor([-1.0, 0.0])) - math.log(2 * math.pi)
    assert torch.allclose(out2["loss_nll"], per_step * 3, atol=1e-5)


def test_masked_attention_matches_reference_and_guards_empty_rows():
    torch.manual_seed(0)
    q, k, v = torch.randn(3, 2, 4, 8), torch.randn(3, 2, 5, 8), torch.randn(3, 2, 5, 8)
    mask = torch.tensor([[1, 1, 0, 1, 0], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    out = masked_attention(q, k, v, mask)
    scores = (q @ k.transpose(-1, -2)) / math.sqrt(8)
    scores = scores.masked_fill(~mask[:, None, None], float("-inf"))
    ref = torch.nan_to_num(scores.softmax(-1)) @ v
    assert torch.allclose(out[[0, 2]], ref[[0, 2]], atol=1e-5)
    assert torch.equal(out[1], torch.zeros_like(out[1]))


def test_compact_valid_keeps_order_and_drops_padding():
    mask = torch.tensor([[0, 1, 0, 1, 1, 0], [1, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]], dtype=torch.bool)
    index, valid = compact_valid(mask)
    assert index.shape == (3, 3)
    assert index[0].tolist() == [1, 3, 4]
    assert valid.tolist() == [[True, True, True], [True, False, False], [False, False, False]]
    assert index[1, 0] == 0
    index, valid = compact_valid(torch.zeros(2, 4, dtype=torch.bool))
    assert index.shape == (2, 1) and not valid.any()


def test_device_agnostic_to_and_dtype_cast():
    model = tiny().eval()
    b = batch(2)
    b = copy.deepcopy(b)
    b["input_dict"]["obj_trajs"] = b["input_dict"]["obj_trajs"].double()
    b["input_dict"]["map_polylines"] = b["input_dict"]["map_polylines"].double()
    out = model.to("cpu").predict(b)
    assert out.trajectories.dtype == torch.float32 and all_finite(out)


def test_mean_is_an_offset_from_the_constant_velocity_rollout():
    """With a zero trajectory head mode k is the centre agent's constant-velocity rollout with
    its displacement scaled by the k-th speed factor (MODE_SPEED_FACTORS spread over K)."""
    model = tiny().eval()
    with torch.no_grad():
        model.traj_head.weight.zero_()
        model.traj_head.bias.zero_()
    b = batch(2)
    b["input_dict"]["track_index_to_predict"] = torch.tensor([0, 2])
    pred = model.predict(b)
    c = agent_columns(SHAPE["past_len"])
    now = b["input_dict"]["obj_trajs"][torch.arange(2), torch.tensor([0, 2]), -1]
    steps = torch.arange(1, SHAPE["future_len"] + 1) * b["input_dict"]["dt_s"][0]
    from apekit_plugins.wayformer.model import MODE_SPEED_FACTORS

    factors = torch.linspace(MODE_SPEED_FACTORS[0], MODE_SPEED_FACTORS[1], 6)
    expected = (now[:, None, None, c.xy]
                + factors[None, :, None, None] * now[:, None, None, c.velocity] * steps[None, None, :, None])
    assert torch.allclose(pred.trajectories, expected, atol=1e-4)
    assert torch.allclose(pred.gmm[..., 2:4], torch.zeros(()))  # log σ = 0 → σ = 1 m


def test_geometry_sets_sizes_and_round_trips():
    from apekit.data.geometry import BatchGeometry

    g = BatchGeometry(past_len=9, future_len=12, max_num_agents=6, max_num_roads=8, num_points_per_polyline=10)
    model = tiny(geometry=g, past_len=9, max_num_agents=6, max_num_roads=8, max_points_per_lane=10)
    cfg = model.config
    assert (cfg["past_len"], cfg["max_num_agents"], cfg["max_num_roads"], cfg["max_points_per_lane"]) == (9, 6, 8, 10)
    assert (cfg["num_map_feature"], model.future_len) == (29, 12)
    assert model.geometry == g and cfg["geometry"] == g.to_dict()
    clone = create_wayformer(**json.loads(json.dumps(cfg)))
    assert clone.config == cfg
    geometry_only = {k: v for k, v in TINY.items()
                     if k not in ("past_len", "max_num_agents", "max_num_roads", "max_points_per_lane", "future_len")}
    torch.manual_seed(0)
    assert create_wayformer("small", geometry=g, **geometry_only).config == cfg
    with pytest.raises(ValueError, match="past_len=11 contradicts the geometry"):
        tiny(geometry=g)  # TINY's past_len=11 contradicts the geometry's 9
    assert tiny().config["geometry"] is None
    pred = model.eval().predict(random_batch(2, seed=1, geometry=g))
    assert pred.trajectories.shape == (2, 6, 12, 2) and all_finite(pred)


# --------------------------------------------------------------------------- fused paths vs plain math
def _math_attention(q, k, v, key_mask):
    """Attention written out: softmax(q kᵀ/√d + mask) v, all-padding rows zero."""
    scores = (q @ k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
    if key_mask is None:
        return scores.softmax(-1) @ v
    scores = scores.masked_fill(~key_mask[:, None, None], float("-inf"))
    return torch.nan_to_num(scores.softmax(-1)) @ v


def _plain_map_inputs(self, batch_):
    """The map MLP's inputs as first written: take_along_dim, an int64 one-hot and a cat."""
    roads = batch_["input_dict"]["map_polylines"].float()
    mask = batch_["input_dict"]["map_polylines_mask"].bool()
    b, r, p, c = roads.shape
    index, valid = compact_valid(mask.reshape(b, r * p))
    pts = torch.take_along_dim(roads.reshape(b, r * p, c), index[..., None], dim=1)
    onehot = F.one_hot(index % p, self.config["max_points_per_lane"]).to(pts.dtype)
    return torch.cat([pts, onehot], dim=-1), valid


def _plain_concat_linear(head, x, weight, bias=None):
    return torch.cat([head, F.linear(x, weight, bias)], dim=1)


@pytest.mark.parametrize("overrides", [
    {},  # small: factorised time/agent attention, 1-layer input MLPs
    {"input_mlp_layers": 2, "factorized_time_agent": False, "num_queries_dec": 8},  # a biased last map layer
])
def test_fused_paths_match_the_plain_math(overrides, monkeypatch):
    """Same parameters, same batch: SDPA with key-padding masks, the fused map-input gather and
    the cat-free token projection give the forward of the written-out math within 1e-5 and its
    parameter gradients within 1e-4 (train mode without dropout)."""
    import apekit_plugins.wayformer.layers as layers
    import apekit_plugins.wayformer.model as model_mod

    m = tiny(dropout=0.0, **overrides)
    b = batch(3, seed=5)
    b["input_dict"]["map_polylines_mask"][1, 2:] = False  # uneven lengths: padding after compaction
    b["input_dict"]["obj_trajs_mask"][2, 3:] = False

    def run():
        m.zero_grad(set_to_none=True)
        pred = m(b)
        m.loss(b, pred)["loss"].backward()
        return pred, {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}

    fused, fused_grads = run()
    with monkeypatch.context() as mp:
        mp.setattr(layers, "masked_attention", _math_attention)
        mp.setattr(model_mod, "concat_linear", _plain_concat_linear)
        mp.setattr(model_mod.WayformerExpert, "_map_inputs", _plain_map_inputs)
        plain, plain_grads = run()
    for key in ("gmm", "logits", "probabilities"):
        assert torch.allclose(getattr(fused, key), getattr(plain, key), atol=1e-5, rtol=1e-5), key
    assert fused_grads.keys() == plain_grads.keys()
    for name in plain_grads:
        assert torch.allclose(fused_grads[name], plain_grads[name], atol=1e-4, rtol=1e-4), name


@pytest.mark.parametrize("with_bias", [False, True])
def test_concat_linear_matches_cat_of_linear(with_bias):
    from apekit_plugins.wayformer.layers import concat_linear

    torch.manual_seed(0)
    head = torch.randn(3, 4, 16, requires_grad=True)
    x = torch.randn(3, 7, 5, requires_grad=True)
    w = torch.randn(16, 5, requires_grad=True)
    bias = torch.randn(16, requires_grad=True) if with_bias else None
    leaves = [head, x, w] + ([bias] if with_bias else [])
    g = torch.randn(3, 11, 16)
    out = concat_linear(head, x, w, bias)
    grads = torch.autograd.grad((out * g).sum(), leaves)
    ref = torch.cat([head, F.linear(x, w, bias)], dim=1)
    ref_grads = torch.autograd.grad((ref * g).sum(), leaves)
    assert torch.allclose(out, ref, atol=1e-6)
    for a, r in zip(grads, ref_grads):
        assert torch.allclose(a, r, atol=1e-5)
