"""apekit's AdamW (:func:`apekit.optim.adamw`) against PyTorch's default on the CPU.

For each model — the learned router (width 256, beside the small MTR), the small MTR, the paper
MTR — two copies start from the same weights; one steps with ``apekit.optim.adamw`` (multi-tensor
up to ``apekit.optim.FOREACH_MAX_ELEMENTS`` parameter elements, the default above) and the
other with ``torch.optim.AdamW(..., foreach=None)`` (PyTorch's default: the per-tensor for-loop
on CPU tensors); ``--forced-foreach`` also times ``foreach=True`` on every model, the measurement
behind the threshold. Both get the same random gradients every step, the two are timed alternating
(which one goes first flips every repetition), and the benchmark prints the median optimiser
step of each, their ratio (measured in the same run) and whether the weights are still
bit-identical after every step. Then the same for a whole small-MTR training step at batch 16
(forward + MTR loss + backward + the optimiser step) on a random UniTraj batch.

One torch thread by default (``--threads``): on a shared machine more threads mostly measure
contention.

    python benchmarks/bench_optim.py [--reps 40] [--threads 1] [--forced-foreach]
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
from typing import Callable, Dict

import torch

import apekit
from apekit.optim import adamw
from apekit.testing import random_batch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_router_overhead import paired  # noqa: E402  (the same alternating A/B timing)

PAST, FUTURE = 11, 80
#: Untimed pairs before the timed ones (their steps count for the bit-identity check).
WARMUP = 3


def models() -> Dict[str, torch.nn.Module]:
    torch.manual_seed(0)
    small = apekit.create_expert("mtr", variant="small", future_len=FUTURE, num_input_attr_agent=18 + PAST)
    paper = apekit.create_expert("mtr", variant="paper", future_len=FUTURE, num_input_attr_agent=18 + PAST)
    router = apekit.create_router("learned", embedding_dim=small.embedding_dim, future_len=FUTURE,
                                  num_modes=small.num_modes, num_experts=2, width=256)
    return {"learned router (w 256)": router, "MTR small": small, "MTR paper": paper}


def same(x: torch.nn.Module, y: torch.nn.Module) -> bool:
    return all(torch.equal(p, q) for p, q in zip(x.parameters(), y.parameters()))


def forced_foreach(params, *, lr: float, weight_decay: float) -> torch.optim.AdamW:
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, foreach=True)


def bench_step(name: str, model: torch.nn.Module, reps: int, make=adamw, label: str = "apekit") -> None:
    ours, theirs = copy.deepcopy(model), copy.deepcopy(model)
    opt_ours = make(ours.parameters(), lr=1e-4, weight_decay=0.01)
    opt_theirs = torch.optim.AdamW(theirs.parameters(), lr=1e-4, weight_decay=0.01)
    g = torch.Generator().manual_seed(0)
    pool = [[torch.randn(p.shape, generator=g) for p in model.parameters()] for _ in range(4)]
    state = {"i": 0, "identical": True}

    def step(params, opt) -> Callable[[], None]:
        def run() -> None:
            for p, grad in zip(params, pool[state["i"] % len(pool)]):
                p.grad = grad
            opt.step()
        return run

    def pair_done() -> None:
        state["i"] += 1
        state["identical"] &= same(ours, theirs)

    a, b = step(list(ours.parameters()), opt_ours), step(list(theirs.parameters()), opt_theirs)
    ta, tb = paired(a, b, reps, WARMUP, after_pair=pair_done)
    ma, mb = statistics.median(ta), statistics.median(tb)
    n = sum(1 for _ in model.parameters())
    foreach = opt_ours.param_groups[0]["foreach"]
    print(f"  {name:<24} {n:4d} tensors, {sum(p.numel() for p in model.parameters()) / 1e6:6.2f} M params | "
          f"{label} (foreach={foreach}) {ma * 1e3:8.3f} ms | torch default {mb * 1e3:8.3f} ms | ratio {ma / mb:.3f} | "
          f"bit-identical after {reps + WARMUP} steps: {state['identical']}")


def bench_training_step(reps: int, batch_size: int = 16) -> None:
    torch.manual_seed(0)
    model = apekit.create_expert("mtr", variant="small", future_len=FUTURE, num_input_attr_agent=18 + PAST)
    ours, theirs = copy.deepcopy(model), copy.deepcopy(model)
    ours.train()
    theirs.train()
    opt_ours = adamw(ours.parameters(), lr=1e-4, weight_decay=0.01)
    opt_theirs = torch.optim.AdamW(theirs.parameters(), lr=1e-4, weight_decay=0.01)
    batch = random_batch(batch_size, num_agents=32, past_len=PAST, future_len=FUTURE, num_roads=128, num_points=20)

    steps = {id(ours): 0, id(theirs): 0}

    def step(m, opt) -> Callable[[], None]:
        def run() -> None:
            torch.manual_seed(steps[id(m)])  # the same dropout draws for the two copies' n-th step
            steps[id(m)] += 1
            loss = m.loss(batch, m(batch))["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return run

    ta, tb = paired(step(ours, opt_ours), step(theirs, opt_theirs), reps, WARMUP)
    ma, mb = statistics.median(ta), statistics.median(tb)
    print(f"  MTR small training step B={batch_size}: apekit {ma * 1e3:8.2f} ms | torch default {mb * 1e3:8.2f} ms | "
          f"ratio {ma / mb:.3f} | weights bit-identical after {reps + WARMUP} steps each: {same(ours, theirs)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=40, help="timed optimiser steps per model (training steps: a quarter)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--forced-foreach", action="store_true",
                    help="also time foreach=True on every model (the threshold's measurement)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"AdamW on CPU: torch {torch.__version__}, torch threads={torch.get_num_threads()}; medians of alternating "
          f"timings, ratio = apekit.optim.adamw / torch.optim.AdamW(foreach=None)")
    for name, model in models().items():
        bench_step(name, model, args.reps)
        if args.forced_foreach:
            bench_step(name, model, args.reps, make=forced_foreach, label="foreach=True")
    bench_training_step(max(5, args.reps // 4))


if __name__ == "__main__":
    main()
