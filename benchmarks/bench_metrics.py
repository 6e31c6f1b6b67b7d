"""Benchmark: the full metric suite on 100,000 samples × 6 modes × 80 steps, both conventions.

Target: under 2 s on one core for both conventions together (``evaluate`` with headings and
velocities, so miss rate, mAP and Soft mAP are computed too; trajectory types classified from
the ground truth). Inputs are float32, as a model emits them; input generation is not timed.

Run: ``python benchmarks/bench_metrics.py [--samples N] [--repeats R]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from apekit.metrics import evaluate  # noqa: E402


def make_inputs(n: int, k: int = 6, f: int = 80, seed: int = 0) -> dict:
    """Random but plausible inputs: smooth ground truth, noisy modes, some invalid steps."""
    rng = np.random.default_rng(seed)
    dt = 0.1
    speed = rng.uniform(0.0, 20.0, size=(n, 1)).astype(np.float32)
    yaw_rate = rng.normal(0.0, 0.15, size=(n, 1)).astype(np.float32)
    t = (np.arange(1, f + 1, dtype=np.float32) * dt)[None, :]
    heading = yaw_rate * t  # [N, F]
    vx, vy = speed * np.cos(heading), speed * np.sin(heading)
    gt = np.stack([np.cumsum(vx, 1) * dt, np.cumsum(vy, 1) * dt], -1).astype(np.float32)
    noise = rng.normal(0.0, 1.0, size=(n, k, 1, 2)).astype(np.float32) * t[..., None] * 0.8
    pred = gt[:, None] + noise
    logits = rng.normal(size=(n, k)).astype(np.float32)
    probs = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    valid = rng.random((n, f)) > 0.02
    valid[rng.random(n) < 0.05, -20:] = False  # some tracks end early
    return {
        "pred": pred,
        "probs": probs,
        "gt": gt,
        "gt_valid": valid,
        "gt_heading": heading.astype(np.float32),
        "current_velocity": np.concatenate([speed, np.zeros_like(speed)], 1),
        "gt_velocity": np.stack([vx, vy], -1).astype(np.float32),
        "object_type": rng.integers(1, 4, size=n),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    t0 = time.perf_counter()
    data = make_inputs(args.samples)
    gen_s = time.perf_counter() - t0
    n, k, f, _ = data["pred"].shape
    print(f"inputs: {n} samples x {k} modes x {f} steps, float32 "
          f"({data['pred'].nbytes / 2**20:.0f} MiB of predictions), generated in {gen_s:.1f} s (not timed)")
    print(f"numpy {np.__version__}, python {platform.python_version()}, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, one process")

    wall = {"waymo": [], "av2": []}
    cpu = {"waymo": [], "av2": []}
    results = {}
    for _ in range(args.repeats):
        for conv in wall:
            t0, c0 = time.perf_counter(), time.process_time()
            results[conv] = evaluate(convention=conv, k=6, **data)
            wall[conv].append(time.perf_counter() - t0)
            cpu[conv].append(time.process_time() - c0)
    for conv, ts in wall.items():
        r = results[conv]
        print(f"{conv:5s}: wall best {min(ts):.3f} s, median {statistics.median(ts):.3f} s; "
              f"cpu best {min(cpu[conv]):.3f} s ({len(ts)} runs) | minADE {r.minADE:.4f} "
              f"minFDE {r.minFDE:.4f} MR {r.miss_rate:.4f} mAP {r.mAP:.4f} softmAP {r.soft_mAP:.4f}"
              + (f" brier-minFDE {r.brier_minFDE:.4f}" if r.brier_minFDE is not None else ""))
    both = [a + b for a, b in zip(wall["waymo"], wall["av2"])]
    both_cpu = [a + b for a, b in zip(cpu["waymo"], cpu["av2"])]
    verdict = "PASS" if min(both) < 2.0 else "SLOWER THAN TARGET"
    print(f"both : wall best {min(both):.3f} s, median {statistics.median(both):.3f} s; "
          f"cpu best {min(both_cpu):.3f} s (target < 2 s wall) -> {verdict}")
    print(f"load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
          "(shared with other processes: wall times are noisy under load)")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory of the process: {peak:.0f} MiB")


if __name__ == "__main__":
    main()
