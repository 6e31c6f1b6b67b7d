"""Helper for tests/training: a 2-process DDP (gloo, CPU) training + evaluation run.

    python _ddp_script.py OUT_DIR [--devices 2] [--epochs 1] [--n-train 22] [--n-val 21]

Lightning's ``strategy="ddp"`` re-runs this script once per extra rank (so everything here is
deterministic and under ``__main__``). It trains the tiny APE of ``_resume_script`` with
:func:`apekit.training.fit_ape`, then evaluates the result with :func:`validate_ape` on the
same processes, and writes

- ``OUT_DIR/rank{r}.pt`` on every rank: that rank's final weights, step counter and history;
- ``OUT_DIR/ddp_metrics.json`` on rank 0: the validation metrics over ``devices`` processes.

The sizes are chosen so that the shards are uneven (22 training samples over 2 ranks with
batch 4: padded to 11 per rank; 17 validation samples: 9 + 8, nothing padded, so the ranks run
3 and 2 validation batches). Validation runs during fit (through the DDP wrapper) and again
with ``validate_ape`` (``trainer.validate``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from _resume_script import RandomBatchDataset, tiny_ape


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out_dir")
    ap.add_argument("--devices", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--n-train", type=int, default=22)
    ap.add_argument("--n-val", type=int, default=17)
    args = ap.parse_args()
    torch.set_num_threads(1)

    from apekit.training import TrainingConfig, fit_ape, validate_ape

    out = Path(args.out_dir)
    train = RandomBatchDataset(args.n_train, seed=2, stop_below_speed=6.0)
    val = RandomBatchDataset(args.n_val, seed=5, stop_below_speed=6.0)
    config = TrainingConfig(seed=3, lr=1e-3, buffer_capacity=32, router_batch_size=8)
    module = fit_ape(tiny_ape(seed=1), train, val, config=config, max_epochs=args.epochs, batch_size=4, out_dir=out,
                     devices=args.devices, strategy="ddp", logger=False)
    rank = module.global_rank
    torch.save({"state_dict": module.state_dict(), "steps_done": module.steps_done, "history": module.history,
                "buffer_seen": module.buffer.seen, "world_size": module.trainer.world_size,
                "val_history": module.val_history},
               out / f"rank{rank}.pt")
    metrics = validate_ape(module, val, batch_size=4, devices=args.devices, strategy="ddp")
    if rank == 0:
        (out / "ddp_metrics.json").write_text(json.dumps(metrics, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
