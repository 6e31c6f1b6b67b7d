"""Data-layer benchmark: sample building, cached loading, bytes per cached sample.

Measures, on the shared nuScenes scenes (../shared/data/scenarionet/nuscenes-*), per builder
preset:
- build: reading + building samples in ONE process (samples/s per core), cold (no cache);
- load: collated batches of B samples from the memory-mapped cache, in one process
  (samples/s), shuffled order, after one warm-up batch;
- bytes per cached sample: size of the cache directory / number of samples.
UniTraj anchors on this kind of machine (../shared/specs/unitraj-batch.md): build 10-36
samples/s, load 130-190 samples/s, 1.5-2.1 MB per sample.

With ``--baseline FILE`` (another version of ``apekit/data/collate.py``, e.g. ``git show
REV:apekit/data/collate.py > /tmp/collate_old.py``) the load figure is an A/B in one process:
the baseline's ``assemble_batch`` (A) and this tree's (B) on the same batches, alternating
A,B / B,A, with the median batch time of each, their ratio, and whether every key of the two
batches is bit-identical; with ``--map-encodings`` too, one A/B per map encoding. The baseline
imports the rest of apekit from this tree: to time a whole older assembly, inline into it what
it imports that has changed since.

With ``--map-encodings`` each preset is also assembled with ``map_encoding="type_index"``
(:mod:`apekit.data.map_encoding`) and ``"point_index"`` (:mod:`apekit.data.map_points`) against
the default ``"onehot"`` on the same batches, in rotating order, with the time of expanding them
back (``with_dense_map``, what a model pays on its device) and a bit-identity check of the
expanded batches.

Usage: python benchmarks/bench_data.py [--data DIR] [--batch 64] [--stride 1] [--baseline FILE] [--map-encodings]
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from apekit.data.cache_build import build_store, load_or_build
from apekit.data.collate import assemble_batch
from apekit.data.config import builder_config

ANCHOR_BUILD = (10.0, 36.0)
ANCHOR_LOAD = (130.0, 190.0)
ANCHOR_BYTES = (1.5e6, 2.1e6)


def dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def load_baseline(path: str):
    """The module of another ``collate.py`` (it imports apekit as this tree has it)."""
    spec = importlib.util.spec_from_file_location("_collate_baseline", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"--baseline: cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def same_batch(a, b) -> bool:
    """Every key of two collated batches holds bit-identical values."""
    x, y = a["input_dict"], b["input_dict"]
    if set(x) != set(y):
        return False
    for k in x:
        u, v = x[k], y[k]
        if isinstance(u, (torch.Tensor, np.ndarray)):
            u, v = np.asarray(u), np.asarray(v)
            if u.shape != v.shape or u.dtype != v.dtype or u.tobytes() != v.tobytes():
                return False
        elif u != v:
            return False
    return True


def ab_load(store, order, cfg, batch: int, baseline) -> dict:
    """Median seconds per batch of the baseline (A) and this tree (B), alternating order."""
    times = {"A": [], "B": []}
    identical = True
    for i, start in enumerate(range(0, len(order) - batch + 1, batch)):
        ids = order[start:start + batch]
        out = {}
        for k in (("A", "B") if i % 2 == 0 else ("B", "A")):
            fn = baseline.assemble_batch if k == "A" else assemble_batch
            t0 = time.perf_counter()
            out[k] = fn(store, ids, cfg)
            times[k].append(time.perf_counter() - t0)
        identical &= same_batch(out["A"], out["B"])
        del out
    return {"A": float(np.median(times["A"])), "B": float(np.median(times["B"])), "identical": identical,
            "batches": len(times["A"])}


def ab_encoding(store, order, cfg, batch: int) -> dict:
    """The ``onehot`` map encoding (A) against ``type_index`` (B) and ``point_index`` (C) on the
    same batches, in rotating order; B's and C's batches expanded by
    :func:`~apekit.data.map_encoding.with_dense_map` (timed apart: where a model pays it, on
    its device) and compared with A's, key by key; C's turned into the ``type_index`` form alone
    (:func:`~apekit.data.map_points.gathered_map`, what the built-in experts call) timed too."""
    from apekit.data.map_encoding import with_dense_map
    from apekit.data.map_points import gathered_map

    configs = {"A": cfg, "B": cfg.replace(map_encoding="type_index"), "C": cfg.replace(map_encoding="point_index")}
    times = {"A": [], "B": [], "C": [], "expand_B": [], "expand_C": [], "gather_C": []}
    nbytes = {}
    identical = {"B": True, "C": True}
    for i, start in enumerate(range(0, len(order) - batch + 1, batch)):
        ids = order[start:start + batch]
        out = {}
        keys = ("A", "B", "C")
        for k in keys[i % 3:] + keys[:i % 3]:
            t0 = time.perf_counter()
            out[k] = assemble_batch(store, ids, configs[k])
            times[k].append(time.perf_counter() - t0)
        for k in ("B", "C"):
            t0 = time.perf_counter()
            dense = with_dense_map(out[k])
            times[f"expand_{k}"].append(time.perf_counter() - t0)
            identical[k] &= same_batch(out["A"], dense)
            del dense
        t0 = time.perf_counter()
        gathered_map(out["C"]["input_dict"])
        times["gather_C"].append(time.perf_counter() - t0)
        for k in keys:
            nbytes[k] = sum(v.numel() * v.element_size() for v in out[k]["input_dict"].values()
                            if isinstance(v, torch.Tensor))
        del out
    return {**{k: float(np.median(v)) for k, v in times.items()}, "identical": identical,
            "batches": len(times["A"]), "bytes": nbytes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--stride", type=int, default=1, help="sliding-window stride (1: every step)")
    ap.add_argument("--presets", default="unitraj-mtr,unitraj-wayformer,small")
    ap.add_argument("--baseline", help="another collate.py to time batch assembly against (A/B, see above)")
    ap.add_argument("--map-encodings", action="store_true",
                    help="also time BuilderConfig.map_encoding='type_index' and 'point_index' against 'onehot' "
                         "(see ab_encoding)")
    args = ap.parse_args()
    baseline = load_baseline(args.baseline) if args.baseline else None
    torch.set_num_threads(1)
    sources = [str(Path(args.data) / "scenarionet" / "nuscenes-boston"),
               str(Path(args.data) / "scenarionet" / "nuscenes-singapore")]
    print(f"data: {sources}; window stride {args.stride}; batch {args.batch}; 1 process, torch threads 1")
    print(f"{'preset':<18} {'samples':>7} {'build/s':>9} {'vs UniTraj':>11} {'load/s':>8} {'vs UniTraj':>11} "
          f"{'kB/sample':>10} {'vs UniTraj':>11}")
    for preset in args.presets.split(","):
        cfg = builder_config(preset, window_stride=args.stride)
        t0 = time.perf_counter()
        store = build_store(sources, cfg, workers=1, progress=False)
        build_s = time.perf_counter() - t0
        n = len(store)
        tmp = Path(tempfile.mkdtemp())
        try:
            cached = load_or_build(sources, cfg, cache_dir=tmp, workers=1, progress=False)
            nbytes = dir_bytes(tmp / "samples")
            rng = np.random.default_rng(0)
            order = rng.permutation(n)
            assemble_batch(cached, order[: args.batch], cfg)
            t0 = time.perf_counter()
            done = 0
            for start in range(0, n - args.batch + 1, args.batch):
                assemble_batch(cached, order[start : start + args.batch], cfg)
                done += args.batch
            load_s = time.perf_counter() - t0
            encodings = ("onehot", "type_index", "point_index") if args.map_encodings else (cfg.map_encoding,)
            ab = ({e: ab_load(cached, order, cfg.replace(map_encoding=e), args.batch, baseline) for e in encodings}
                  if baseline is not None else None)
            enc = ab_encoding(cached, order, cfg, args.batch) if args.map_encodings else None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        b_rate, l_rate, per = n / build_s, done / load_s, nbytes / n
        print(f"{preset:<18} {n:>7} {b_rate:>9.0f} {b_rate / ANCHOR_BUILD[1]:>6.0f}-{b_rate / ANCHOR_BUILD[0]:.0f}x "
              f"{l_rate:>8.0f} {l_rate / ANCHOR_LOAD[1]:>6.1f}-{l_rate / ANCHOR_LOAD[0]:.1f}x "
              f"{per / 1e3:>10.1f} {ANCHOR_BYTES[0] / per:>6.0f}-{ANCHOR_BYTES[1] / per:.0f}x smaller")
        for e, r in (ab or {}).items():
            print(f"  A/B batch assembly, map_encoding {e} ({r['batches']} batches of {args.batch}, alternating): "
                  f"baseline {1e3 * r['A']:.1f} ms ({args.batch / r['A']:.0f} samples/s), this tree "
                  f"{1e3 * r['B']:.1f} ms ({args.batch / r['B']:.0f} samples/s): {r['B'] / r['A']:.2f}x the "
                  f"baseline's time; batches bit-identical: {r['identical']}")
        if enc is not None:
            rate = {k: args.batch / enc[k] for k in ("A", "B", "C")}
            mb = {k: enc["bytes"][k] / 1e6 for k in ("A", "B", "C")}
            print(f"  map_encoding A/B/C ({enc['batches']} batches of {args.batch}, rotating order): onehot "
                  f"{1e3 * enc['A']:.1f} ms ({rate['A']:.0f} samples/s, {mb['A']:.1f} MB); type_index "
                  f"{1e3 * enc['B']:.1f} ms ({rate['B']:.0f} samples/s, {mb['B']:.1f} MB, {enc['B'] / enc['A']:.2f}x "
                  f"onehot's time); point_index {1e3 * enc['C']:.1f} ms ({rate['C']:.0f} samples/s, {mb['C']:.1f} MB, "
                  f"{enc['C'] / enc['A']:.2f}x)")
            print(f"    on the model's device (here the CPU, torch): with_dense_map of type_index "
                  f"{1e3 * enc['expand_B']:.1f} ms, of point_index {1e3 * enc['expand_C']:.1f} ms; point_index -> "
                  f"type_index (gathered_map) {1e3 * enc['gather_C']:.1f} ms; expanded batches bit-identical to "
                  f"onehot: type_index {enc['identical']['B']}, point_index {enc['identical']['C']}")
    print("targets: build >= 1000 samples/s per core, load >= 5000 samples/s, <= 300 kB per sample")


if __name__ == "__main__":
    main()
