"""Benchmark of the Wayformer expert on CPU against UniTraj's Wayformer.

Every configuration runs in its own subprocess (so ``ru_maxrss`` is that configuration's own
peak resident memory) with ``torch.set_num_threads(2)``, on a random UniTraj batch of
UniTraj's Wayformer data sizes: B = 32, 32 agents × 21 past steps, 384 map polylines × 30
points, F = 60 (``apekit.testing.random_batch``, 90 % of steps / points valid).

- train step: forward + loss + backward + AdamW step; median of ``--steps`` steps after one
  warm-up step (train mode, dropout on).
- no-grad forward: eval mode under ``torch.no_grad``; median of ``--steps`` after one warm-up;
  also reported per sample.
- process CPU time of the same steps, the thread utilisation (CPU time / wall time / threads)
  and the 1-minute load average are printed too: on a shared machine a utilisation well below
  1 means the wall times include waiting for the CPU (``--max-load`` waits for a quiet one).

The ``unitraj`` variant has UniTraj's Wayformer architecture size (15.2 M parameters); its
times are printed beside UniTraj's own, measured on this kind of machine (2 CPU cores,
torch 2.13, 2 threads, same batch sizes): 28.5 s per training step, 7.1 s per no-grad forward.

    python benchmarks/bench_wayformer.py                         # unitraj, small, paper
    python benchmarks/bench_wayformer.py --variants unitraj --steps 3
    python benchmarks/bench_wayformer.py --variants unitraj+factorized
    python benchmarks/bench_wayformer.py --max-load 1.0   # on a shared machine: wait for quiet
    python benchmarks/bench_wayformer.py --omp-wait-policy PASSIVE   # shared machine: no spinning

``--omp-wait-policy`` sets ``OMP_WAIT_POLICY`` in each child (libgomp reads it once, at start):
with the default (spinning) policy on a machine with more runnable threads than cores, the
OpenMP workers spin between parallel regions on the cores the main thread needs, and a step is
several times slower (a B = 8 ``unitraj`` train step: 24 s default, 6 s PASSIVE, load ~4). FLOPs
and the fraction of the matmul peak: ``bench_flops.py``.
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

UNITRAJ_TRAIN_S = 28.5  # UniTraj Wayformer, B=32, forward+backward+AdamW, median (24.7-31.1)
UNITRAJ_INFER_S = 7.1  # UniTraj Wayformer, B=32, no-grad forward
SHAPES = dict(num_agents=32, past_len=21, future_len=60, num_roads=384, num_points=30)
#: name -> (variant, overrides)
CONFIGS = {
    "unitraj": ("unitraj", {}),
    "unitraj+factorized": ("unitraj", {"factorized_time_agent": True}),
    "small": ("small", {}),
    "paper": ("paper", {}),
}


def _peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


def timed(fn):
    """``(wall seconds, process CPU seconds)`` of one call of ``fn``."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def timing_summary(train, inference) -> dict:
    """Medians (and every sample) of the ``timed`` train and inference steps: ``train_s``,
    ``train_all_s``, ``train_cpu_s``, ``infer_s``, ``infer_all_s``, ``infer_cpu_s`` (seconds)."""
    return {
        "train_s": statistics.median(t for t, _ in train),
        "train_all_s": [t for t, _ in train],
        "train_cpu_s": statistics.median(c for _, c in train),
        "infer_s": statistics.median(t for t, _ in inference),
        "infer_all_s": [t for t, _ in inference],
        "infer_cpu_s": statistics.median(c for _, c in inference),
    }


def build_steps(name: str, batch_size: int):
    """``(model, batch, train_step, infer)`` of configuration ``name`` (seeded): ``train_step``
    is forward + loss + backward + AdamW step, ``infer`` a no-grad forward (shared with
    ``bench_flops.py``)."""
    import torch

    from apekit.testing import random_batch
    from apekit_plugins.wayformer import create_wayformer

    variant, overrides = CONFIGS[name]
    torch.manual_seed(0)
    model = create_wayformer(variant, **overrides)
    batch = random_batch(batch_size, seed=0, **SHAPES)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def train_step() -> None:
        losses = model.loss(batch, model(batch))
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()

    def infer() -> None:
        with torch.no_grad():
            model(batch)

    return model, batch, train_step, infer


def child(name: str, batch_size: int, steps: int, threads: int) -> dict:
    """Measure one configuration in this process; returns a JSON-able dict."""
    import torch

    torch.set_num_threads(threads)
    from apekit_plugins.wayformer import count_parameters

    model, batch, train_step, infer = build_steps(name, batch_size)

    load_before = os.getloadavg()[0]
    model.train()
    train_step()
    train = [timed(train_step) for _ in range(steps)]
    model.eval()
    infer()
    inference = [timed(infer) for _ in range(steps)]
    return {
        "name": name,
        "params": count_parameters(model),
        **timing_summary(train, inference),
        "load_avg_1min": [load_before, os.getloadavg()[0]],
        "infer_ms_per_sample": 1000 * statistics.median(t for t, _ in inference) / batch_size,
        "peak_rss_gib": _peak_rss_gib(),
        "batch_size": batch_size,
    }


def _wait_for_load(max_load: float, max_wait_s: float) -> None:
    """Sleep until the 1-minute load average drops below ``max_load`` (at most ``max_wait_s``)."""
    t0 = time.monotonic()
    while os.getloadavg()[0] >= max_load and time.monotonic() - t0 < max_wait_s:
        time.sleep(5.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", nargs="+", default=["unitraj", "small", "paper"], choices=sorted(CONFIGS))
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=3, help="timed steps after one warm-up (median)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-load", type=float, default=None,
                    help="before each configuration wait until the 1-min load average is below this")
    ap.add_argument("--max-wait", type=float, default=1800.0, help="longest wait for --max-load, s")
    ap.add_argument("--omp-wait-policy", choices=["inherit", "PASSIVE", "ACTIVE"], default="inherit",
                    help="OMP_WAIT_POLICY of the children (default: this process's environment)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.batch_size, args.steps, args.threads)))
        return 0

    print(
        f"Wayformer CPU benchmark: torch threads={args.threads}, B={args.batch_size}, "
        f"{SHAPES['num_agents']} agents x {SHAPES['past_len']} steps, {SHAPES['num_roads']} roads x "
        f"{SHAPES['num_points']} points, F={SHAPES['future_len']}; median of {args.steps} after 1 "
        "warm-up; one subprocess per configuration (peak RSS = its ru_maxrss); OMP_WAIT_POLICY "
        + (args.omp_wait_policy if args.omp_wait_policy != "inherit"
           else os.environ.get("OMP_WAIT_POLICY", "(unset: libgomp default)"))
    )
    results = []
    for name in args.variants:
        if args.max_load is not None:
            _wait_for_load(args.max_load, args.max_wait)
        cmd = [sys.executable, __file__, "--child", name, "--batch-size", str(args.batch_size),
               "--steps", str(args.steps), "--threads", str(args.threads)]
        env = dict(os.environ)
        if args.omp_wait_policy != "inherit":
            env["OMP_WAIT_POLICY"] = args.omp_wait_policy
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            print(f"{name}: FAILED\n{proc.stderr}", file=sys.stderr)
            return proc.returncode
        res = json.loads(proc.stdout.strip().splitlines()[-1])
        results.append(res)
        print(
            f"{name:>19}: {res['params'] / 1e6:6.2f} M params | train step {res['train_s']:6.2f} s "
            f"(runs {', '.join(f'{t:.2f}' for t in res['train_all_s'])}) | no-grad forward "
            f"{res['infer_s']:6.2f} s = {res['infer_ms_per_sample']:7.1f} ms/sample | "
            f"peak RSS {res['peak_rss_gib']:.2f} GiB",
            flush=True,
        )
        print(
            f"{'':>19}  process CPU time: train step {res['train_cpu_s']:.2f} s, no-grad forward "
            f"{res['infer_cpu_s']:.2f} s; thread utilisation (CPU / wall / threads) "
            f"{res['train_cpu_s'] / res['train_s'] / args.threads:.2f}; 1-min load average "
            f"before/after {res['load_avg_1min'][0]:.2f}/{res['load_avg_1min'][1]:.2f} "
            "(utilisation well below 1 or load above the core count: other processes shared the "
            "cores and the wall times are inflated)",
            flush=True,
        )
        if name.startswith("unitraj") and args.batch_size == 32:
            print(
                f"{'':>19}  vs UniTraj's Wayformer (15.2 M): train step {UNITRAJ_TRAIN_S} s -> "
                f"{UNITRAJ_TRAIN_S / res['train_s']:.2f}x faster (target >= 1.5x); no-grad forward "
                f"{UNITRAJ_INFER_S} s -> {UNITRAJ_INFER_S / res['infer_s']:.2f}x faster",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
