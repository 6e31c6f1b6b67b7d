"""apekit.wrap on a model apekit does not know: plain loop, UniTraj outputs, Lightning."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import pytorch_lightning as pl
import torch
from torch import nn

import apekit
from apekit.testing import random_batch
from apekit.wrapping import default_feature_fn, unitraj_to_prediction

from _scripts import load_script

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "wrap_custom_model.py"


def _example():
    return load_script("examples/wrap_custom_model.py", "wrap_example")


def test_example_runs_and_its_apekit_part_is_short():
    torch.set_num_threads(1)
    mod = _example()
    loss = mod.main(steps=8)
    assert math.isfinite(loss) and loss >= 0
    text = EXAMPLE.read_text()
    part = text.split("# --- the apekit part")[1].split("# -----")[0]
    lines = [l for l in part.splitlines()[1:] if l.strip()]
    assert len(lines) <= 10


def test_router_update_never_moves_the_model():
    mod = _example()
    model = mod.TinyForecaster()
    b = random_batch(8, past_len=11, future_len=30)
    ape = apekit.wrap(model, encoder="encoder", probe_batch=b)
    out = ape(b)
    before = [p.detach().clone() for p in model.parameters()]
    ape.update_router(b, out)
    assert all(p.grad is None for p in model.parameters())
    assert all(torch.equal(a, p) for a, p in zip(before, model.parameters()))
    assert out.candidates.names == ("tinyforecaster", "constvel")
    assert out.prediction.trajectories.shape == (8, 6, 30, 2)
    assert len(ape.buffer) == 8
    # the composed output of a wrap is the same function's as the bench's and APE.predict's
    from apekit.routing.mixing import mix_candidates

    pred = ape.predict(b)
    mixed = pred.mixed(fallback=torch.tensor([True] * 2 + [False] * 6))
    ref = mix_candidates(pred.candidates, pred.scores, 6)
    assert torch.equal(mixed.trajectories[2:], ref.trajectories[2:])
    assert torch.equal(mixed.trajectories[:2], pred.candidates.trajectories[:2, -1])


def test_unitraj_conventions():
    traj = torch.randn(2, 6, 10, 7)
    logits = torch.randn(2, 6)
    p = unitraj_to_prediction(({"predicted_trajectory": traj, "predicted_probability": logits}, torch.tensor(1.0)))
    assert torch.allclose(p.probabilities.sum(1), torch.ones(2))
    assert torch.equal(p.trajectories, traj[..., :2]) and p.gmm.shape == (2, 6, 10, 5)
    with pytest.raises(TypeError, match="predicted_probability"):
        unitraj_to_prediction({"foo": traj})
    b = random_batch(2, num_agents=5)
    tokens = torch.randn(2, 5, 16)
    assert torch.equal(default_feature_fn(tokens, b), tokens[:, 0])
    assert default_feature_fn(torch.randn(2, 9, 16), b).shape == (2, 16)


def test_hook_must_run():
    mod = _example()
    model = mod.TinyForecaster()
    ape = apekit.wrap(model, encoder=nn.Linear(3, 3))
    with pytest.raises(RuntimeError, match="did not run"):
        ape(random_batch(2, past_len=11, future_len=30))
    with pytest.raises(ValueError, match="no submodule"):
        apekit.wrap(model, encoder="nope")


def test_inside_a_users_lightning_module(tmp_path):
    mod = _example()

    class UserModule(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.model = mod.TinyForecaster()
            self.ape = apekit.wrap(self.model, encoder="encoder", embedding_dim=64, future_len=30)

        def training_step(self, batch, idx):
            out = self.ape(batch)
            loss = mod.my_loss(out.model_output, batch)
            self.ape.update_router(batch, out)
            return loss

        def configure_optimizers(self):
            return torch.optim.AdamW(self.model.parameters(), lr=1e-3)

    batches = [random_batch(4, past_len=11, future_len=30, seed=i) for i in range(4)]
    loader = torch.utils.data.DataLoader(batches, batch_size=None)
    m = UserModule()
    trainer = pl.Trainer(max_epochs=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    trainer.fit(m, loader)
    assert len(m.ape.buffer) == 16
