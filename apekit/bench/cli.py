"""``apekit bench`` command-line arguments."""

from __future__ import annotations

import argparse


def add_bench_command(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="train deep expert(s) with the router concurrently and print the paper's cross-domain table",
        description="Train each deep expert with the learned router concurrently on --train, evaluate in "
                    "distribution (held-out split) and zero-shot on each --test. With no data arguments: the "
                    "embedded synthetic urban and highway domains, both ways.",
    )
    p.add_argument("--experts", default="mtr,constvel", help="registered expert names (default mtr,constvel)")
    p.add_argument("--router", default="learned", help="routers: learned, bootstrap or both comma-separated")
    p.add_argument("--train", help="training source (ScenarioNet dir, WOMD TFRecords, AV2 dir, synthetic:<preset>)")
    p.add_argument("--test", nargs="*", default=[], help="zero-shot test sources")
    p.add_argument("--both-ways", action="store_true", help="also train on the first --test and test on --train")
    p.add_argument("--config", help="JSON file overriding any BenchConfig field")
    p.add_argument("--out", help="directory for results.json / .csv / .md")
    p.add_argument("--quick", action="store_true", help="small data and few epochs (about 2 minutes)")
    p.add_argument("--epochs", type=int, help="training epochs")
    p.add_argument("--seed", type=int, help="global seed")
    p.add_argument("--convention", choices=("waymo", "av2"), help="metric convention (default waymo)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(func=run_bench_command)


def run_bench_command(args: argparse.Namespace) -> int:
    from apekit.bench.config import BenchConfig
    from apekit.bench.report import render, write_outputs
    from apekit.bench.runner import run_bench

    cfg = BenchConfig.quick() if args.quick else BenchConfig()
    if args.config:
        cfg = cfg.with_file(args.config)
    changes = {"experts": [e for e in args.experts.split(",") if e],
               "routers": [r for r in args.router.split(",") if r]}
    if args.train:
        changes.update(train=args.train, test=args.test, both_ways=args.both_ways)
    elif args.test:
        raise ValueError("--test needs --train")
    for key in ("epochs", "seed", "convention"):
        if getattr(args, key) is not None:
            changes[key] = getattr(args, key)
    bad = [r for r in changes["routers"] if r not in ("learned", "bootstrap")]
    if bad:
        raise ValueError(f"--router accepts learned and bootstrap, not {bad}")
    cfg = cfg.replace(**changes)
    result = run_bench(cfg, progress=not args.no_progress)
    print(render(result))
    for path in write_outputs(result, args.out):
        print(f"wrote {path}")
    return 0
