"""``apekit eval --checkpoint CKPT --data SOURCE... [--out DIR] [--format table|json|csv|markdown]``.

Scores a trained APE the way ``apekit bench`` does, through the bench's own code
(:func:`apekit.bench.runner.evaluate_tests`, :mod:`apekit.bench.report`): the same table (every
expert, ``APE (<deep>)`` with the checkpoint's router, the support-aware ``APE (<deep>,
learned+<novelty>)`` rows calibrated on the training source's validation split, the composed
``mix`` rows — ``APE (<deep>, mix, cons@set-only)`` is the default APE —, the oracle) and the
same ``results.json`` / ``.csv`` / ``.md`` in ``--out``. Each
source is built with the checkpoint's builder configuration (``config.yaml`` beside it); the
training source itself (the same source string or path as ``train_data_path``) is scored on its
held-out test split (the split ``apekit train`` made, same seed and fractions), every other
source on all its samples.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional


def add_data_args(p: argparse.ArgumentParser, *, several: bool) -> None:
    """``--checkpoint``, ``--data``, ``--config``, ``--set``, ``--no-progress`` (eval and predict)."""
    p.add_argument("--checkpoint", required=True, help="last.ckpt / epoch=NNN.ckpt of apekit train, or a save_ape file")
    p.add_argument("--data", required=True, nargs="+" if several else None,
                   help=f"{'source(s)' if several else 'source'}: any source apekit bench reads (ScenarioNet, "
                        "WOMD, AV2 path, synthetic:<preset>?n=..)")
    p.add_argument("--config", help="run config of the checkpoint (default: config.yaml beside it)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (e.g. eval_batch_size=256, convention=av2)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def add_eval_command(sub) -> None:
    p = sub.add_parser("eval", help="score a trained APE on data: apekit bench's table and files",
                       description="Evaluate a checkpoint of apekit train on one or more sources: the same "
                                   "table and results.json/.csv/.md as apekit bench.")
    add_data_args(p, several=True)
    p.add_argument("--out", help="write results.json, results.csv and results.md here")
    p.add_argument("--format", choices=("table", "json", "csv", "markdown"), default="table",
                   help="what is printed (default table)")
    p.set_defaults(func=run_eval_command)


def eval_routers(ape, run, *, progress: bool, support: Optional[List[str]] = None) -> Dict[str, Any]:
    """The routers the table reports: the checkpoint's router (``learned``: also the
    support-aware variants of ``support`` (default: the config's) without ``bs``, calibrated on
    the training source's splits as in the bench, when ``train_data_path`` is known) and the
    oracle."""
    from apekit.bench.runner import build_routers, split_domain
    from apekit.registry import create_router
    from apekit.routing.novelty import needs_bootstrap

    if ape.router.name != "learned":
        return {ape.router.name: ape.router, "oracle": create_router("oracle")}
    support = [s for s in (run["support"] if support is None else support) if not needs_bootstrap([s])]
    if run["train_data_path"] is None or run["val_data_path"] is not None:
        support = []  # no held-out validation split of the training source to calibrate on
    bench = run.bench().replace(support=support)
    source = split_domain(run["train_data_path"], run.builder(), bench, progress=progress) if support else None
    return build_routers(ape, source, bench, None)


def same_source(a: Any, b: Any) -> bool:
    """Whether two source specs name the same data (equal strings, or paths to the same file)."""
    if isinstance(a, str) and isinstance(b, str):
        if a == b:
            return True
        if a.startswith("synthetic:") or b.startswith("synthetic:"):  # the string is the data
            return False
        return Path(a).resolve() == Path(b).resolve()
    return [str(x) for x in ([a] if isinstance(a, str) else a)] == [str(x) for x in ([b] if isinstance(b, str) else b)]


def evaluate_checkpoint(opened, sources: List[str], *, progress: bool = True):
    """A :class:`~apekit.bench.runner.BenchResult` of ``opened`` (an
    :class:`~apekit.commands.checkpoint.OpenedCheckpoint`) on ``sources``."""
    from apekit.bench.runner import BenchResult, DirectionResult, _versions, domain_name, evaluate_tests, \
        split_domain
    from apekit.errors import ConfigError

    t0 = time.perf_counter()
    run, ape = opened.config, opened.ape
    bench, builder = run.bench(), run.builder()
    train = run["train_data_path"]
    train_name = domain_name(train) if train is not None else "?"
    names = [domain_name(s) for s in sources]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"--data: several sources are named {twice} in the table; evaluate them one at a time")
    domains = [split_domain(s, builder, bench, progress=progress) for s in sources]
    # the training source's held-out test split (it exists only when apekit train split it)
    held_out = {d.name for s, d in zip(sources, domains)
                if train is not None and run["val_data_path"] is None and same_source(s, train)}
    result = DirectionResult(train_name, [], [],
                             test_sets={d.name: d.test if d.name in held_out else d.all for d in domains})
    routers = eval_routers(ape, run, progress=progress)
    experts = list(ape.expert_names)
    evaluate_tests(result, ape, experts[0], experts[1:], routers, bench, batch_size=run.eval_batch_size)
    config_file = None if opened.config_path is None else str(opened.config_path)
    meta = {"checkpoint": str(opened.path), "config_file": config_file,
            "sources": list(sources), "builder": builder.to_dict(),
            "samples": {d.name: {"train": len(d.train), "val": len(d.val), "test": len(d.test), "all": len(d.all)}
                        for d in domains},
            "scored": {d.name: len(result.test_sets[d.name]) for d in domains},
            "seconds": round(time.perf_counter() - t0, 1), "seeds": [run["seed"]], "versions": _versions()}
    config = dict(run.values)
    return BenchResult(rows=result.rows, config=config, meta=meta, diagnostics=result.diagnostics,
                       directions=[result])


def run_eval_command(args: argparse.Namespace) -> int:
    from apekit.bench.report import csv_text, markdown_text, payload, render, write_outputs
    from apekit.commands.checkpoint import open_checkpoint

    opened = open_checkpoint(args.checkpoint, config=args.config, sets=args.set)
    if opened.config_path is None:
        print(f"note: no config.yaml beside {args.checkpoint}: samples built with the experts' geometry and the "
              "default builder settings; every sample of each source is scored", file=sys.stderr)
    result = evaluate_checkpoint(opened, list(args.data), progress=not args.no_progress)
    if args.format == "json":
        print(json.dumps(payload(result), indent=2))
    elif args.format == "csv":
        print(csv_text(result), end="")
    elif args.format == "markdown":
        print(markdown_text(result, "apekit eval"), end="")
    else:
        print(render(result))
    for path in write_outputs(result, args.out, "apekit eval"):
        print(f"wrote {path}", file=sys.stderr if args.format != "table" else sys.stdout)
    return 0


__all__ = ["add_eval_command", "add_data_args", "eval_routers", "evaluate_checkpoint", "run_eval_command"]
