"""Evidence for the experts: `small` MTR and `small` Wayformer trained on the synthetic `urban`
domain, evaluated on held-out `urban` scenes against constant velocity.

What it does: builds `synthetic:urban?n=N&seed=S` with the `small` builder preset (11 past /
80 future steps at 10 Hz), splits it by scenario (70/10/20, seeded), trains each deep expert
alone for E epochs (AdamW, lr halved every 2 epochs; no router update: the oracle router is
attached only so the ensemble can be evaluated), and scores every expert on the test split with
the official metrics (Waymo convention, K = 6) plus UniTraj's per-sample minADE6 / minFDE6.
Prints the table, wall time per expert and the command line.

Usage: python benchmarks/train_experts_urban.py [--scenarios 200] [--epochs 10] [--experts mtr,wayformer]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from apekit.bench.config import BenchConfig
from apekit.bench.runner import _batches, _make_expert, split_domain, train_ape
from apekit.data.config import builder_config
from apekit.routing.ensemble import APE
from apekit.evaluation import collect, score
from apekit.registry import create_router


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", type=int, default=200)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--experts", default="mtr,wayformer")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = BenchConfig(epochs=args.epochs, seed=args.seed)
    builder = builder_config(cfg.builder_preset)
    t0 = time.perf_counter()
    urban = split_domain(f"synthetic:urban?n={args.scenarios}&seed={args.seed}", builder, cfg, progress=False)
    print(f"urban samples train/val/test: {len(urban.train)}/{len(urban.val)}/{len(urban.test)} "
          f"(built in {time.perf_counter() - t0:.0f} s)")
    rows = []
    cv_done = False
    for name in args.experts.split(","):
        t0 = time.perf_counter()
        deep = _make_expert(name, builder, cfg, args.seed)
        cv = _make_expert("constvel", builder, cfg, args.seed)
        ape = APE([deep, cv], create_router("oracle"))
        hist = train_ape(ape, urban, cfg, seed=args.seed, desc=f"train {name}", progress=False)
        train_s = time.perf_counter() - t0
        data = collect(ape, _batches(urban.test, 64, shuffle=False, seed=0))
        for expert in ([name, "constvel"] if not cv_done else [name]):
            traj, probs = data.candidate(expert)
            r = score(traj, probs, data, convention="waymo", k=6)
            e = data.names.index(expert)
            rows.append((expert, r.minADE, r.minFDE, r.miss_rate, r.mAP, float(np.nanmean(data.min_ade[:, e])),
                         train_s if expert == name else 0.0, sum(p.numel() for p in deep.parameters()) if expert == name else 0))
        cv_done = True
        print(f"{name}: {sum(p.numel() for p in deep.parameters())} parameters, trained {args.epochs} epochs in "
              f"{train_s:.0f} s; final epoch deep loss {hist[-1].get('deep/loss', float('nan')):.3f}")
    print()
    print(f"{'expert':<10} {'minADE6':>8} {'minFDE6':>8} {'MR':>6} {'mAP':>6} {'minADE6(UniTraj)':>17} {'train s':>8}")
    for name, ade, fde, mr, m_ap, ade_u, secs, _ in rows:
        print(f"{name:<10} {ade:>8.3f} {fde:>8.3f} {mr:>6.3f} {m_ap:>6.3f} {ade_u:>17.3f} {secs:>8.0f}")
    cv = next(r for r in rows if r[0] == "constvel")
    for r in rows:
        if r[0] != "constvel":
            print(f"{r[0]} vs constvel: minADE6 {100 * (1 - r[1] / cv[1]):+.1f}%, minFDE6 {100 * (1 - r[2] / cv[2]):+.1f}% "
                  "(positive = better than constant velocity)")
    print("metrics: Waymo convention (3/5/8 s, K=6) on held-out urban scenes; command:", " ".join(sys.argv))


if __name__ == "__main__":
    main()
