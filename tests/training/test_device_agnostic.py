"""Device-agnostic paths, tested on a CPU-only machine: every tensor the APE, the concurrent
trainer, the footprint buffer and the evaluation create is made on its inputs' device. A
TorchFunctionMode records each tensor factory call (``torch.zeros``, ``arange``, ``tensor``,
...) made from apekit's own code without a ``device=``: on a GPU each of them would land on the
CPU beside CUDA inputs."""

from __future__ import annotations

import traceback
from pathlib import Path

import pytest
import torch
from torch.overrides import TorchFunctionMode

import apekit
from apekit.routing.concurrent import ConcurrentTrainer
from apekit.routing.config import TrainingConfig
from apekit.routing.ensemble import APE
from apekit.testing import random_batch
from apekit.devices import module_device, move_batch
from apekit.evaluation import collect
from apekit.training.fit import resolve_accelerator

ROOT = Path(apekit.__file__).resolve().parents[1]
OWN = (str(ROOT / "apekit"), str(ROOT / "plugins"))
FACTORIES = {torch.zeros, torch.ones, torch.full, torch.empty, torch.arange, torch.tensor, torch.as_tensor,
             torch.randn, torch.rand, torch.randint, torch.linspace, torch.eye, torch.randperm}
F = 12


class DevicelessFactories(TorchFunctionMode):
    """Records (file:line, factory) of every factory call from apekit's code without ``device=``."""

    def __init__(self) -> None:
        super().__init__()
        self.found = set()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and "device" not in kwargs:
            for frame in reversed(traceback.extract_stack()[:-1]):
                if frame.filename.startswith(OWN) and "/testing/" not in frame.filename:
                    self.found.add(f"{Path(frame.filename).relative_to(ROOT)}:{frame.lineno} {func.__name__}")
                    break
        return func(*args, **kwargs)


def _ape():
    torch.manual_seed(0)
    mtr = apekit.create_expert("mtr", variant="small", future_len=F, num_input_attr_agent=29, d_model=32,
                               num_encoder_layers=1, num_decoder_layers=1, num_intention_points=16)
    cv = apekit.create_expert("constvel", future_len=F)
    router = apekit.create_router("learned", embedding_dim=mtr.embedding_dim, future_len=F, num_modes=6, width=32)
    return APE([mtr, cv], router), mtr


def test_concurrent_step_and_routing_create_tensors_on_the_inputs_device():
    ape, mtr = _ape()
    trainer = ConcurrentTrainer(ape, TrainingConfig(lr=1e-3), deep_optimizer=torch.optim.AdamW(mtr.parameters(), 1e-3))
    batch = random_batch(6, past_len=11, future_len=F, seed=1)
    trainer.step(batch)  # first step builds the optimisers and the buffer outside the mode
    with DevicelessFactories() as mode:
        trainer.step(random_batch(6, past_len=11, future_len=F, seed=2))
        ape.eval()
        with torch.no_grad():
            ape.predict(random_batch(6, past_len=11, future_len=F, seed=3))
        collect(ape, [random_batch(6, past_len=11, future_len=F, seed=4)])
    assert not mode.found, "tensors created without device=: " + "; ".join(sorted(mode.found))


def test_concurrent_step_runs_in_float64():
    """A non-default dtype all the way through: nothing in Algorithm 1 hard-codes float32."""
    ape, mtr = _ape()
    ape.double()
    batch = random_batch(6, past_len=11, future_len=F, seed=1)
    batch["input_dict"] = {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v)
                           for k, v in batch["input_dict"].items()}
    trainer = ConcurrentTrainer(ape, TrainingConfig(lr=1e-3), deep_optimizer=torch.optim.AdamW(mtr.parameters(), 1e-3))
    logs = trainer.step(batch)
    assert "router/loss" in logs and torch.isfinite(torch.tensor(logs["router/loss"]))
    out = ape.eval().predict(batch)
    assert out.prediction.trajectories.dtype == torch.float64


@pytest.mark.parametrize("cuda, expected", [(True, "gpu"), (False, "cpu")])
def test_auto_accelerator_follows_what_lightning_can_use(monkeypatch, cuda, expected):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    assert resolve_accelerator("auto") == expected
    assert resolve_accelerator("cpu") == "cpu"


def test_batches_follow_the_model_to_its_device():
    ape, _ = _ape()
    assert module_device(ape) == torch.device("cpu")
    assert module_device(apekit.create_expert("constvel", future_len=F)) == torch.device("cpu")  # no tensors
    ape.double()
    batch = random_batch(2, past_len=11, future_len=F, seed=0)
    moved = move_batch(batch, torch.device("meta"))
    assert all(v.device.type == "meta" for v in moved["input_dict"].values() if torch.is_tensor(v))
    assert batch["input_dict"]["obj_trajs"].device.type == "cpu"  # the original is untouched
    assert moved["batch_size"] == batch["batch_size"]
