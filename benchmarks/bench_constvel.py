"""Constant-velocity family throughput: centre agents predicted per second on CPU.

Builds one batch of B centre agents (N = 1 agent slot, T = 11 past steps, F = 80 future steps)
with ``apekit.testing.random_batch`` and times ``predict`` (median of 5 after a warm-up) for
each rule expert, with 1 torch thread. Target: >= 1,000,000 agents/s for constant velocity.

Usage: python benchmarks/bench_constvel.py [--batch 200000]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import apekit
from apekit.testing import random_batch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=200_000)
    ap.add_argument("--future", type=int, default=80)
    args = ap.parse_args()
    torch.set_num_threads(1)
    batch = random_batch(args.batch, num_agents=1, past_len=11, future_len=args.future, num_roads=1, num_points=2)
    print(f"B={args.batch} centre agents, T=11, F={args.future}, 1 torch thread, median of 5 after warm-up")
    for name in ("constvel", "constacc", "constturn"):
        expert = apekit.create_expert(name, future_len=args.future)
        expert.predict(batch)
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            expert.predict(batch)
            times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        print(f"{name:<10} {med * 1e3:8.1f} ms  {args.batch / med:12,.0f} agents/s")


if __name__ == "__main__":
    main()
