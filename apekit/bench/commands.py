"""The ``apekit bench``, ``ablate`` and ``viz`` commands: arguments and what each runs."""

from __future__ import annotations

import argparse


def _add_run_args(p: argparse.ArgumentParser) -> None:
    """Arguments shared by bench, ablate and viz (what to train and test)."""
    p.add_argument("--experts", help="registered expert names, comma-separated (default mtr,constvel, or the "
                                     "--config file's)")
    p.add_argument("--train", help="training source (ScenarioNet dir, WOMD TFRecords, AV2 dir, synthetic:<preset>)")
    p.add_argument("--test", nargs="*", default=[], help="zero-shot test sources")
    p.add_argument("--config", help="JSON file overriding any BenchConfig field")
    p.add_argument("--out", help="output directory")
    p.add_argument("--quick", action="store_true", help="small data and few epochs (about 2 minutes)")
    p.add_argument("--epochs", type=int, help="training epochs")
    p.add_argument("--seed", type=int, help="global seed")
    p.add_argument("--seeds", help="comma-separated seeds: run once per seed, report mean ± std and paired "
                                   "95%% intervals (e.g. 0,1,2)")
    p.add_argument("--device", choices=("cpu", "gpu", "auto"),
                   help="Lightning accelerator for training (default auto: a GPU where CUDA is available, else the CPU)")
    p.add_argument("--convention", choices=("waymo", "av2"), help="metric convention (default waymo)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def add_ablate_command(sub) -> None:
    p = sub.add_parser("ablate", help="the paper's ablations: Perf Gain vs OOD share of the test set, or vs horizon",
                       description="Train as `apekit bench` does (one direction: --train, OOD = first --test; "
                                   "default synthetic urban → highway), then write the curve as CSV and PNG "
                                   "(horizon: with the routed, deep and rule minADE at each horizon).")
    p.add_argument("kind", choices=("ood-mix", "horizon"))
    _add_run_args(p)
    p.add_argument("--router", help="routers to train: learned, bootstrap or both comma-separated (default both, "
                                    "or the --config file's); the curve is the default APE's (mix+cons@set-only)")
    p.set_defaults(func=run_ablate_command, both_ways=False)


def add_viz_command(sub) -> None:
    p = sub.add_parser("viz", help="draw routed predictions over the map (cases the deep expert wins and cases "
                                   "the rule expert wins), PNG",
                       description="Train as `apekit bench` does (one direction) or load --checkpoint (saved by "
                                   "`apekit bench --out`), then draw test samples of every test domain.")
    _add_run_args(p)
    p.add_argument("--checkpoint", help="an APE checkpoint (ape-<expert>-<train>.pt from apekit bench --out)")
    p.add_argument("--cases", type=int, default=3, help="cases per kind (default 3)")
    p.set_defaults(func=run_viz_command, router="learned", both_ways=False)


def add_bench_command(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="train deep expert(s) with the router concurrently and print the paper's cross-domain table",
        description="Train each deep expert with the learned router concurrently on --train, evaluate in "
                    "distribution (held-out split) and zero-shot on each --test. With no data arguments: the "
                    "embedded synthetic urban and highway domains, both ways.",
    )
    _add_run_args(p)
    p.add_argument("--router", help="routers: learned, bootstrap or both comma-separated (default both, or the "
                                    "--config file's)")
    p.add_argument("--both-ways", action="store_true", help="also train on the first --test and test on --train")
    p.set_defaults(func=run_bench_command)


def _config_from_args(args: argparse.Namespace, *, one_direction: bool = False):
    from apekit.bench.config import BenchConfig

    cfg = BenchConfig.quick() if args.quick else BenchConfig()
    if args.config:
        cfg = cfg.with_file(args.config)
    # the command line overrides the --config file only where it is given
    changes = {}
    if args.experts is not None:
        changes["experts"] = [e for e in args.experts.split(",") if e]
    if getattr(args, "router", None) is not None:
        changes["routers"] = [r for r in args.router.split(",") if r]
    if args.train:
        changes.update(train=args.train, test=args.test, both_ways=args.both_ways)
    elif args.test:
        raise ValueError("--test needs --train")
    for key in ("epochs", "seed", "convention"):
        if getattr(args, key) is not None:
            changes[key] = getattr(args, key)
    if args.seeds:
        try:
            changes["seeds"] = [int(x) for x in args.seeds.split(",") if x.strip()]
        except ValueError as err:
            raise ValueError(f"--seeds takes comma-separated integers, got {args.seeds!r}") from err
    if args.device:
        changes["accelerator"] = args.device
    bad = [r for r in changes.get("routers", cfg.routers) if r not in ("learned", "bootstrap")]
    if bad:
        raise ValueError(f"--router accepts learned and bootstrap, not {bad}")
    if one_direction and not args.train:
        n = cfg.synthetic_scenarios
        changes.update(train=f"synthetic:urban?n={n}&seed={cfg.seed}",
                       test=[f"synthetic:highway?n={n}&seed={cfg.seed}"], both_ways=False)
    return cfg.replace(**changes)


def run_bench_command(args: argparse.Namespace) -> int:
    from apekit.bench.report import render, write_outputs
    from apekit.bench.runner import run_bench

    cfg = _config_from_args(args)
    result = run_bench(cfg, progress=not args.no_progress, out_dir=args.out)
    print(render(result))
    for path in write_outputs(result, args.out):
        print(f"wrote {path}")
    if args.out:
        from pathlib import Path

        from apekit.routing.persistence import save_ape

        for direction in result.directions:
            for deep, ape in direction.apes.items():
                path = save_ape(ape, Path(args.out) / f"ape-{deep}-{direction.source}.pt")
                print(f"wrote {path}")
    return 0


#: What stands in for the default APE's output (:data:`apekit.routing.output_mode.DEFAULT_OUTPUT`)
#: where it was not collected, in order of preference.
STAND_INS = ("learned+cons@set", "learned+cons@set-only", "learned+cons", "learned+bs", "learned")


def default_router(data) -> str:
    """The default APE's output (``mix+cons@set-only``; ``benchmarks/dev_protocol.py`` chose it:
    README, "Development protocol") or the first of :data:`STAND_INS` that ``data`` (a Collected)
    can output (:meth:`~apekit.evaluation.Collected.has_output`)."""
    from apekit.routing.output_mode import DEFAULT_OUTPUT

    return next(r for r in (DEFAULT_OUTPUT,) + STAND_INS if data.has_output(r))


def run_ablate_command(args: argparse.Namespace) -> int:
    import csv
    from pathlib import Path

    from apekit.bench.ablations import across_seeds, horizon_curve, ood_mix_curve, plot_curve
    from apekit.bench.runner import run_bench

    cfg = _config_from_args(args, one_direction=True)
    if not cfg.test:
        raise ValueError("apekit ablate needs an out-of-distribution --test source")
    result = run_bench(cfg, progress=not args.no_progress)
    seed_runs = result.seed_directions or [result.directions]
    seeds = list(cfg.seeds) if cfg.seeds else [cfg.seed]
    direction = seed_runs[0][0]
    out = Path(args.out or "apekit-ablate")
    out.mkdir(parents=True, exist_ok=True)
    for deep in direction.apes:
        tests = [t for (d, t) in direction.collected if d == deep]
        source, target = direction.source, next(t for t in tests if t != direction.source)
        router = default_router(direction.collected[(deep, source)])
        curves = []
        for seed, run in zip(seeds, seed_runs):  # each seed's curve from its own training
            data = run[0].collected
            if args.kind == "ood-mix":
                curves.append(ood_mix_curve(data[(deep, source)], data[(deep, target)], router=router, deep=deep,
                                            seed=seed, max_share=cfg.set_fallback_share))
            else:
                curves.append(horizon_curve(data[(deep, target)], router=router, deep=deep,
                                            max_share=cfg.set_fallback_share))
        if args.kind == "ood-mix":
            x, xlabel = "ood_share", f"share of OOD ({target}) samples in the test set"
        else:
            x, xlabel = "horizon_steps", f"prediction horizon (steps of {direction.collected[(deep, target)].dt_s} s)"
        rows = across_seeds(curves, x)
        if len(curves) > 1:
            print(f"mean ± std over seeds {seeds} (each seed's curve from its own training)")
        stem = out / f"{args.kind}-{deep}-{source}-to-{target}"
        with open(f"{stem}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        plot_curve(rows, x, ["gain_minADE", "gain_minFDE"], f"{stem}.png",
                   title=f"APE ({deep}, {router}) vs {deep}: trained on {source}, OOD {target}", xlabel=xlabel)
        for r in rows:
            print("  ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()))
        print(f"wrote {stem}.csv and {stem}.png")
    return 0


def run_viz_command(args: argparse.Namespace) -> int:
    from pathlib import Path

    from apekit.bench.runner import run_bench, split_domain
    from apekit.bench.viz import draw_cases
    from apekit.routing.persistence import load_ape
    from apekit.data.config import builder_config

    cfg = _config_from_args(args, one_direction=True)
    out = Path(args.out or "apekit-viz")
    out.mkdir(parents=True, exist_ok=True)
    if args.checkpoint:
        ape = load_ape(args.checkpoint)
        builder = builder_config(cfg.builder_preset)
        sets = {}
        for src in [cfg.train] + list(cfg.test):
            dom = split_domain(src, builder, cfg, progress=not args.no_progress)
            sets[dom.name] = dom.test
        pairs = [("model", ape, sets)]
    else:
        direction = run_bench(cfg, progress=not args.no_progress).directions[0]
        pairs = [(deep, ape, direction.test_sets) for deep, ape in direction.apes.items()]
    for deep, ape, sets in pairs:
        for name, ds in sets.items():
            path = out / f"cases-{deep}-{name}.png"
            draw_cases(ape, ds, str(path), per_kind=args.cases, title=f"APE ({deep}) on {name}")
            print(f"wrote {path}")
    return 0
