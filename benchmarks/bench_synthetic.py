"""Synthetic-domain benchmark: scenarios generated per second on one core, per preset.

For each preset, after ``--warmup`` scenarios (imports, caches), generates ``--n`` scenarios
(indices ``warmup .. warmup + n - 1``, seed ``--seed``) one after another in this process with
``generate_scenario`` and reports wall and CPU time, the per-scenario mean and median, and
scenarios/s. A second pass over the same indices times the two big stages on their own (road
network, traffic simulation); the rest is walkers, the sensor model, the map crop and
validation. BLAS / OpenMP threads are pinned to 1. Target: >= 50 scenarios/s.

Usage: python benchmarks/bench_synthetic.py [--presets urban,highway] [--n 100] [--seed 0]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from apekit.data.synthetic import generate_scenario, get_preset, scenario_rng  # noqa: E402
from apekit.data.synthetic.roads import build_network  # noqa: E402
from apekit.data.synthetic.traffic import simulate_vehicles  # noqa: E402

TARGET_PER_S = 50.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="urban,highway")
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--steps", type=int, default=91)
    args = ap.parse_args()
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"python {platform.python_version()}, numpy {np.__version__}, {os.cpu_count()} cpus, "
          f"load average {load[0]:.2f}; 1 process, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}")
    print(f"n={args.n} scenarios per preset after {args.warmup} warm-up, seed {args.seed}, "
          f"{args.steps} steps at 10 Hz")
    print(f"{'preset':<10} {'n':>4} {'wall s':>7} {'cpu s':>7} {'mean ms':>8} {'median ms':>10} "
          f"{'scen/s':>7} {'target':>7} {'roads ms':>9} {'traffic ms':>11} {'tracks':>7} {'map pts':>8}")
    for name in args.presets.split(","):
        p = get_preset(name)
        for i in range(args.warmup):
            generate_scenario(name, args.seed, i, num_steps=args.steps)
        indices = range(args.warmup, args.warmup + args.n)
        per = []
        tracks = points = 0
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for i in indices:
            t = time.perf_counter()
            sc = generate_scenario(name, args.seed, i, num_steps=args.steps)
            per.append(time.perf_counter() - t)
            tracks += sc.tracks.num_tracks
            points += sc.map_features.points_m.shape[0]
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        # Stage timings over the same indices (same random streams as generate_scenario).
        roads_s = traffic_s = 0.0
        for i in indices:
            rng = scenario_rng(p.name, args.seed, i)
            t = time.perf_counter()
            net = build_network(p.roads, rng)
            if p.left_hand_traffic:
                net = net.mirrored()
            roads_s += time.perf_counter() - t
            t = time.perf_counter()
            simulate_vehicles(net, p.traffic, rng, args.steps, 0.1, -0.1 * 10)
            traffic_s += time.perf_counter() - t
        rate = args.n / wall
        print(f"{name:<10} {args.n:>4} {wall:>7.2f} {cpu:>7.2f} {1e3 * np.mean(per):>8.1f} "
              f"{1e3 * np.median(per):>10.1f} {rate:>7.1f} {'ok' if rate >= TARGET_PER_S else 'below':>7} "
              f"{1e3 * roads_s / args.n:>9.1f} {1e3 * traffic_s / args.n:>11.1f} "
              f"{tracks / args.n:>7.1f} {points / args.n:>8.0f}")


if __name__ == "__main__":
    main()
