"""Tests of APE training on Lightning (apekit.training): Algorithm 1, samplers, atomic
checkpoints, exact resume after SIGKILL / SIGTERM / Ctrl+C, and 2-process DDP on CPU (gloo).

Tiny ensemble (``_resume_script.tiny_ape``): MTR small with d_model 32, one encoder and one
decoder layer, 16 intention points, F = 12; constant velocity; the learned router (width 64).
Data: ``random_batch`` samples where fast centre agents keep constant velocity and slow ones
(< 6 m/s) brake to a stop, so the better expert depends on the sample.
"""

from __future__ import annotations

import io
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import pytorch_lightning as pl
import torch

from apekit.errors import CheckpointError
from apekit.routing.ranking import candidate_min_ade, ground_truth
from apekit.training import (
    EpochSeededSampler,
    ResumableDataLoader,
    ShardedEpochSeededSampler,
    TrainingConfig,
    fit_ape,
    load_ape_module,
    validate_ape,
)
from apekit.routing.ranking import candidate_min_fde

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _resume_script import RandomBatchDataset, tiny_ape  # noqa: E402

torch.set_num_threads(1)

CFG = dict(seed=0, lr=1e-3, router_lr=3e-3, buffer_capacity=64, router_batch_size=16)


def _fit(out, epochs, *, n=48, config=None, callbacks=(), resume=True, val=None):
    return fit_ape(tiny_ape(seed=0), RandomBatchDataset(n, seed=0, stop_below_speed=6.0), val,
                   config=config or TrainingConfig(**CFG), max_epochs=epochs, batch_size=8, out_dir=out,
                   logger=False, callbacks=callbacks, resume=resume)


def _same_weights(a, b):
    return [k for k in a if not torch.equal(a[k], b[k])]


class _StepProbe(pl.Callback):
    """Records the buffer size and logs after every training step."""

    def __init__(self):
        self.steps = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.steps.append({"buffer": len(pl_module.buffer), "logs": dict(pl_module.last_step_logs),
                           "batch": int(batch["batch_size"])})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """3 epochs × 6 steps of the tiny ensemble, with validation; the reference run."""
    out = tmp_path_factory.mktemp("ref")
    probe = _StepProbe()
    val = RandomBatchDataset(20, seed=7, stop_below_speed=6.0)
    module = _fit(out, 3, callbacks=[probe], val=val)
    return {"out": out, "module": module, "probe": probe, "val": val,
            "weights": {k: v.clone() for k, v in module.state_dict().items()}}


# --------------------------------------------------------------------------- samplers
def test_sampler_order_depends_only_on_seed_and_epoch():
    a, b = EpochSeededSampler(50, seed=4), EpochSeededSampler(50, seed=4)
    a.set_epoch(3)
    list(b)  # iterating epoch 0 first must not change epoch 3's order
    b.set_epoch(3)
    assert list(a) == list(b) and sorted(a) == list(range(50))
    b.set_epoch(4)
    assert list(b) != list(a)
    assert list(EpochSeededSampler(50, seed=5)) != list(EpochSeededSampler(50, seed=4))
    assert list(EpochSeededSampler(7, shuffle=False)) == list(range(7))


def test_sharded_sampler_partitions_or_pads_evenly():
    full = EpochSeededSampler(23, seed=1)
    full.set_epoch(2)
    order = list(full)
    exact = [ShardedEpochSeededSampler(23, 1, num_replicas=3, rank=r, even=False) for r in range(3)]
    for s in exact:
        s.set_epoch(2)
    shards = [list(s) for s in exact]
    assert sorted(sum(shards, [])) == list(range(23))  # a partition: nothing padded or dropped
    assert [len(s) for s in exact] == [8, 8, 7] == [len(x) for x in shards]
    assert shards[1] == order[1::3]
    even = [ShardedEpochSeededSampler(23, 1, num_replicas=3, rank=r) for r in range(3)]
    for s in even:
        s.set_epoch(2)
    lists = [list(s) for s in even]
    assert [len(x) for x in lists] == [8, 8, 8] and set(sum(lists, [])) == set(range(23))
    with pytest.raises(ValueError):
        ShardedEpochSeededSampler(5, num_replicas=2, rank=2)


def test_resumable_loader_skips_exactly_the_batches_served():
    ds = RandomBatchDataset(21, seed=3)

    def loader():
        from apekit.data.collate import collate

        return ResumableDataLoader(ds, sampler=EpochSeededSampler(21, seed=9), batch_size=4, collate_fn=collate)

    ref = loader()
    ref.sampler.set_epoch(1)
    want = [b["input_dict"]["center_objects_world"] for b in ref]
    first = loader()
    first.sampler.set_epoch(1)
    it = iter(first)
    got = [next(it)["input_dict"]["center_objects_world"] for _ in range(2)]
    state = first.state_dict()
    assert state == {"epoch": 1, "batches": 2, "batch_size": 4, "num_samples": 21}
    resumed = loader()
    resumed.load_state_dict(state)
    resumed.sampler.set_epoch(1)  # what Lightning does at the start of the resumed epoch
    got += [b["input_dict"]["center_objects_world"] for b in resumed]
    assert len(got) == len(want) == 6 and all(torch.equal(x, y) for x, y in zip(got, want))
    assert len(resumed) == 6  # the epoch length is unchanged by the skip
    again = [b for b in resumed]  # the skip applies once
    assert len(again) == 6
    with pytest.raises(ValueError, match="batch size"):
        loader().load_state_dict({**state, "batch_size": 8})


def test_training_config_validates():
    assert TrainingConfig().effective_router_lr == 1e-4
    assert TrainingConfig.from_dict(TrainingConfig(lr=2e-4).to_dict()).lr == 2e-4
    for bad in (dict(lr=-1.0), dict(lr_step_epochs=0), dict(buffer_policy="lifo"), dict(grad_clip=0.0),
                dict(router_batch_size=0), dict(buffer_capacity=0), dict(rank_metric="min_fde")):
        with pytest.raises(ValueError):
            TrainingConfig(**bad)
    with pytest.raises(ValueError, match="unknown"):
        TrainingConfig.from_dict({"learning_rate": 1.0})


# --------------------------------------------------------------------------- Algorithm 1
def test_training_fills_buffer_from_first_step_and_router_learns(trained):
    probe, module = trained["probe"], trained["module"]
    first = probe.steps[0]
    assert first["buffer"] == first["batch"] == 8  # footprints from step 1 on
    assert "router/loss" in first["logs"] and "deep/loss" in first["logs"]  # both updates on step 1
    assert len(probe.steps) == 18 and module.steps_done == 18
    assert [s["buffer"] for s in probe.steps][:8] == [8, 16, 24, 32, 40, 48, 56, 64]  # then capped
    assert all(math.isfinite(v) for s in probe.steps for v in s["logs"].values())
    hist = module.history
    assert [h["epoch"] for h in hist] == [0, 1, 2] and all(h["steps"] == 6 for h in hist)
    assert all(math.isfinite(h["deep_loss"]) and math.isfinite(h["router_loss"]) for h in hist)
    assert hist[-1]["deep_loss"] < hist[0]["deep_loss"]
    # easy signal (constant velocity exact for fast agents, wrong for stopping ones): the
    # Bradley-Terry loss starts at its chance level log 2 ≈ 0.693 and falls well below it
    first_loss = first["logs"]["router/loss"]
    assert first_loss > 0.6 and hist[-1]["router_loss"] < 0.5 * first_loss
    assert hist[-1]["router_loss"] < hist[0]["router_loss"]
    # observable router training: its predicted share and the buffer's win share per epoch
    for h in hist:
        assert h["predicted_mtr"] + h["predicted_constvel"] == pytest.approx(1.0)
        assert h["buffer_best_mtr"] + h["buffer_best_constvel"] == pytest.approx(1.0)
    assert module.val_history[-1]["val/regret"] >= 0.0
    # the paper's schedule: both learning rates halve after 2 epochs
    assert [h["lr"] for h in hist] == pytest.approx([1e-3, 1e-3, 5e-4])
    assert [h["router_lr"] for h in hist] == pytest.approx([3e-3, 3e-3, 1.5e-3])
    val = module.val_history
    assert len(val) == 3 and val[-1]["val/num_samples"] == 20
    for name in ("val/minADE6", "val/oracle_minADE6", "val/mtr_minADE6", "val/constvel_minADE6"):
        assert math.isfinite(val[-1][name])
    last = val[-1]
    assert last["val/oracle_minADE6"] <= last["val/minADE6"] + 1e-9  # no router beats the oracle
    assert last["val/oracle_minADE6"] <= min(last["val/mtr_minADE6"], last["val/constvel_minADE6"]) + 1e-9
    assert last["val/share_mtr"] + last["val/share_constvel"] == pytest.approx(1.0)
    # ... and it learns the right way round: a flipped loss sign would rank the worse candidate
    # first (accuracy well below one half on this easy signal)
    assert last["val/routing_accuracy"] > 0.6


def test_router_update_never_moves_the_deep_expert(tmp_path, trained):
    """Encoder frozen for the router update: another router learning rate leaves the deep
    expert's weights bit-identical."""
    other = _fit(tmp_path, 3, config=TrainingConfig(**{**CFG, "router_lr": 0.0}))
    ref = trained["weights"]
    deep = [k for k in ref if k.startswith("ape.deep_experts.")]
    router = [k for k in ref if k.startswith("ape.router.")]
    assert deep and router
    assert not _same_weights({k: ref[k] for k in deep}, other.state_dict())
    assert _same_weights({k: ref[k] for k in router}, other.state_dict())  # the router did learn


def test_fit_and_validate_on_a_built_sample_dataset(tmp_path):
    """The data layer's SampleDataset (synthetic urban scenes, batches assembled by
    ``__getitems__``) trains and validates through fit_ape."""
    from apekit.data.config import builder_config
    from apekit.data.dataset import load_dataset

    cfg = builder_config("small", future_len=12, max_num_agents=8, max_num_roads=32)
    ds = load_dataset("synthetic:urban?n=6&seed=0", cfg, cache_dir=tmp_path / "cache", workers=1, progress=False)
    assert len(ds) >= 24
    n_val = len(ds) // 3
    train, val = ds.subset(range(n_val, len(ds))), ds.subset(range(n_val))
    module = fit_ape(tiny_ape(seed=0), train, val, config=TrainingConfig(**CFG), max_epochs=2, batch_size=8,
                     out_dir=tmp_path / "run", logger=True,
                     log_every_n_steps=1)
    assert module.steps_done == 2 * math.ceil(len(train) / 8)
    assert all(math.isfinite(h["deep_loss"]) and math.isfinite(h["router_loss"]) for h in module.history)
    last = module.val_history[-1]
    assert last["val/num_samples"] == len(val) and math.isfinite(last["val/minADE6"])
    assert (tmp_path / "run" / "logs").is_dir()  # the CSV logger


# --------------------------------------------------------------------------- checkpoints
def test_checkpoints_are_weights_only_and_rebuild_the_ensemble(trained):
    out, module = trained["out"], trained["module"]
    assert sorted(p.name for p in out.glob("*.ckpt")) == ["epoch=000.ckpt", "epoch=001.ckpt", "epoch=002.ckpt",
                                                          "last.ckpt"]
    assert not list(out.glob(".*.tmp"))
    ck = torch.load(out / "last.ckpt", map_location="cpu", weights_only=True)
    assert ck["apekit"]["steps_done"] == 18 and len(ck["apekit"]["ranks"]) == 1
    assert ck["apekit"]["ranks"][0]["generator"].dtype == torch.uint8
    assert ck["apekit"]["config"] == TrainingConfig(**CFG).to_dict()
    e1 = torch.load(out / "epoch=001.ckpt", weights_only=True)
    assert e1["apekit"]["steps_done"] == 12 and len(e1["apekit"]["history"]) == 2
    rebuilt = load_ape_module(out / "last.ckpt")  # experts and router rebuilt through the registry
    assert not _same_weights(trained["weights"], rebuilt.state_dict())
    assert rebuilt.buffer.seen == module.buffer.seen and rebuilt.history == module.history
    assert torch.equal(rebuilt.core.router_trainer.generator.get_state(), module.core.router_trainer.generator.get_state())
    metrics = validate_ape(rebuilt, trained["val"], batch_size=6)  # fit validated with batches of 8
    # val_history is measured with each epoch's last router; the module ends with the router
    # selected on validation regret, which the rebuilt one must equal
    assert metrics == pytest.approx(validate_ape(module, trained["val"], batch_size=8), rel=1e-5)
    last = module.history[-1]
    assert metrics["val/regret"] == pytest.approx(last[f"router_regret_epoch{last['router_selected_epoch']}"], rel=1e-5)
    # the expert-only metrics do not depend on the router: equal to the epoch's own validation
    for k in ("val/constvel_minADE6", "val/mtr_minADE6", "val/oracle_minADE6", "val/num_samples"):
        assert metrics[k] == pytest.approx(module.val_history[-1][k], rel=1e-5)
    # the batched sums and counts equal a one-batch computation over the whole set
    full = trained["val"].__getitems__(range(20))
    with torch.no_grad():
        out_full = rebuilt.ape.predict(full)
    gt, valid = ground_truth(full)
    ade = candidate_min_ade(out_full.candidates, gt.float(), valid)
    fde = candidate_min_fde(out_full.candidates, gt.float(), valid)
    assert metrics["val/constvel_minADE6"] == pytest.approx(float(ade[:, 1].mean()), rel=1e-5)
    assert metrics["val/mtr_minFDE6"] == pytest.approx(float(fde[:, 0].mean()), rel=1e-5)
    assert metrics["val/oracle_minADE6"] == pytest.approx(float(ade.min(dim=1).values.mean()), rel=1e-5)
    with pytest.raises(CheckpointError):
        load_ape_module(out / "missing.ckpt")


def test_crash_while_saving_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    _fit(tmp_path, 1, n=16)
    last = tmp_path / "last.ckpt"
    before = last.read_bytes()
    from lightning_fabric.plugins.io.torch_io import TorchCheckpointIO

    def half_written(self, checkpoint, path, storage_options=None):
        buf = io.BytesIO()
        torch.save(checkpoint, buf)
        data = buf.getvalue()
        with open(path, "wb") as f:
            f.write(data[: len(data) // 2])
        raise OSError("simulated crash half-way through writing the checkpoint")

    monkeypatch.setattr(TorchCheckpointIO, "save_checkpoint", half_written)
    with pytest.raises(OSError, match="simulated crash"):
        _fit(tmp_path, 2, n=16)
    assert last.read_bytes() == before  # untouched
    ck = torch.load(last, weights_only=True)
    assert ck["apekit"]["steps_done"] == 2 and len(ck["apekit"]["history"]) == 1
    assert not (tmp_path / "epoch=001.ckpt").exists() and not list(tmp_path.glob(".*.tmp"))
    monkeypatch.undo()
    resumed = _fit(tmp_path, 2, n=16)  # the surviving checkpoint resumes normally
    assert resumed.steps_done == 4 and [h["epoch"] for h in resumed.history] == [0, 1]


class _SelfInterrupt(pl.Callback):
    def __init__(self, at_step):
        self.at_step = at_step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if pl_module.steps_done == self.at_step:
            os.kill(os.getpid(), signal.SIGINT)


def test_ctrl_c_saves_at_step_boundary_and_resume_is_exact(tmp_path, trained):
    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN under nohup / `&`
    with pytest.raises(SystemExit):  # Lightning exits after a KeyboardInterrupt
        _fit(tmp_path, 3, callbacks=[_SelfInterrupt(8)], val=trained["val"])
    assert signal.getsignal(signal.SIGINT) is before  # restored for the test process
    ck = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert ck["apekit"]["steps_done"] == 9  # step 8 finished, then stopped (mid epoch 1)
    assert ck["loops"]["fit_loop"]["state_dict"]["combined_loader"][0]["batches"] == 3
    resumed = _fit(tmp_path, 3, val=trained["val"])
    assert resumed.steps_done == 18
    assert not _same_weights(trained["weights"], resumed.state_dict())
    assert resumed.history == trained["module"].history
    assert resumed.val_history == trained["module"].val_history


def _run(args, **kw):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, *map(str, args)], cwd=HERE, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


def _finish(proc, timeout=240):
    out, _ = proc.communicate(timeout=timeout)
    return proc.returncode, out


def test_sigkill_and_sigterm_mid_epoch_then_resume_is_bit_identical(tmp_path):
    """Reference: 3 uninterrupted epochs (3 steps each). Run 1 is SIGKILLed at the start of step
    4 (epoch 1, after epoch 0's checkpoint): nothing is saved, resume restarts epoch 1. Run 2
    gets SIGTERM at step 7 (epoch 2): it finishes the step and saves last.ckpt mid-epoch. Run 3
    resumes mid-epoch and completes. Final weights, buffer and history equal the reference."""
    script = HERE / "_resume_script.py"
    ref_dir, run_dir = tmp_path / "ref", tmp_path / "run"
    ref = _run([script, ref_dir, "--epochs", 3])  # runs alongside the interrupted chain
    rc, out = _finish(_run([script, run_dir, "--epochs", 3, "--signal", "KILL", "--at-step", 4]))
    assert rc == -signal.SIGKILL, out
    assert not (run_dir / "result.pt").exists()
    ck = torch.load(run_dir / "last.ckpt", weights_only=True)
    assert ck["apekit"]["steps_done"] == 3 and ck["epoch"] == 0  # epoch 0's end-of-epoch state
    rc, out = _finish(_run([script, run_dir, "--epochs", 3, "--signal", "TERM", "--at-step", 7]))
    assert not (run_dir / "result.pt").exists(), out
    ck = torch.load(run_dir / "last.ckpt", weights_only=True)
    assert ck["apekit"]["steps_done"] == 8  # steps 6 and 7 of epoch 2 done
    rc, out = _finish(_run([script, run_dir, "--epochs", 3]))
    assert rc == 0, out
    rc, ref_out = _finish(ref)
    assert rc == 0, ref_out
    a = torch.load(ref_dir / "result.pt", weights_only=True)
    b = torch.load(run_dir / "result.pt", weights_only=True)
    assert a["steps_done"] == b["steps_done"] == 9
    assert not _same_weights(a["state_dict"], b["state_dict"])  # torch.equal on every tensor
    assert a["history"] == b["history"]
    assert a["buffer"]["seen"] == b["buffer"]["seen"]
    assert all(torch.equal(a["buffer"]["data"][k], b["buffer"]["data"][k]) for k in a["buffer"]["data"])


# --------------------------------------------------------------------------- DDP
def test_two_process_ddp_trains_in_sync_and_matches_one_process_metrics(tmp_path):
    """2 processes (gloo): both ranks end with identical weights (gradients averaged for both
    optimisers), and validation over 2 uneven shards (9 + 8 samples, 3 and 2 batches), during
    fit and with validate_ape, equals 1 process to float32 round-off (relative 1e-5; the
    batches are composed differently)."""
    rc, out = _finish(_run([HERE / "_ddp_script.py", tmp_path, "--devices", 2]), timeout=300)
    assert rc == 0, out
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert r0["world_size"] == r1["world_size"] == 2
    assert r0["steps_done"] == r1["steps_done"] == 3  # 22 samples -> 11 per rank -> 3 batches of <= 4
    assert r0["buffer_seen"] == r1["buffer_seen"] == 11
    assert not _same_weights(r0["state_dict"], r1["state_dict"])
    assert math.isfinite(r0["history"][0]["router_loss"]) and math.isfinite(r0["history"][0]["deep_loss"])
    ck = torch.load(tmp_path / "last.ckpt", weights_only=True)
    ranks = ck["apekit"]["ranks"]
    assert len(ranks) == 2 and not torch.equal(ranks[0]["buffer"]["data"]["rank_error"],
                                               ranks[1]["buffer"]["data"]["rank_error"])
    ddp = json.loads((tmp_path / "ddp_metrics.json").read_text())
    single = validate_ape(load_ape_module(tmp_path / "last.ckpt"), RandomBatchDataset(17, seed=5, stop_below_speed=6.0),
                          batch_size=4)
    during_fit = r0["val_history"][-1]
    assert r1["val_history"] == r0["val_history"]  # reduced: every rank has the global numbers
    assert ddp["val/num_samples"] == single["val/num_samples"] == during_fit["val/num_samples"] == 17
    assert set(ddp) == set(single) == set(during_fit) - {"epoch"}
    for k in single:
        assert ddp[k] == pytest.approx(single[k], rel=1e-5, abs=1e-7), k
        assert during_fit[k] == pytest.approx(single[k], rel=1e-5, abs=1e-7), k
