"""benchmarks/bench_data.py's A/B of batch assembly: alternating timings of a baseline
``collate.py`` and this tree's, with a bit-for-bit comparison of every batch key."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from apekit.data import collate
from apekit.data.cache_build import build_store
from apekit.data.config import builder_config

from _scripts import load_script


def _bench():
    return load_script("benchmarks/bench_data.py", "bench_data")


class _OffByOneUlp:
    """A baseline whose map features differ from this tree's in one bit of one value."""

    @staticmethod
    def assemble_batch(store, ids, cfg):
        out = collate.assemble_batch(store, ids, cfg)
        mp = out["input_dict"]["map_polylines"].clone()
        mp.view(-1)[0] = float(np.nextafter(np.float32(mp.view(-1)[0].item()), np.float32(np.inf)))
        out["input_dict"]["map_polylines"] = mp
        return out


def test_ab_load_times_both_and_compares_every_bit():
    bench = _bench()
    cfg = builder_config("small")
    store = build_store("synthetic:urban?n=4&seed=0", cfg, workers=1, progress=False)
    order = np.arange(len(store))
    same = bench.ab_load(store, order, cfg, 8, bench.load_baseline(str(Path(collate.__file__))))
    assert same["identical"] and same["batches"] == len(store) // 8 and same["A"] > 0 and same["B"] > 0
    assert not bench.ab_load(store, order, cfg, 8, _OffByOneUlp)["identical"]


def test_ab_encoding_times_the_three_encodings_and_checks_the_expansions():
    bench = _bench()
    cfg = builder_config("small")
    store = build_store("synthetic:urban?n=4&seed=0", cfg, workers=1, progress=False)
    out = bench.ab_encoding(store, np.arange(len(store)), cfg, 8)
    assert out["identical"] == {"B": True, "C": True} and out["batches"] == len(store) // 8
    assert all(out[k] > 0 for k in ("A", "B", "C", "expand_B", "expand_C", "gather_C"))
    # the compact batches are smaller: the 20 one-hot columns are gone from every map point, and
    # the point table holds each segment's points once
    assert out["bytes"]["C"] < out["bytes"]["B"] < out["bytes"]["A"]
