"""``apekit train --config ape.yaml [--set key=value ...] [--resume] [--devices N] [--out DIR]``.

Trains one APE (its deep experts with the router concurrently, Algorithm 1) on
``train_data_path`` through the bench's own code: the data are built and split by
:func:`apekit.bench.runner.split_domain`, the ensemble made by
:func:`apekit.bench.runner.make_ape` and trained by :func:`apekit.bench.runner.train_ape`, which
calls :func:`apekit.training.fit_ape` (Lightning). In ``--out``: ``last.ckpt`` (atomic, every
epoch and on Ctrl+C / SIGTERM), ``epoch=NNN.ckpt``, ``config.yaml`` (the resolved
configuration, read back by ``apekit eval`` / ``predict``), ``logs/`` (CSV) and, when
``tensorboard`` is importable, ``tensorboard/``. ``--resume`` continues ``last.ckpt``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
from pathlib import Path

from apekit.errors import CheckpointError, ConfigError


def add_train_command(sub) -> None:
    p = sub.add_parser(
        "train", help="train an APE from a YAML config (checkpoints, resume, logs)",
        description="Train deep expert(s) with the router concurrently on train_data_path, as apekit bench does, "
                    "from a YAML config (UniTraj's key names where UniTraj has the setting; docs/cli.md lists "
                    "every key). Writes last.ckpt, config.yaml and logs to --out.")
    p.add_argument("--config", help="YAML run configuration (default: apekit bench's settings)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key (value read as YAML; repeatable; expert_config.mtr.d_model=32 "
                        "sets inside a mapping)")
    p.add_argument("--out", default="apekit-train", help="run directory (default apekit-train)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last.ckpt")
    p.add_argument("--devices", type=int, help="Lightning devices (sets the devices key)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=run_train_command)


def tensorboard_available() -> bool:
    """Whether Lightning's TensorBoard logger can run here (``tensorboard`` or ``tensorboardX``)."""
    return any(importlib.util.find_spec(m) is not None for m in ("tensorboard", "tensorboardX"))


def loggers(out: Path) -> list:
    """A CSV logger under ``out/logs`` always, a TensorBoard one under ``out/tensorboard`` when
    it can run."""
    from pytorch_lightning.loggers import CSVLogger

    made = [CSVLogger(save_dir=str(out), name="logs")]
    if tensorboard_available():
        from pytorch_lightning.loggers import TensorBoardLogger

        made.append(TensorBoardLogger(save_dir=str(out), name="tensorboard"))
    return made


def _launched_rank() -> bool:
    """True in the processes Lightning's DDP launcher starts for the other ranks (they re-run
    this command and must not check or write the run directory)."""
    return os.environ.get("LOCAL_RANK", "0") != "0" or os.environ.get("NODE_RANK", "0") != "0"


def training_domain(run, builder, bench, *, progress: bool):
    """The bench's :class:`~apekit.bench.runner.Domain` to train on: ``train_data_path`` split
    by scenario (train / val / test), or, with ``val_data_path``, all of it to train and all of
    ``val_data_path`` to validate."""
    from apekit.bench.runner import Domain, split_domain

    source = split_domain(run["train_data_path"], builder, bench, progress=progress)
    if run["val_data_path"] is None:
        return source
    val = split_domain(run["val_data_path"], builder, bench, progress=progress)
    return Domain(source.name, source.source, source.all, val.all, val.all, source.all)


def _check_run_dir(run, out: Path, last: Path, *, resume: bool) -> None:
    """``--resume`` needs ``last.ckpt`` and a configuration it matches; a fresh run never
    overwrites one."""
    from apekit.commands.checkpoint import check_resume

    if resume and not last.is_file():
        raise CheckpointError(f"--resume: checkpoint {last} does not exist (nothing to continue; drop --resume "
                              "to start a run)")
    if resume:
        check_resume(run, out, last)
    elif last.exists():
        raise CheckpointError(f"checkpoint {last} exists: pass --resume to continue that run, or choose another --out")


def run_train_command(args: argparse.Namespace) -> int:
    from apekit.bench.runner import make_ape, split_experts, train_ape
    from apekit.commands.config_file import CONFIG_NAME, RunConfig
    from apekit.registry import get_registry
    from apekit.training.checkpoint_callback import LAST

    overrides = {"devices": args.devices} if args.devices is not None else {}
    run = RunConfig.load(args.config, args.set, overrides=overrides)
    if args.print_config:
        print(run.to_yaml(), end="")
        return 0
    if run["train_data_path"] is None:
        raise ConfigError(f"{run.where}: config key 'train_data_path' is not set (put it in --config or "
                          "--set train_data_path=SOURCE)")
    out = Path(args.out)
    last = out / LAST
    child = _launched_rank()
    if not child:
        _check_run_dir(run, out, last, resume=args.resume)
    for name in run["experts"]:  # a typo fails before any data is built
        get_registry().get("expert", name)
    get_registry().get("router", run["router"])
    bench, builder = run.bench(), run.builder()
    deep, rules = split_experts(run["experts"], builder, bench)
    if not deep or len(deep) + len(rules) < 2:
        raise ConfigError(f"{run.where}: config key 'experts' needs a deep expert and at least one more, "
                          f"got {run['experts']}")
    progress = not args.no_progress
    domain = training_domain(run, builder, bench, progress=progress)
    ape = make_ape(deep, rules, builder, bench, bench.seed, router=run["router"])
    if not child:
        out.mkdir(parents=True, exist_ok=True)
        header = [f"resolved by apekit train ({'defaults' if args.config is None else args.config}"
                  f"{', --set ' + ' '.join(args.set) if args.set else ''}); apekit eval / predict read it"]
        (out / CONFIG_NAME).write_text(run.to_yaml(header))
    fit = run.fit_options()
    history = train_ape(ape, domain, bench, seed=bench.seed, progress=progress, out_dir=out, validate=True,
                        desc=f"train {'+'.join(deep)} with {'+'.join(rules)} and the {run['router']} router on "
                             f"{domain.name} ({len(domain.train)} train / {len(domain.val)} val samples)",
                        resume=args.resume, logger=loggers(out), save_epoch_files=True, **fit)
    if not child:
        _summary(history, out, last)
    return 0


def _summary(history, out: Path, last: Path) -> None:
    from apekit.serialization import safe_load

    val = []
    if last.is_file():
        state = safe_load(last).get("apekit", {})
        history, val = state.get("history", history), state.get("val_history", [])
    for h in history:
        print(f"epoch {h['epoch']}: deep loss {h['deep_loss']:.4f}, router loss {h['router_loss']:.4f}")
    if val:
        v = val[-1]
        shown = {k: x for k, x in v.items() if k.startswith("val/min") or k == "val/routing_accuracy"}
        print("validation (last epoch): " + ", ".join(f"{k[4:]} {x:.3f}" for k, x in shown.items()))
    print(f"wrote {last}, {out / 'config.yaml'} and logs under {out}", file=sys.stdout)


__all__ = ["add_train_command", "loggers", "run_train_command", "tensorboard_available", "training_domain"]
