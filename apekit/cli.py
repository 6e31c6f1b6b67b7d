"""The ``apekit`` command line.

    apekit list                          experts and routers, with the plugin providing each
    apekit data inspect PATH [--json] [--deep]
                                         what a source holds, scenario by scenario; --deep
                                         also builds every sample into batches as training
                                         would and checks every float is finite
    apekit data build PATH [...]         build (or refresh) the sample cache of a source
    apekit bench [--experts ..] [...]    the paper's cross-domain table (see apekit bench --help)
    apekit ablate ood-mix|horizon        Perf Gain vs OOD share / vs horizon: CSV + PNG
    apekit viz                           routed predictions over the map, PNG
    apekit train --config ape.yaml [--set key=value ..] [--resume] [--devices N] [--out DIR]
                                         train an APE from a YAML config (docs/cli.md)
    apekit eval --checkpoint CKPT --data SOURCE.. [--out DIR] [--format ..]
                                         apekit bench's table and files for a checkpoint
    apekit predict --checkpoint CKPT --data SOURCE --out preds.parquet
                                         routed predictions, one Parquet row per sample

Errors in the input print one line naming the file and exit with status 2; ``--debug`` shows
the traceback. The ``data`` commands print no numpy ``RuntimeWarning`` (overflow, invalid value):
what they flag shows up as the typed error, or as a non-finite value ``--deep`` refuses.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import warnings
from typing import Iterator, List, Optional

from apekit.errors import ApekitError, DataError


def _cmd_list(args: argparse.Namespace) -> int:
    from apekit.registry import plugin_errors, registry_entries

    entries = registry_entries()
    if args.json:
        print(json.dumps([{"kind": e.kind, "name": e.name, "plugin": e.plugin,
                           "distribution": e.distribution, "description": e.description} for e in entries], indent=2))
    else:
        for kind in ("expert", "router"):
            rows = [e for e in entries if e.kind == kind]
            print(f"{kind}s:")
            if not rows:
                print("  (none)")
            for e in rows:
                print(f"  {e.name:<12} {e.distribution:<28} {e.description}")
    for msg in plugin_errors():
        print(f"warning: {msg}", file=sys.stderr)
    return 0


def _builder_config(args: argparse.Namespace):
    from apekit.data.config import builder_config

    overrides = {}
    if getattr(args, "past_len", None):
        overrides["past_len"] = args.past_len
    if getattr(args, "future_len", None):
        overrides["future_len"] = args.future_len
    if getattr(args, "stride", None):
        overrides["window_stride"] = args.stride
    return builder_config(args.preset, **overrides)


def _inspect_rows(path: str, cfg, on_error: str):
    import numpy as np

    from apekit.data.scene_record import build_scene
    from apekit.data.schema import ObjectType
    from apekit.data.sources import SkipReport, iter_scenarios

    report = SkipReport()
    rows = []
    for sc in iter_scenarios(path, on_error=on_error, report=report):
        codes, counts = np.unique(sc.tracks.object_type, return_counts=True)
        types = {ObjectType(int(c)).name: int(n) for c, n in zip(codes, counts)}
        rec = build_scene(sc, cfg)
        rows.append({
            "scenario_id": sc.scenario_id,
            "dataset": sc.dataset_name,
            "source": sc.source,
            "steps": sc.num_steps,
            "dt_s": round(sc.dt_s, 6),
            "current_index": sc.current_index,
            "tracks": sc.tracks.num_tracks,
            "tracks_by_type": types,
            "map_features": sc.map_features.num_features,
            "map_features_by_type": sc.map_features.counts_by_type(),
            "tracks_to_predict": [sc.tracks.track_id[i] for i in sc.tracks_to_predict.tolist()],
            "samples": rec.num_samples,
        })
    return rows, report


def _first_non_finite(value, start: int):
    """``(sample position, count)`` of the first sample whose ``key`` holds NaN/inf, or None."""
    import torch

    bad = ~torch.isfinite(value)
    if not bad.any():
        return None
    per_sample = bad.reshape(bad.shape[0], -1).sum(dim=1)
    i = int(torch.nonzero(per_sample)[0, 0])
    return start + i, int(bad.sum())


def _deep_check(path: str, cfg, on_error: str, batch_size: int = 128) -> dict:
    """Build the samples of ``path`` as the loader does (``load_or_build`` in a temporary cache,
    in-process), assemble every sample into batches, and check each batch against the batch
    spec with every float finite. Raises a :class:`DataError` naming the scenario's file."""
    import tempfile

    import torch

    from apekit.data.batch import validate_batch
    from apekit.data.cache_build import load_or_build
    from apekit.data.dataset import SampleDataset
    from apekit.data.sources import SkipReport
    from apekit.errors import InvalidValueError

    report = SkipReport()
    with tempfile.TemporaryDirectory(prefix="apekit-inspect-") as tmp:
        store = load_or_build(path, cfg, cache_dir=tmp, rebuild=True, workers=1, on_error=on_error,
                              report=report, progress=False)
        ds = SampleDataset(store)
        batches = 0
        for start in range(0, len(ds), batch_size):
            ids = list(range(start, min(len(ds), start + batch_size)))
            batch = ds.batch(ids)
            d = batch["input_dict"]
            for key, value in d.items():
                if isinstance(value, torch.Tensor) and value.is_floating_point():
                    found = _first_non_finite(value, start)
                    if found is not None:
                        pos, count = found
                        scene = int(store.arrays["sample_scene"][int(ds.indices[pos])])
                        raise InvalidValueError(
                            f"the assembled batch has {count} non-finite value(s) in {key} "
                            f"(first in sample {pos})",
                            file=store.sources[scene] or path, record=store.scenario_ids[scene], field=key,
                        )
            try:
                validate_batch(batch, ds.config)
            except DataError as err:
                raise err.located(file=path) from None
            batches += 1
    return {"samples": len(ds), "batches": batches, "skipped": report.skipped}


def _cmd_data_inspect(args: argparse.Namespace) -> int:
    cfg = _builder_config(args)
    on_error = "skip" if args.skip_errors else "raise"
    rows, report = _inspect_rows(args.path, cfg, on_error)
    deep = _deep_check(args.path, cfg, on_error) if args.deep else None
    if args.json:
        out = {"path": args.path, "builder": cfg.to_dict(), "scenarios": rows, "skipped": report.skipped}
        if deep is not None:
            out["deep"] = {"samples": deep["samples"], "batches": deep["batches"], "finite": True}
        print(json.dumps(out, indent=2))
        return 0
    for r in rows:
        print(f"{r['scenario_id']}  dataset={r['dataset']}  steps={r['steps']}  dt={r['dt_s']:g}s  "
              f"current={r['current_index']}  samples={r['samples']}")
        print("  tracks: " + ", ".join(f"{k}={v}" for k, v in r["tracks_by_type"].items()) + f" (total {r['tracks']})")
        print("  map:    " + ", ".join(f"{k}={v}" for k, v in r["map_features_by_type"].items()) + f" (total {r['map_features']})")
        ttp = r["tracks_to_predict"]
        print(f"  tracks to predict: {', '.join(ttp) if ttp else '(none: eligible agents are used)'}")
    print(f"{len(rows)} scenario(s), {sum(r['samples'] for r in rows)} sample(s) with builder preset {args.preset}")
    if deep is not None:
        print(f"deep check: {deep['samples']} sample(s) assembled into {deep['batches']} batch(es) as "
              "training would; batch spec and finite floats ok")
    if len(report):
        print(report.summary())
    return 0


def _cmd_data_build(args: argparse.Namespace) -> int:
    from apekit.data.cache_build import cache_location, load_or_build
    from apekit.data.sources import SkipReport

    cfg = _builder_config(args)
    report = SkipReport()
    on_error = "skip" if args.skip_errors else "raise"
    store = load_or_build(args.paths, cfg, cache_dir=args.cache_dir, rebuild=args.rebuild,
                          workers=args.workers, on_error=on_error, report=report)
    print(f"{len(store)} samples from {store.num_scenes} scenes; {store.nbytes() / max(len(store), 1) / 1e3:.1f} kB per sample")
    print(f"cache: {cache_location(args.paths, cfg, cache_dir=args.cache_dir, on_error=on_error)}")
    if len(report):
        print(report.summary())
    return 0


def _add_builder_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="unitraj-mtr",
                   help="builder preset: unitraj-mtr, unitraj-wayformer, paper, small (default unitraj-mtr)")
    p.add_argument("--past-len", type=int, help="history steps T, current included")
    p.add_argument("--future-len", type=int, help="future steps F")
    p.add_argument("--stride", type=int, help="sliding-window stride in steps")
    p.add_argument("--skip-errors", action="store_true", help="skip bad files and report them instead of stopping")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="apekit", description="Adaptive Prediction Ensemble toolkit")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("list", help="list registered experts and routers")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_list)

    data = sub.add_parser("data", help="scenario data tools")
    dsub = data.add_subparsers(dest="data_command", required=True)
    p = dsub.add_parser("inspect", help="per scenario: id, dataset, steps, dt, tracks and map features "
                                         "by type, tracks to predict, samples the builder makes")
    p.add_argument("path", help="ScenarioNet dir/pickle, WOMD TFRecord (or dir), AV2 scenario dir, or synthetic:<preset>?n=..")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--deep", action="store_true",
                   help="also build the samples and assemble them into batches as training would, and "
                        "check the batch spec and that every float is finite (ok then means the loader "
                        "will not fail on this input)")
    _add_builder_args(p)
    p.set_defaults(func=_cmd_data_inspect)

    p = dsub.add_parser("build", help="build the sample cache of one or more sources")
    p.add_argument("paths", nargs="+")
    p.add_argument("--cache-dir", help="cache root (default $APEKIT_CACHE or ~/.cache/apekit)")
    p.add_argument("--rebuild", action="store_true", help="rebuild even if a cache exists")
    p.add_argument("--workers", type=int, help="worker processes (default: all cores)")
    _add_builder_args(p)
    p.set_defaults(func=_cmd_data_build)

    for register in _extra_commands:
        register(sub)
    return parser


def _bench(sub) -> None:
    from apekit.bench.commands import add_ablate_command, add_bench_command, add_viz_command

    add_bench_command(sub)
    add_ablate_command(sub)
    add_viz_command(sub)


def _train_eval_predict(sub) -> None:
    from apekit.commands import add_commands

    add_commands(sub)


#: Functions ``register(subparsers)`` adding more commands.
_extra_commands: List = [_bench, _train_eval_predict]


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _input_paths(args: argparse.Namespace) -> List[str]:
    if getattr(args, "path", None):
        return [args.path]
    return [str(p) for p in getattr(args, "paths", None) or []]


@contextlib.contextmanager
def _quiet_numerics(args: argparse.Namespace) -> Iterator[None]:
    """``data`` commands: no numpy RuntimeWarning on the terminal (``--debug`` shows them)."""
    with warnings.catch_warnings():
        if not args.debug and getattr(args, "command", None) == "data":
            warnings.simplefilter("ignore", RuntimeWarning)
        yield


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    paths = _input_paths(args)
    try:
        with _quiet_numerics(args):
            return int(args.func(args) or 0)
    except ApekitError as err:
        if args.debug:
            raise
        line = _one_line(err)
        if isinstance(err, DataError) and err.file is None and len(paths) == 1:
            line = _one_line(err.located(file=paths[0]))
        elif len(paths) == 1 and paths[0] not in line:
            line = f"{paths[0]}: {line}"  # e.g. a missing file an index inside the input names
        print(f"apekit: error: {line}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as err:
        if args.debug:
            raise
        where = f"{paths[0]}: " if len(paths) == 1 else ""
        print(f"apekit: error: {where}{type(err).__name__}: {_one_line(err)}", file=sys.stderr)
        return 2
    except Exception as err:  # noqa: BLE001 - the data commands' one-line boundary
        if args.debug or getattr(args, "command", None) != "data":
            raise
        where = f"{paths[0]}: " if len(paths) == 1 else ""
        print(f"apekit: error: {where}cannot read ({type(err).__name__}: {_one_line(err)}; "
              "--debug shows the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
