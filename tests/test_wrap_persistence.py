"""apekit.wrap as a user saves, loads and evaluates it: the router exists from wrap() on, a
state_dict round-trips through a fresh process, predict() answers in the model's own (UniTraj)
format, a wrong encoder name lists candidates, and a UniTraj-style LightningModule trains it."""

from __future__ import annotations

import copy
import math
import re
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import pytest
import pytorch_lightning as pl
import torch
from torch import nn

import apekit
from apekit.interfaces import Prediction
from apekit.output_formats import fit_modes, prediction_to_unitraj
from apekit.routing.base import Router

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS))
from _wrap_models import FUTURE, MODES, WIDTH, ToyUniTraj, toy_batch  # noqa: E402


def _declared(model=None, **kw):
    return apekit.wrap(model or ToyUniTraj(), encoder="encoder", embedding_dim=WIDTH, future_len=FUTURE,
                       num_modes=MODES, **kw)


def _dims(router):
    c = router.get_config()
    return c["embedding_dim"], c["future_len"], c["num_modes"], c["num_experts"]


def test_router_is_in_parameters_right_after_wrap():
    torch.manual_seed(0)
    model = ToyUniTraj()
    ape = _declared(model)
    params = list(ape.parameters())
    router_ids = {id(p) for p in ape.router.parameters()}
    assert router_ids and router_ids <= {id(p) for p in params}
    assert len(params) == len(list(model.parameters())) + len(router_ids)
    opt = torch.optim.SGD(ape.parameters(), lr=0.0)  # built before any forward
    b = toy_batch()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no lazy-creation warning
        out = ape(b)
    assert [id(p) for p in ape.parameters()] == [id(p) for p in params]
    assert router_ids <= {id(p) for g in opt.param_groups for p in g["params"]}
    ape.update_router(b, out)
    assert all(p.grad is None for p in ape.router.parameters()), "a model optimiser would step the router again"

    probed = apekit.wrap(ToyUniTraj(), encoder="encoder", probe_batch=b)
    assert _dims(probed.router) == (WIDTH, FUTURE, MODES, 2) == _dims(ape.router)
    assert probed.training and probed.model.training  # the probe's eval mode is undone
    assert all(p.grad is None for p in probed.parameters())
    with pytest.raises(ValueError, match="future_len"):
        apekit.wrap(ToyUniTraj(), encoder="encoder", embedding_dim=WIDTH)


def test_lazy_creation_still_works_with_one_warning():
    ape = apekit.wrap(ToyUniTraj(), encoder="encoder")
    assert ape.router is None
    with pytest.warns(UserWarning, match=r"optimiser.*embedding_dim=32, future_len=12, num_modes=3"):
        ape(toy_batch())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ape(toy_batch(seed=1))
    assert _dims(ape.router) == (WIDTH, FUTURE, MODES, 2)


CHILD = textwrap.dedent("""
    import sys, torch
    sys.path.insert(0, sys.argv[1])
    torch.set_num_threads(int(sys.argv[4]))  # the parent's: the same reduction order, bit for bit
    import apekit
    from _wrap_models import ToyUniTraj, toy_batch

    torch.manual_seed(123)  # another initialisation than the parent's
    state = torch.load(sys.argv[2], weights_only=True)
    results = {}
    for how in ("bare", "probed"):
        kw = {"probe_batch": toy_batch(seed=5)} if how == "probed" else {}
        ape = apekit.wrap(ToyUniTraj(), encoder="encoder", **kw)
        assert (ape.router is None) == (how == "bare"), how
        ape.load_state_dict(state)
        out = ape.predict(toy_batch(seed=99))
        results[how] = {"scores": out.scores, "choice": out.choice,
                        "traj": out.routed_output["predicted_trajectory"],
                        "probs": out.routed_output["predicted_probability"]}
    torch.save(results, sys.argv[3])
""")


def test_state_dict_round_trips_through_a_fresh_process(tmp_path):
    torch.manual_seed(0)
    ape = _declared()
    for step in range(3):  # a trained router, not its initialisation
        b = toy_batch(seed=step)
        ape.update_router(b, ape(b))
    ref = ape.predict(toy_batch(seed=99))
    torch.save(ape.state_dict(), tmp_path / "ape.pt")
    proc = subprocess.run([sys.executable, "-c", CHILD, str(TESTS), str(tmp_path / "ape.pt"), str(tmp_path / "out.pt"),
                           str(torch.get_num_threads())],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = torch.load(tmp_path / "out.pt", weights_only=True)
    expected = {"scores": ref.scores, "choice": ref.choice, "traj": ref.routed_output["predicted_trajectory"],
                "probs": ref.routed_output["predicted_probability"]}
    for how, got in results.items():
        for key, want in expected.items():
            assert torch.equal(got[key], want), f"{how}: {key} differs after reloading"


def test_loading_refuses_a_router_of_other_dimensions():
    state = _declared().state_dict()
    other = apekit.wrap(ToyUniTraj(), encoder="encoder", embedding_dim=WIDTH, future_len=FUTURE, num_modes=6)
    with pytest.raises(ValueError, match="num_modes: 6 here, 3 in the checkpoint"):
        other.load_state_dict(state)


class EvenSamplesToRule(Router):
    """Stub router: even samples to the last candidate (the rule expert), odd ones to the model."""

    name = "even_to_rule"

    def score(self, features, batch, candidates):
        B, E = candidates.probabilities.shape[:2]
        scores = torch.zeros(B, E)
        scores[0::2, -1] = 1.0
        scores[1::2, 0] = 1.0
        return scores


def test_predict_returns_the_unitraj_dict_with_rule_rows_from_the_rule_expert():
    torch.manual_seed(0)
    model = ToyUniTraj()
    ape = apekit.wrap(model, encoder="encoder", router=EvenSamplesToRule(), future_len=FUTURE)
    b = toy_batch(batch_size=6)
    out = ape.predict(b)
    assert out.choice.tolist() == [1, 0, 1, 0, 1, 0]
    assert ape.training, "predict restores the training mode"
    model.eval()
    with torch.no_grad():
        own, _ = model(b)
    cv = apekit.create_expert("constvel", future_len=FUTURE).predict(b)
    routed = out.routed_output
    traj, probs = routed["predicted_trajectory"], routed["predicted_probability"]
    assert traj.shape == (6, MODES, FUTURE, 5) and probs.shape == (6, MODES) and not traj.requires_grad
    rule, mine = out.choice == 1, out.choice == 0
    assert torch.equal(traj[rule][..., :2], cv.trajectories[rule].expand(-1, MODES, -1, -1))  # the mode, repeated
    assert torch.equal(traj[rule][..., 2:], torch.zeros(3, MODES, FUTURE, 3))  # DEFAULT_EXTRA_FILL
    assert torch.equal(probs[rule], torch.tensor([[1.0, 0.0, 0.0]] * 3))  # padding has probability 0
    assert torch.equal(traj[mine], own["predicted_trajectory"][mine])  # the model's own rows, all 5 columns
    assert torch.allclose(probs[mine], own["predicted_probability"][mine])
    assert routed["scene_emb"] is out.model_output[0]["scene_emb"]  # other keys: the model's
    assert torch.equal(out.prediction.trajectories[rule], cv.trajectories[rule].expand(-1, MODES, -1, -1))

    ape.extra_fill = (1.0, 1.0, 0.0)  # AutoBot-style σ columns
    filled = ape.predict(b).routed_output["predicted_trajectory"]
    assert torch.equal(filled[rule][..., 2:], torch.tensor([1.0, 1.0, 0.0]).expand(3, MODES, FUTURE, 3))


def test_prediction_to_unitraj_fits_modes_and_checks_the_fill():
    traj = torch.arange(4.0).view(1, 4, 1, 1).expand(1, 4, 3, 2)
    p = Prediction(trajectories=traj, probabilities=torch.tensor([[0.1, 0.4, 0.2, 0.3]]))
    like = {"predicted_trajectory": torch.zeros(1, 2, 3, 4), "predicted_probability": torch.full((1, 2), 0.5)}
    d = prediction_to_unitraj(p, like=like, extra_fill=-1.0)
    assert d["predicted_trajectory"][0, :, 0, 0].tolist() == [1.0, 3.0]  # the 2 most probable, in order
    assert torch.allclose(d["predicted_probability"], torch.tensor([[4 / 7, 3 / 7]]))
    assert (d["predicted_trajectory"][..., 2:] == -1.0).all()
    assert prediction_to_unitraj(p)["predicted_trajectory"].shape == (1, 4, 3, 2)
    t, q = fit_modes(traj[:, :1], torch.ones(1, 1), 3)
    assert torch.equal(t, traj[:, :1].expand(1, 3, 3, 2)) and q.tolist() == [[1.0, 0.0, 0.0]]
    with pytest.raises(ValueError, match="extra_fill has 3 values for the 2 columns"):
        prediction_to_unitraj(p, like=like, extra_fill=(0.0, 0.0, 0.0))


class Deep(nn.Module):
    def __init__(self):
        super().__init__()
        self.blocks = nn.ModuleList([nn.Sequential(nn.Linear(2, 2), nn.ReLU()) for _ in range(24)])
        self.perceiver_encoder = nn.Linear(2, 2)
        self.head = nn.Linear(2, 2)


def _listed(err: pytest.ExceptionInfo) -> list:
    found = re.search(r"closest first\): (.*?)\. `", str(err.value))
    assert found, str(err.value)
    return [n.strip("'") for n in found.group(1).split(", ")]


def test_a_wrong_encoder_name_lists_candidates_closest_first():
    with pytest.raises(ValueError, match="no submodule 'encodr'") as err:
        apekit.wrap(ToyUniTraj(), encoder="encodr")
    assert _listed(err)[:1] == ["encoder"] and "head" in _listed(err)
    with pytest.raises(ValueError) as err:
        apekit.wrap(Deep(), encoder="encoder")
    names = _listed(err)
    assert names[0] == "perceiver_encoder" and len(names) == 20
    assert "blocks.3" in names and not any(n.count(".") > 1 for n in names)


class UniTrajStyleModule(pl.LightningModule):
    """A UniTraj-style LightningModule: its own model + loss; the wrap's router trains alongside."""

    def __init__(self, probe):
        super().__init__()
        self.net = ToyUniTraj()
        self.ape = apekit.wrap(self.net, encoder="encoder", probe_batch=probe)
        self.losses, self.router_losses = [], []

    def training_step(self, batch, batch_idx):
        out = self.ape(batch)
        _, loss = out.model_output  # UniTraj's (output, loss)
        self.router_losses.append(self.ape.update_router(batch, out))
        self.losses.append(float(loss.detach()))
        return loss

    def configure_optimizers(self):  # UniTraj's way: over self.parameters(), the router included
        return torch.optim.AdamW(self.parameters(), lr=1e-3)


def test_a_unitraj_style_lightning_module_trains_model_and_router(tmp_path):
    torch.manual_seed(0)
    batches = [toy_batch(seed=i, batch_size=4) for i in range(3)]
    m = UniTrajStyleModule(batches[0])
    router0 = copy.deepcopy(m.ape.router.state_dict())
    net0 = copy.deepcopy(m.net.state_dict())
    trainer = pl.Trainer(max_epochs=2, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    trainer.fit(m, torch.utils.data.DataLoader(batches, batch_size=None))
    assert len(m.losses) == 6 and all(math.isfinite(x) for x in m.losses + m.router_losses)
    assert any(not torch.equal(v, router0[k]) for k, v in m.ape.router.state_dict().items()), "router did not learn"
    assert any(not torch.equal(v, net0[k]) for k, v in m.net.state_dict().items()), "model did not learn"
    assert len(m.ape.buffer) == 24
