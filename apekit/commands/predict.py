"""``apekit predict --checkpoint CKPT --data SOURCE --out preds.parquet``: the routed
predictions of a trained APE, one Parquet row per predicted sample.

Schema (K modes, F future steps, E experts; metres in the sample's centre-agent frame: the agent
at the origin facing +x at the current step; world = R(origin_heading) · mode + origin):

- ``sample`` int64: position of the sample in the predicted data set;
- ``scenario_id``, ``track_id`` (the predicted centre agent), ``dataset``: string;
- ``expert`` string: the expert the router chose (for a composed ``mix`` output, the one its
  modes lean on: the router's highest score, or the rule expert where the output falls back);
  ``expert_index`` int32: its index in the ``apekit.experts`` metadata list;
- ``score_<expert>`` float32, one column per expert: the router's score of each candidate;
- ``modes``: fixed-size list (K) of fixed-size list (F) of fixed-size list (2) of float32, the
  routed (or composed) prediction ``[K, F, 2]``; ``probabilities``: fixed-size list (K) of float32;
- ``origin_x``, ``origin_y``, ``origin_heading`` float64: the centre agent's world pose at the
  current step (m, m, rad);
- with ``--all-candidates``: ``candidate_modes`` ``[E, K, F, 2]`` and
  ``candidate_probabilities`` ``[E, K]`` (nested fixed-size lists), every expert's prediction.

Schema metadata: ``apekit.experts`` (JSON list, candidate order), ``apekit.router``,
``apekit.checkpoint``, ``apekit.frame`` (``centre-agent``), ``apekit.dt_s``,
``apekit.future_len``, ``apekit.num_modes``, ``apekit.source``, ``apekit.split``.
:func:`read_predictions` reads a file back into numpy arrays. ``docs/cli.md`` has the same
schema as a table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

#: Columns every predictions file has (``score_<expert>`` per expert in addition).
BASE_COLUMNS = ("sample", "scenario_id", "track_id", "dataset", "expert", "expert_index", "modes",
                "probabilities", "origin_x", "origin_y", "origin_heading")


def add_predict_command(sub) -> None:
    from apekit.commands.eval import add_data_args

    p = sub.add_parser("predict", help="routed predictions of a trained APE to a Parquet file",
                       description="Run a checkpoint of apekit train over a source and write one row per "
                                   "predicted sample (schema: docs/cli.md).")
    add_data_args(p, several=False)
    p.add_argument("--out", required=True, help="the Parquet file to write (e.g. preds.parquet)")
    p.add_argument("--split", choices=("all", "test"), default="all",
                   help="all samples (default) or the held-out test split apekit train's seed and fractions make")
    p.add_argument("--router", help="what to output (default: the default APE, mix+cons@set-only, where the "
                                    "checkpoint's router is learned and its training source can calibrate the "
                                    "support; else the checkpoint's router): the checkpoint's router by name "
                                    "(learned), a support-aware learned+<novelty> (calibrated as apekit eval does), "
                                    "learned+<novelty>@set (the set-level fallback over the whole --data set), "
                                    "learned+<novelty>@set-only (the same, over the checkpoint's router's own "
                                    "choices), or a composed output: mix (every expert's modes under the router's "
                                    "scores) or mix+<entry> (the rule expert where the entry falls back)")
    p.add_argument("--all-candidates", action="store_true", help="also write every expert's modes and probabilities")
    p.set_defaults(func=run_predict_command)


def _nested(values: np.ndarray):
    """A numpy array ``[N, d1, ..., dk]`` as N rows of nested fixed-size lists."""
    import pyarrow as pa

    arr = pa.array(np.ascontiguousarray(values).reshape(-1))
    for size in reversed(values.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, int(size))
    return arr


def predict_rows(ape, router, dataset, *, batch_size: int, all_candidates: bool,
                 set_share: Optional[float] = None, output: Optional[str] = None) -> Dict[str, Any]:
    """Per-sample arrays of ``ape`` routed by ``router`` over ``dataset`` (CPU, in order).

    ``set_share`` (with a support-aware ``router``): the set-level fallback over the whole
    ``dataset`` — every sample to the rule expert (the last candidate) when more than this
    share of them is outside the support (:func:`apekit.routing.set_fallback.set_fallback`).
    ``output``: a composed output name (``mix``, ``mix+cons@set-only``:
    :mod:`apekit.routing.output_mode`) — the modes are composed under ``router``'s scores (give
    the learned router, or its support-aware form with ``per_sample=False`` for an entry) over
    the whole ``dataset`` with :func:`~apekit.routing.output_mode.compose_output`, as ``apekit
    bench`` scores its ``APE (<deep>, mix[, <entry>])`` rows (``set_share``: the entry's share).
    """
    import torch

    from apekit.routing.output_mode import is_composed, parse_output

    spec = None if output is None else parse_output(output)
    if spec is not None and not is_composed(output):
        raise ValueError(f"output {output!r} is not a composed output (mix, mix+<entry>)")
    needs_flags = set_share is not None or (spec is not None and spec.support is not None)

    from apekit.data.layout import WORLD
    from apekit.devices import module_device, move_batch
    from apekit.metrics.inputs import to_numpy

    ape.eval()
    router.eval()
    device = module_device(ape)
    parts: Dict[str, List[Any]] = {k: [] for k in ("scenario_id", "track_id", "dataset", "choice", "scores", "modes",
                                                   "probabilities", "origin", "cand_modes", "cand_probs",
                                                   "outside", "rule_modes", "rule_probs")}
    names = None
    with torch.no_grad():
        for batch in dataset.loader(batch_size=batch_size):
            batch = move_batch(batch, device)
            d = batch["input_dict"]
            features, _, cands = ape.propose(batch)
            dec = router.select(features, batch, cands)
            names = cands.names
            parts["scenario_id"] += [str(x) for x in d["scenario_id"]]
            parts["track_id"] += [str(x) for x in d["center_objects_id"]]
            parts["dataset"] += [str(x) for x in d["dataset_name"]]
            parts["choice"].append(to_numpy(dec.choice).astype(np.int32))
            parts["scores"].append(to_numpy(dec.scores.float()).astype(np.float32))
            parts["modes"].append(to_numpy(dec.prediction.trajectories[..., :2].float()).astype(np.float32))
            parts["probabilities"].append(to_numpy(dec.prediction.probabilities.float()).astype(np.float32))
            world = to_numpy(d["center_objects_world"]).astype(np.float64)
            parts["origin"].append(world[:, [WORLD.x, WORLD.y, WORLD.heading]])
            if all_candidates or spec is not None:
                parts["cand_modes"].append(to_numpy(cands.trajectories[..., :2].float()).astype(np.float32))
                parts["cand_probs"].append(to_numpy(cands.probabilities.float()).astype(np.float32))
            if needs_flags:
                if dec.outside_support is None:
                    raise ValueError(f"the support fallback needs a support-aware router, got {router.name!r}")
                parts["outside"].append(to_numpy(dec.outside_support).astype(bool))
            if set_share is not None and spec is None:  # the argmax set-level fallback swaps these in
                parts["rule_modes"].append(to_numpy(cands.trajectories[:, -1, ..., :2].float()).astype(np.float32))
                parts["rule_probs"].append(to_numpy(cands.probabilities[:, -1].float()).astype(np.float32))
    if names is None:
        raise ValueError("the data set holds no sample to predict")
    out = {k: (np.concatenate(v) if v and isinstance(v[0], np.ndarray) else v) for k, v in parts.items()}
    out["names"] = tuple(names)
    rule_modes, rule_probs, outside = out.pop("rule_modes"), out.pop("rule_probs"), out.pop("outside")
    if spec is not None:
        _compose_rows(out, spec, outside if needs_flags else None, set_share, keep_candidates=all_candidates)
    elif set_share is not None:
        from apekit.routing.set_fallback import set_falls_back

        if set_falls_back(outside, max_share=set_share):  # the whole set goes to the rule expert
            out["choice"] = np.full_like(out["choice"], len(names) - 1)
            out["modes"], out["probabilities"] = rule_modes, rule_probs
        out["outside_share"] = float(outside.mean())
    return out


def _compose_rows(out: Dict[str, Any], spec, outside: Optional[np.ndarray], set_share: Optional[float], *,
                  keep_candidates: bool) -> None:
    """Replace ``out``'s routed modes by the composed output ``spec`` over the whole set."""
    import torch

    from apekit.routing.base import Candidates
    from apekit.routing.output_mode import compose_output, composed_choice, fallback_for
    from apekit.routing.set_fallback import DEFAULT_MAX_SHARE

    share = DEFAULT_MAX_SHARE if set_share is None else set_share
    mask = fallback_for(spec.support, outside, max_share=share)
    cands = Candidates(torch.from_numpy(out["cand_modes"]), torch.from_numpy(out["cand_probs"]), out["names"])
    pred = compose_output(cands, torch.from_numpy(out["scores"]), fallback=None if mask is None else torch.from_numpy(mask))
    out["modes"], out["probabilities"] = pred.trajectories.numpy(), pred.probabilities.numpy()
    out["choice"] = composed_choice(out["scores"], mask).astype(np.int32)
    if outside is not None:
        out["outside_share"] = float(outside.mean())
    if not keep_candidates:
        out["cand_modes"], out["cand_probs"] = [], []


def predictions_table(rows: Dict[str, Any], *, metadata: Dict[str, str]):
    """The :mod:`pyarrow` table of :func:`predict_rows`' arrays (schema: module docstring)."""
    import pyarrow as pa

    names = rows["names"]
    n = len(rows["scenario_id"])
    cols: Dict[str, Any] = {
        "sample": pa.array(np.arange(n, dtype=np.int64)),
        "scenario_id": pa.array(rows["scenario_id"], pa.string()),
        "track_id": pa.array(rows["track_id"], pa.string()),
        "dataset": pa.array(rows["dataset"], pa.string()),
        "expert": pa.array([names[i] for i in rows["choice"]], pa.string()),
        "expert_index": pa.array(rows["choice"], pa.int32()),
    }
    for e, name in enumerate(names):
        cols[f"score_{name}"] = pa.array(rows["scores"][:, e], pa.float32())
    cols["modes"] = _nested(rows["modes"])
    cols["probabilities"] = _nested(rows["probabilities"])
    for i, key in enumerate(("origin_x", "origin_y", "origin_heading")):
        cols[key] = pa.array(rows["origin"][:, i], pa.float64())
    if isinstance(rows["cand_modes"], np.ndarray):
        cols["candidate_modes"] = _nested(rows["cand_modes"])
        cols["candidate_probabilities"] = _nested(rows["cand_probs"])
    table = pa.table(cols)
    meta = {"apekit.experts": json.dumps(list(names)), **metadata}
    return table.replace_schema_metadata({k.encode(): str(v).encode() for k, v in meta.items()})


def write_predictions(table, path: Any) -> Path:
    """Write ``table`` to ``path`` atomically (a temporary file beside it, then renamed)."""
    import os

    import pyarrow.parquet as pq

    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, target)
    return target


def read_predictions(path: Any) -> Dict[str, Any]:
    """A predictions file as numpy: every scalar column, ``modes`` ``[N, K, F, 2]``,
    ``probabilities`` ``[N, K]``, ``scores`` ``[N, E]`` (columns ``score_<expert>`` in
    ``experts`` order), the candidates when present, and ``experts`` / ``metadata``."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    experts = json.loads(meta["apekit.experts"])
    n = table.num_rows
    K, F = int(meta["apekit.num_modes"]), int(meta["apekit.future_len"])
    E = len(experts)

    def flat(name: str, shape) -> np.ndarray:
        col = table.column(name).combine_chunks()
        while hasattr(col, "flatten") and str(col.type).startswith("fixed_size_list"):
            col = col.flatten()
        return np.asarray(col.to_numpy(zero_copy_only=False)).reshape(shape)

    out: Dict[str, Any] = {k: table.column(k).to_numpy(zero_copy_only=False)
                           for k in BASE_COLUMNS if k not in ("modes", "probabilities")}
    out["modes"] = flat("modes", (n, K, F, 2))
    out["probabilities"] = flat("probabilities", (n, K))
    out["scores"] = np.stack([table.column(f"score_{e}").to_numpy() for e in experts], axis=1) if n else \
        np.zeros((0, E), np.float32)
    if "candidate_modes" in table.column_names:
        out["candidate_modes"] = flat("candidate_modes", (n, E, K, F, 2))
        out["candidate_probabilities"] = flat("candidate_probabilities", (n, E, K))
    out["experts"] = experts
    out["metadata"] = meta
    return out


def run_predict_command(args: argparse.Namespace) -> int:
    from apekit.bench.runner import split_domain
    from apekit.commands.checkpoint import open_checkpoint
    from apekit.commands.eval import eval_routers
    from apekit.errors import ConfigError

    opened = open_checkpoint(args.checkpoint, config=args.config, sets=args.set)
    run, ape = opened.config, opened.ape
    progress = not args.no_progress
    domain = split_domain(args.data, run.builder(), run.bench(), progress=progress)
    dataset = domain.test if args.split == "test" else domain.all
    router, set_share, output, asked = ape.router, None, None, args.router
    if asked is None and ape.router.name == "learned":
        from apekit.routing.output_mode import DEFAULT_OUTPUT

        asked = DEFAULT_OUTPUT
    if asked and asked != ape.router.name:
        from apekit.routing.output_mode import MIX, parse_output

        spec = parse_output(asked)
        entry = spec.support
        output = asked if spec.compose == MIX else None
        if entry is not None:
            name = entry.support_row
            routers = eval_routers(ape, run, progress=progress, support=[entry.spec])
        else:
            name = "learned" if output else asked
            routers = eval_routers(ape, run, progress=progress, support=[])
        if name not in routers:
            if args.router is None:  # the default APE, where this checkpoint cannot calibrate its support
                name, output, asked = ape.router.name, None, ape.router.name
                print("the default APE (mix+cons@set-only) needs the training source's validation split to "
                      "calibrate its support; routing with the checkpoint's router", file=sys.stderr)
            else:
                raise ConfigError(f"--router {args.router!r}: not available for this checkpoint; available: "
                                  f"{[r for r in routers if r != 'oracle'] + ['oracle', MIX]}")
        router = routers.get(name, ape.router)
        if entry is not None and name == entry.support_row and (output is not None or entry.at_set):
            set_share = run.bench().set_fallback_share if entry.at_set else None
            if output is not None or not entry.per_sample:
                router = router.set_level_only()  # the learned router's own scores, with the flags
    rows = predict_rows(ape, router, dataset, batch_size=run.eval_batch_size, all_candidates=args.all_candidates,
                        set_share=set_share, output=output)
    builder = run.builder()
    table = predictions_table(rows, metadata={
        "apekit.router": asked if (set_share is not None or output is not None)
        else getattr(router, "name", type(router).__name__),
        "apekit.checkpoint": str(opened.path),
        "apekit.frame": "centre-agent", "apekit.dt_s": builder.dt_s, "apekit.future_len": rows["modes"].shape[2],
        "apekit.num_modes": rows["modes"].shape[1], "apekit.source": args.data, "apekit.split": args.split})
    path = write_predictions(table, args.out)
    shares = np.bincount(rows["choice"], minlength=len(rows["names"])) / max(len(rows["choice"]), 1)
    outside = (f"; outside the support: {100 * rows['outside_share']:.0f}% (set-level fallback above "
               f"{100 * set_share:.0f}%)" if set_share is not None else "")
    print(f"wrote {path}: {table.num_rows} predictions of {args.data} ({args.split}); routed: "
          + ", ".join(f"{n} {100 * s:.0f}%" for n, s in zip(rows["names"], shares)) + outside, file=sys.stdout)
    return 0


__all__ = ["BASE_COLUMNS", "add_predict_command", "predict_rows", "predictions_table",
           "read_predictions", "run_predict_command", "write_predictions"]
