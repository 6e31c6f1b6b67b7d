"""FLOPs per step, achieved GFLOP/s and the fraction of this machine's matmul peak, on CPU.

For a Wayformer variant (default ``unitraj``, UniTraj's Wayformer size, 15.2 M parameters) on a
random UniTraj batch of UniTraj's Wayformer data sizes (the shapes of ``bench_wayformer.py``:
B = 32, 32 agents x 21 past steps, 384 map polylines x 30 points, F = 60), in one process with
``torch.set_num_threads(--threads)`` (default 2):

- FLOPs of one train step (forward + loss + backward; dropout on) and of one no-grad forward,
  counted with ``torch.utils.flop_counter.FlopCounterMode`` (matrix products and attention:
  ``mm``/``addmm``/``bmm`` and SDPA, forward and backward, 2 FLOPs per multiply-add; the CPU
  flash-attention kernels are added to its table here, which it lacks). Elementwise work,
  LayerNorm, softmax and the AdamW update are not counted; they are memory-bound, not FLOPs.
- wall time (median of ``--steps`` after a warm-up) of the train step (+ AdamW step) and of the
  no-grad forward, the achieved GFLOP/s (counted FLOPs / wall time) and its fraction of
- the matmul peak measured in the same run: a ``--peak-size`` square fp32 ``torch.mm`` (default
  4096: 137 GFLOP) with the same thread count, best of 3, measured before and after the model
  (the larger of the two is the peak; their spread shows how much the load moved).

The anchor is UniTraj's own Wayformer measured on this kind of machine (2 CPU cores, 2 torch
threads, the same batch sizes): 28.5 s per train step on a quiet machine, 51.5 s under a load
average of ~5, 7.1 s per no-grad forward. The issue estimated its step at ~300 GFLOP; the same
architecture counted here is ~820 GFLOP (UniTraj's, attending over padded map points too, presumably no fewer),
so the report prints UniTraj's rate both ways.

With ``--baseline DIR`` (another copy of the ``plugins/wayformer`` package, e.g. from
``git worktree add /tmp/base HEAD`` -> ``/tmp/base/plugins/wayformer``) it instead times the
baseline's and this tree's train step with the same parameters and batch in one process,
alternating (A, B, B, A, ...), after checking their eval forwards agree, and prints the ratio.

On a shared machine launch it with ``OMP_WAIT_POLICY=PASSIVE``: with libgomp's default
(spinning) wait policy and more runnable threads than cores, every step is several times
slower (measured: a B = 8 unitraj train step 24 s -> 6 s at load ~4) and the times say more
about the load than about the model.

    python benchmarks/bench_flops.py                       # unitraj, 3 steps, 2 threads
    python benchmarks/bench_flops.py --steps 1 --json out.json
    OMP_WAIT_POLICY=PASSIVE python benchmarks/bench_flops.py --baseline /tmp/base/plugins/wayformer --steps 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections import defaultdict
from typing import Callable, Dict, Tuple

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_wayformer import CONFIGS, SHAPES, build_steps, timed, timing_summary  # noqa: E402  (the same model configs, batch and steps)

#: UniTraj's Wayformer on this kind of machine (B = 32, 2 threads): train step, quiet machine.
UNITRAJ_TRAIN_S = 28.5
#: The same, measured under a 1-minute load average of ~5 (the issue's side-by-side run).
UNITRAJ_TRAIN_LOADED_S = 51.5
#: UniTraj's Wayformer no-grad forward, B = 32.
UNITRAJ_INFER_S = 7.1
#: UniTraj's train step in GFLOP (the issue's estimate; not counted here).
UNITRAJ_TRAIN_GFLOP = 300.0

aten = torch.ops.aten


def _sdpa_cpu_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    from torch.utils.flop_counter import sdpa_flop_count

    return sdpa_flop_count(query_shape, key_shape, value_shape)


def _sdpa_cpu_backward_flops(grad_out_shape, query_shape, key_shape, value_shape, *args, out_shape=None,
                             **kwargs) -> int:
    from torch.utils.flop_counter import sdpa_backward_flop_count

    return sdpa_backward_flop_count(grad_out_shape, query_shape, key_shape, value_shape)


#: The CPU SDPA kernels FlopCounterMode's own table lacks (torch 2.13): same formulas as its
#: flash / efficient-attention entries (dense scores: padding keys are computed, then masked).
CPU_SDPA_FLOPS = {
    aten._scaled_dot_product_flash_attention_for_cpu: _sdpa_cpu_flops,
    aten._scaled_dot_product_flash_attention_for_cpu_backward: _sdpa_cpu_backward_flops,
}


def count_flops(fn: Callable[[], None]) -> Tuple[int, Dict[str, int]]:
    """Total FLOPs of ``fn()`` and the FLOPs per aten op."""
    counter = FlopCounterMode(display=False, custom_mapping=CPU_SDPA_FLOPS)
    with counter:
        fn()
    by_op: Dict[str, int] = defaultdict(int)
    for op, n in counter.get_flop_counts().get("Global", {}).items():
        by_op[str(op).replace("aten.", "")] += int(n)
    return counter.get_total_flops(), dict(by_op)


def matmul_peak(n: int, reps: int = 3) -> float:
    """Best GFLOP/s of ``reps`` fp32 ``n x n @ n x n`` products (after one warm-up)."""
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    out = torch.empty(n, n)
    torch.mm(a, b, out=out)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        torch.mm(a, b, out=out)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n**3 / best / 1e9


def run(name: str, batch_size: int, steps: int, peak_size: int) -> dict:
    from apekit_plugins.wayformer import count_parameters

    load = [os.getloadavg()[0]]
    peak_before = matmul_peak(peak_size)
    model, batch, train_step, infer = build_steps(name, batch_size)

    def forward_backward() -> None:
        model.loss(batch, model(batch))["loss"].backward()

    model.train()
    train_flops, train_by_op = count_flops(forward_backward)
    model.zero_grad(set_to_none=True)
    model.eval()
    # The forward's FLOPs are the same with or without autograd; counted with it on because
    # FlopCounterMode's module tracker trips over parameters used under no_grad (torch 2.13).
    infer_flops, infer_by_op = count_flops(lambda: model(batch))

    model.train()
    train_step()  # warm-up
    train = [timed(train_step) for _ in range(steps)]
    model.eval()
    infer()
    inference = [timed(infer) for _ in range(steps)]
    load.append(os.getloadavg()[0])
    peak_after = matmul_peak(peak_size)
    load.append(os.getloadavg()[0])
    return {
        "name": name,
        "params": count_parameters(model),
        "batch_size": batch_size,
        "threads": torch.get_num_threads(),
        "peak_gflops_before": peak_before,
        "peak_gflops_after": peak_after,
        "train_gflop": train_flops / 1e9,
        "train_gflop_by_op": {k: v / 1e9 for k, v in sorted(train_by_op.items(), key=lambda kv: -kv[1])},
        "infer_gflop": infer_flops / 1e9,
        "infer_gflop_by_op": {k: v / 1e9 for k, v in sorted(infer_by_op.items(), key=lambda kv: -kv[1])},
        **timing_summary(train, inference),
        "load_avg_1min": load,
    }


def _load_package(path: str, name: str):
    """Import the package directory ``path`` under the module name ``name``."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, os.path.join(path, "__init__.py"),
                                                  submodule_search_locations=[path])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def run_ab(name: str, baseline_dir: str, batch_size: int, steps: int) -> dict:
    """Train step of the baseline package (A) and this tree's (B), same parameters and batch,
    alternating A,B / B,A after one warm-up each; returns the times and the ratio of medians."""
    from apekit.testing import random_batch
    from apekit_plugins.wayformer import create_wayformer

    base = _load_package(os.path.abspath(baseline_dir), "_wayformer_baseline")
    variant, overrides = CONFIGS[name]
    torch.manual_seed(0)
    model_b = create_wayformer(variant, **overrides)
    torch.manual_seed(0)
    model_a = base.create_wayformer(variant, **overrides)
    model_a.load_state_dict(model_b.state_dict())
    batch = random_batch(batch_size, seed=0, **SHAPES)
    with torch.no_grad():
        model_a.eval()
        model_b.eval()
        pa, pb = model_a(batch), model_b(batch)
        max_diff = max(float((pa.gmm - pb.gmm).abs().max()), float((pa.logits - pb.logits).abs().max()))
    runs = {}
    for label, model in (("A", model_a), ("B", model_b)):
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

        def step(model=model, opt=opt) -> None:
            losses = model.loss(batch, model(batch))
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()

        model.train()
        runs[label] = step
    times: Dict[str, list] = {"A": [], "B": []}
    load = [os.getloadavg()[0]]
    for label in ("A", "B"):
        torch.manual_seed(1)
        runs[label]()  # warm-up
    for i in range(steps):
        for label in (("A", "B") if i % 2 == 0 else ("B", "A")):
            torch.manual_seed(100 + i)  # the same dropout masks for A and B
            times[label].append(timed(runs[label])[0])
        load.append(os.getloadavg()[0])
    ma, mb = statistics.median(times["A"]), statistics.median(times["B"])
    return {"name": name, "baseline": baseline_dir, "max_eval_forward_diff": max_diff, "train_a_s": times["A"],
            "train_b_s": times["B"], "median_a_s": ma, "median_b_s": mb, "ratio_b_over_a": mb / ma,
            "pair_ratios": [b / a for a, b in zip(times["A"], times["B"])], "load_avg_1min": load,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(unset: libgomp default)")}


def report_ab(r: dict) -> None:
    print(f"{r['name']}: baseline (A) {r['baseline']} vs this tree (B); eval forward max |diff| "
          f"{r['max_eval_forward_diff']:.2e}; OMP_WAIT_POLICY {r['omp_wait_policy']}; 1-min load "
          + "/".join(f"{x:.2f}" for x in r["load_avg_1min"]))
    print(f"  train step A {r['median_a_s']:.2f} s (runs {', '.join(f'{t:.2f}' for t in r['train_a_s'])}) | "
          f"B {r['median_b_s']:.2f} s (runs {', '.join(f'{t:.2f}' for t in r['train_b_s'])}) | "
          f"B/A {r['ratio_b_over_a']:.3f} (per pair {', '.join(f'{x:.3f}' for x in r['pair_ratios'])})")


def report(r: dict) -> None:
    peak = max(r["peak_gflops_before"], r["peak_gflops_after"])
    threads = r["threads"]
    print(f"matmul peak (fp32 {threads} threads, best of 3): {r['peak_gflops_before']:.1f} GFLOP/s before, "
          f"{r['peak_gflops_after']:.1f} after -> peak {peak:.1f} GFLOP/s; 1-min load before/middle/after "
          + "/".join(f"{x:.2f}" for x in r["load_avg_1min"]))
    print(f"{r['name']}: {r['params'] / 1e6:.2f} M params, B={r['batch_size']}")
    rows = (("train step", r["train_gflop"], r["train_s"], r["train_cpu_s"], r["train_all_s"]),
            ("no-grad forward", r["infer_gflop"], r["infer_s"], r["infer_cpu_s"], r["infer_all_s"]))
    print(f"  {'':<16} {'GFLOP':>8} {'wall s':>8} {'GFLOP/s':>8} {'% peak':>7} {'floor s':>8} {'util':>5}  runs")
    for label, gflop, wall, cpu, runs in rows:
        rate = gflop / wall
        print(f"  {label:<16} {gflop:8.1f} {wall:8.2f} {rate:8.1f} {100 * rate / peak:6.1f}% {gflop / peak:8.2f} "
              f"{cpu / wall / threads:5.2f}  {', '.join(f'{t:.2f}' for t in runs)}")
    print("  (floor s = counted GFLOP at the measured peak; util = process CPU time / wall / threads: "
          "well below 1 means the wall time includes waiting for a shared CPU)")
    for label, key in (("train step", "train_gflop_by_op"), ("no-grad forward", "infer_gflop_by_op")):
        parts = ", ".join(f"{op} {g:.1f}" for op, g in r[key].items())
        print(f"  {label} GFLOP by op: {parts}")
    if r["name"].startswith("unitraj") and r["batch_size"] == 32:
        u_rate = UNITRAJ_TRAIN_GFLOP / UNITRAJ_TRAIN_S
        same = r["train_gflop"] / UNITRAJ_TRAIN_S
        print(f"  anchor, UniTraj's Wayformer (same machine type, B=32, 2 threads): train step {UNITRAJ_TRAIN_S} s "
              f"quiet ({UNITRAJ_TRAIN_LOADED_S} s under load ~5), no-grad forward {UNITRAJ_INFER_S} s; at the "
              f"issue's ~{UNITRAJ_TRAIN_GFLOP:.0f} GFLOP estimate that is ~{u_rate:.1f} GFLOP/s "
              f"({100 * u_rate / peak:.1f}% of this run's peak); at the {r['train_gflop']:.0f} GFLOP counted here "
              f"for the same architecture (UniTraj, attending over padded map points too, presumably no fewer) "
              f"~{same:.1f} GFLOP/s "
              f"({100 * same / peak:.1f}%)")
        print(f"  this run vs the quiet anchor: train step {UNITRAJ_TRAIN_S / r['train_s']:.2f}x, "
              f"no-grad forward {UNITRAJ_INFER_S / r['infer_s']:.2f}x (ratios against a number measured at "
              f"another time: valid only on a quiet machine, see the load above)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", default="unitraj", choices=sorted(CONFIGS))
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=3, help="timed steps after one warm-up (median)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--peak-size", type=int, default=4096, help="side of the square matmul of the peak")
    ap.add_argument("--json", help="also write the measurements to this file")
    ap.add_argument("--baseline", help="a plugins/wayformer package directory to time against (A/B)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.baseline:
        print(f"Wayformer A/B train step: torch {torch.__version__}, {args.threads} threads, variant "
              f"{args.variant}, B={args.batch_size}, {args.steps} alternating pairs after 1 warm-up each")
        r = run_ab(args.variant, args.baseline, args.batch_size, args.steps)
        report_ab(r)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(r, fh, indent=2)
        return 0
    print(f"FLOP benchmark: torch {torch.__version__}, {args.threads} threads, variant {args.variant}, "
          f"B={args.batch_size}, shapes {SHAPES}; median of {args.steps} after 1 warm-up; OMP_WAIT_POLICY "
          f"{os.environ.get('OMP_WAIT_POLICY', '(unset: libgomp default)')}")
    r = run(args.variant, args.batch_size, args.steps, args.peak_size)
    report(r)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(r, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
