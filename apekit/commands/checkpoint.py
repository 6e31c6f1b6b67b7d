"""A trained ensemble with the run configuration it was trained with, and the compatibility
checks between the two (``apekit eval``, ``apekit predict``, ``apekit train --resume``).

The configuration of a checkpoint is the ``config.yaml`` ``apekit train`` wrote beside it (or
the file given with ``--config``). A checkpoint without one (``apekit bench --out``'s
``ape-*.pt`` and ``train-*/last.ckpt``, a ``save_ape`` file) is read with the default
configuration, its builder geometry taken from the experts' own (every builder preset differs
only in geometry, so the samples match those the experts were trained on) and its experts and
router from the checkpoint.

A mismatch raises :class:`~apekit.errors.CheckpointError` naming what differs: the experts,
the router, a geometry key (``past_len``, ``future_len``, ...) or, from
:func:`apekit.routing.persistence.load_ape`, the format version.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from apekit.commands.config_file import CONFIG_NAME, GEOMETRY_KEYS, RunConfig
from apekit.errors import CheckpointError


@dataclass
class OpenedCheckpoint:
    """What :func:`open_checkpoint` returns: the ensemble (eval mode, CPU), its run config,
    the config's path (None: derived from the checkpoint) and the checkpoint's path."""

    ape: Any
    config: RunConfig
    config_path: Optional[Path]
    path: Path


def spec_names(spec: Dict[str, Any]) -> List[str]:
    return [e["name"] for e in spec["experts"]]


def spec_geometry(spec: Dict[str, Any]) -> Dict[str, Dict[str, Any]]:
    """Expert name → the geometry it was built for (experts that store one)."""
    return {e["name"]: e["config"]["geometry"] for e in spec["experts"]
            if isinstance(e.get("config"), dict) and isinstance(e["config"].get("geometry"), dict)}


def check_compatible(spec: Dict[str, Any], run: RunConfig, *, checkpoint: Any) -> None:
    """Raise :class:`CheckpointError` unless the checkpoint's ensemble (``spec``: registry names
    and configurations) has the experts and router ``run`` names and was built for the batch
    geometry ``run``'s builder produces; the message lists every difference."""
    problems = []
    names, wanted = spec_names(spec), list(run["experts"])
    if sorted(names) != sorted(wanted):
        problems.append(f"experts: the checkpoint has {names}, the config names {wanted}")
    router = spec["router"]["name"]
    if router != run["router"]:
        problems.append(f"router: the checkpoint has {router!r}, the config names {run['router']!r}")
    builder = run.builder()
    geometries = spec_geometry(spec)
    for field, key in [*GEOMETRY_KEYS.items(), ("dt_s", "dt_s")]:
        want = getattr(builder, field)
        for have in dict.fromkeys(g.get(field) for g in geometries.values() if g.get(field) is not None):
            if abs(float(have) - float(want)) > 1e-9:
                experts = [n for n, g in geometries.items() if g.get(field) == have]
                problems.append(f"{key}: the checkpoint's experts ({', '.join(experts)}) were built for {have}, "
                                f"the config gives {want}")
    if problems:
        raise CheckpointError(f"checkpoint {checkpoint} does not match the configuration {run.where}: "
                              + "; ".join(dict.fromkeys(problems)))


def config_for(checkpoint: Path, spec: Dict[str, Any], config: Optional[Any], sets: Sequence[str]):
    """``(RunConfig, path or None)``: ``config`` if given, else ``config.yaml`` beside the
    checkpoint, else the defaults with the checkpoint's experts, router and geometry."""
    path = Path(config) if config is not None else checkpoint.parent / CONFIG_NAME
    if config is not None or path.is_file():
        return RunConfig.load(path, sets), path
    geometry = next(iter(spec_geometry(spec).values()), None)
    overrides: Dict[str, Any] = {"experts": spec_names(spec), "router": spec["router"]["name"]}
    if geometry is not None:
        overrides.update({key: geometry[field] for field, key in GEOMETRY_KEYS.items() if field in geometry})
    run = RunConfig.load(None, sets, overrides=overrides)
    run.where = f"<derived from {checkpoint}>"
    return run, None


def open_checkpoint(checkpoint: Any, *, config: Optional[Any] = None, sets: Sequence[str] = ()) -> OpenedCheckpoint:
    """Load an ensemble (:func:`~apekit.routing.persistence.load_ape`: ``fit_ape``'s
    ``last.ckpt`` / ``epoch=NNN.ckpt`` or a ``save_ape`` file) and its run config, checked to
    match."""
    from apekit.routing.persistence import ape_spec, load_ape

    path = Path(checkpoint)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    ape = load_ape(path)
    spec = ape_spec(ape)
    run, config_path = config_for(path, spec, config, sets)
    check_compatible(spec, run, checkpoint=path)
    return OpenedCheckpoint(ape, run, config_path, path)


def training_spec(path: Path) -> Dict[str, Any]:
    """The ensemble spec of a ``fit_ape`` checkpoint (``last.ckpt``); another format raises
    :class:`CheckpointError` naming the format found and the one expected."""
    from apekit.routing.persistence import TRAINING_FORMAT
    from apekit.serialization import safe_load

    payload = safe_load(path)
    state = payload.get("apekit") if isinstance(payload, dict) else None
    found = state.get("format") if isinstance(state, dict) else (payload.get("format") if isinstance(payload, dict)
                                                                 else None)
    if found != TRAINING_FORMAT or "spec" not in state:
        raise CheckpointError(f"{path} is not an apekit training checkpoint: format {found!r}, "
                              f"expected {TRAINING_FORMAT!r}")
    return state["spec"]


def check_resume(run: RunConfig, out_dir: Path, last: Path) -> None:
    """``apekit train --resume``: the run's model keys equal those of ``out_dir/config.yaml``
    (when present) and the checkpoint's experts, router and geometry match the run."""
    stored_path = out_dir / CONFIG_NAME
    if stored_path.is_file():
        stored = RunConfig.load(stored_path)
        diff = run.model_differences(stored)
        if diff:
            raise CheckpointError(f"cannot --resume {last}: the configuration differs from {stored_path} in what "
                                  f"the checkpoint was built with: {'; '.join(diff)}")
    check_compatible(training_spec(last), run, checkpoint=last)


__all__ = ["OpenedCheckpoint", "check_compatible", "check_resume", "config_for", "open_checkpoint",
           "training_spec"]
