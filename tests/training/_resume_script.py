"""Helper for tests/training: tiny-ensemble builders and a training run that can kill itself.

Builders (imported by test_lightning.py and _ddp_script.py): :func:`tiny_ape` (MTR small with
d_model 32, 1 encoder / decoder layer, 16 intention points, F = 12; constant velocity; the
learned router) and :class:`RandomBatchDataset` (samples of :func:`apekit.testing.random_batch`,
assembled per batch like ``SampleDataset.__getitems__``).

As a script::

    python _resume_script.py OUT_DIR --epochs 3 [--signal KILL|TERM|INT --at-step S]

trains with :func:`apekit.training.fit_ape` (resuming from OUT_DIR/last.ckpt when present) and
writes OUT_DIR/result.pt (final weights, history, steps). With ``--signal``, the process sends
itself that signal at the start of global training step S (counted over the whole run,
resumed steps included) — SIGKILL leaves no chance to save; SIGTERM / SIGINT go through the
checkpoint callback's stop-at-step-boundary path.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import Any, Dict, Sequence

import torch
from torch.utils.data import Dataset

from apekit.testing import random_batch

F = 12
PAST = 11
TINY_MTR = dict(
    d_model=32, decoder_d_model=32, num_attn_heads=4, num_encoder_layers=1, num_decoder_layers=1,
    num_attn_neighbors=6, num_map_neighbors=5, num_intention_points=16, future_len=F,
    agent_mlp_channels=32, map_mlp_channels=16, num_input_attr_agent=18 + PAST,
)


def tiny_ape(seed: int = 0, width: int = 64):
    """A tiny APE (deterministic weights for a given seed)."""
    import apekit
    from apekit.routing.ensemble import APE

    torch.manual_seed(seed)
    mtr = apekit.create_expert("mtr", variant="small", **TINY_MTR)
    cv = apekit.create_expert("constvel", future_len=F)
    router = apekit.create_router("learned", embedding_dim=32, future_len=F, num_modes=6, num_experts=2, width=width)
    return APE([mtr, cv], router)


class RandomBatchDataset(Dataset):
    """``n`` random UniTraj samples (``random_batch``); ``__getitems__`` returns a collated batch.

    ``stop_below_speed``: centre agents slower than this (m/s) brake to a stop at once (their
    ground-truth future stays at the origin), so constant velocity is wrong exactly for them;
    faster ones keep constant velocity (the rule expert is exact). An easy signal for the router.
    """

    def __init__(self, n: int, seed: int = 0, *, num_agents: int = 6, num_roads: int = 8, num_points: int = 6,
                 stop_below_speed: float = 0.0) -> None:
        b = random_batch(n, num_agents=num_agents, past_len=PAST, future_len=F, num_roads=num_roads,
                         num_points=num_points, seed=seed)
        d = b["input_dict"]
        if stop_below_speed > 0:
            speed = d["center_objects_world"][:, 7]
            stop = speed < stop_below_speed
            d["center_gt_trajs"][stop, :, :3] = 0.0
            d["obj_trajs_future_state"][stop, 0, :, :] = 0.0
        self.d = d
        self.n = n

    def __len__(self) -> int:
        return self.n

    def _take(self, ids: Sequence[int]) -> Dict[str, Any]:
        idx = torch.as_tensor(list(ids), dtype=torch.long)
        out = {k: (v[idx] if isinstance(v, torch.Tensor) else [v[i] for i in idx.tolist()]) for k, v in self.d.items()}
        return {"batch_size": len(idx), "input_dict": out}

    def __getitems__(self, ids: Sequence[int]) -> Dict[str, Any]:
        return self._take(ids)

    def __getitem__(self, i: int) -> Dict[str, Any]:
        return {k: v[0] for k, v in self._take([i])["input_dict"].items()}


class _SelfSignal:
    """A callback that sends this process ``sig`` at the start of global step ``at_step``."""

    def __new__(cls, sig: int, at_step: int):
        import pytorch_lightning as pl

        class SelfSignal(pl.Callback):
            def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
                if pl_module.steps_done == at_step:
                    sys.stdout.flush()
                    os.kill(os.getpid(), sig)

        return SelfSignal()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out_dir")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--n", type=int, default=24)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--signal", choices=["KILL", "TERM", "INT"])
    ap.add_argument("--at-step", type=int, default=-1)
    args = ap.parse_args()
    torch.set_num_threads(1)

    from apekit.training import TrainingConfig, fit_ape

    callbacks = []
    if args.signal:
        callbacks.append(_SelfSignal(getattr(signal, f"SIG{args.signal}"), args.at_step))
    config = TrainingConfig(seed=3, lr=1e-3, router_lr=1e-3, buffer_capacity=40, router_batch_size=8)
    module = fit_ape(tiny_ape(seed=1), RandomBatchDataset(args.n, seed=2, stop_below_speed=6.0), config=config,
                     max_epochs=args.epochs, batch_size=args.batch_size, out_dir=args.out_dir, logger=False,
                     callbacks=callbacks)
    torch.save({"state_dict": {k: v.clone() for k, v in module.state_dict().items()},
                "history": module.history, "steps_done": module.steps_done,
                "buffer": module.buffer.state_dict()}, Path(args.out_dir) / "result.pt")


if __name__ == "__main__":
    main()
