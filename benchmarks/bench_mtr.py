"""Benchmark of the MTR expert on CPU: train-step time, inference time, peak memory, parameters.

Each configuration runs in its own subprocess (so ``ru_maxrss`` is that configuration's peak
resident memory) with ``torch.set_num_threads(2)`` (``--threads``), on a random UniTraj batch of MTR's data
sizes: B = 32, 64 agents × 21 past steps, 768 map polylines × 20 points, F = the preset's
horizon (small 60, paper 80). Train step = forward + loss + backward + AdamW step; the time is
the median of ``--steps`` steps after one warm-up step. Inference = eval-mode forward under
``torch.no_grad`` on the same batch (median of ``--steps`` after one warm-up), per sample.
Wall time and CPU time (user + system, all threads) are both printed: on a machine shared with
other jobs the wall time inflates, and the 1-min load average is printed beside it.

    python benchmarks/bench_mtr.py                  # small and paper
    python benchmarks/bench_mtr.py --variants paper --steps 3
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

ANCHOR = (
    "anchor: UniTraj's MTR (65.2 M params) does not run on CPU at all (custom CUDA kNN / local-"
    "attention ops, hard-coded .cuda()); naive CPU replacements of its kNN/local attention run out "
    "of 24 GiB at B=32."
)


def _cpu_s() -> float:
    """User + system CPU seconds of this process (all threads): less sensitive than wall time
    to other jobs on a shared machine."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


def child(variant: str, batch_size: int, steps: int, overrides: dict, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    from apekit.testing import random_batch
    from apekit_plugins.mtr import create_mtr

    torch.manual_seed(0)
    model = create_mtr(variant, **overrides)
    F = model.config["future_len"]
    batch = random_batch(batch_size, num_agents=64, past_len=21, future_len=F, num_roads=768, num_points=20, seed=0)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    rss_before = _rss_gib()

    def train_step() -> tuple:
        t0, c0 = time.perf_counter(), _cpu_s()
        losses = model.loss(batch, model(batch))
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()
        return time.perf_counter() - t0, _cpu_s() - c0

    model.train()
    train_step()  # warm-up
    train = [train_step() for _ in range(steps)]
    train_times = [w for w, _ in train]
    rss_train = _rss_gib()

    model.eval()

    def infer() -> tuple:
        t0, c0 = time.perf_counter(), _cpu_s()
        with torch.no_grad():
            model(batch)
        return time.perf_counter() - t0, _cpu_s() - c0

    infer()
    inference = [infer() for _ in range(steps)]
    infer_times = [w for w, _ in inference]
    return {
        "variant": variant,
        "overrides": overrides,
        "params_M": sum(p.numel() for p in model.parameters()) / 1e6,
        "batch_size": batch_size,
        "threads": threads,
        "future_len": F,
        "train_step_s_median": statistics.median(train_times),
        "train_step_s_all": [round(t, 2) for t in train_times],
        "train_step_cpu_s_median": statistics.median(c for _, c in train),
        "infer_cpu_ms_per_sample": 1e3 * statistics.median(c for _, c in inference) / batch_size,
        "infer_ms_per_sample": 1e3 * statistics.median(infer_times) / batch_size,
        "rss_after_build_GiB": rss_before,
        "peak_rss_GiB": rss_train,
        "peak_rss_incl_inference_GiB": _rss_gib(),
        "loadavg_1min_end": os.getloadavg()[0],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["small", "paper"])
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, nargs="+", default=[2],
                    help="torch threads (several values: one run each; 1 is steadier on a busy machine)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON", help="config overrides, e.g. activation_checkpointing=false")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    if args.child:
        print(json.dumps(child(args.child, args.batch_size, args.steps, overrides, args.threads[0])))
        return
    print(f"MTR CPU benchmark: B={args.batch_size}, 64 agents x 21 steps, 768 roads x 20 points, "
          f"torch threads={args.threads}, median of {args.steps} steps after 1 warm-up, one subprocess per config; "
          f"{os.cpu_count()} CPUs, 1-min load average at start {os.getloadavg()[0]:.2f}")
    for variant, threads in [(v, t) for v in args.variants for t in args.threads]:
        cmd = [sys.executable, __file__, "--child", variant, "--batch-size", str(args.batch_size), "--steps", str(args.steps)]
        cmd += ["--threads", str(threads), "--set", *args.set]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{variant}: FAILED (exit {out.returncode})\n{out.stderr[-2000:]}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"{r['variant']:>6}{' ' + str(r['overrides']) if r['overrides'] else ''} ({r['threads']} thr): "
            f"{r['params_M']:.2f} M params, F={r['future_len']} | train step "
            f"{r['train_step_s_median']:.2f} s wall (steps {r['train_step_s_all']}; "
            f"{r['train_step_cpu_s_median']:.2f} CPU-s) | inference {r['infer_ms_per_sample']:.1f} ms/sample wall "
            f"({r['infer_cpu_ms_per_sample']:.1f} CPU-ms) | peak RSS {r['peak_rss_GiB']:.2f} GiB "
            f"(after build {r['rss_after_build_GiB']:.2f} GiB; target <= 8 GiB) | load average at end "
            f"{r['loadavg_1min_end']:.2f}"
        )
    print(ANCHOR)


if __name__ == "__main__":
    main()
