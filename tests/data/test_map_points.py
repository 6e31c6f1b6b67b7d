"""``BuilderConfig.map_encoding = "point_index"``: the batch's point table and indices, gathered
into the agent frame on the model's device (:mod:`apekit.data.map_points`) — the same numbers as
the other encodings, clear errors for a malformed table (the experts reading it:
``test_map_encoding.py``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apekit.data.batch import validate_batch
from apekit.data.cache_build import build_store
from apekit.data.collate import assemble_batch
from apekit.data.config import builder_config
from apekit.data.dataset import SampleDataset
from apekit.data.map_encoding import MAP_TYPE_KEY, is_compact, with_dense_map
from apekit.data.map_points import (MAP_POINT_INDEX_KEY, MAP_POINTS_KEY, MAP_POINTS_TYPE_KEY, MAP_PREV_KEY,
                                    MAP_RULES_KEY, MAP_TO_LOCAL_KEY, POINT_INDEX_KEYS, gathered_map,
                                    is_point_index)
from apekit.errors import InvalidValueError


def _three(preset: str, source: str, n: int = 16, **overrides):
    """The same samples as ``onehot``, ``type_index`` and ``point_index`` batches."""
    cfg = builder_config(preset, **overrides)
    store = build_store(source, cfg, workers=1, progress=False)
    ids = np.arange(min(n, len(store)))
    return cfg, [assemble_batch(store, ids, cfg.replace(map_encoding=e))
                 for e in ("onehot", "type_index", "point_index")]


def _assert_same(a, b):
    x, y = a["input_dict"], b["input_dict"]
    assert set(x) == set(y)
    for k in x:
        if isinstance(x[k], torch.Tensor):
            # bytes, not values: -0.0 and 0.0 differ here
            assert x[k].dtype == y[k].dtype and x[k].shape == y[k].shape, k
            assert x[k].numpy().tobytes() == y[k].numpy().tobytes(), k
        elif isinstance(x[k], np.ndarray):
            assert x[k].tobytes() == y[k].tobytes(), k
        else:
            assert x[k] == y[k], k


@pytest.mark.parametrize("preset,overrides", [("small", {}), ("small", {"map_z": "zero"}),
                                              ("unitraj-mtr", {}), ("unitraj-wayformer", {"map_z": "keep"})])
def test_point_index_gathers_to_the_other_encodings_bit_for_bit(preset, overrides, shared_data):
    source = str(shared_data / "scenarionet" / "nuscenes-boston")
    cfg, (onehot, compact, points) = _three(preset, source, **overrides)
    d = points["input_dict"]
    assert is_point_index(d) and "map_polylines" not in d and MAP_TYPE_KEY not in d
    B, R, P = d["map_polylines_mask"].shape
    assert d[MAP_POINT_INDEX_KEY].shape == (B, R, P) and d[MAP_POINT_INDEX_KEY].dtype == torch.int32
    assert d[MAP_POINTS_KEY].dtype == torch.float32 and d[MAP_POINTS_KEY].shape[0] == 6
    assert d["map_polylines_mask"].any()
    gathered = {**points, "input_dict": dict(gathered_map(d))}
    _assert_same(compact, gathered)
    _assert_same(onehot, with_dense_map(points))
    validate_batch(points, cfg.replace(map_encoding="point_index"))


def test_the_table_holds_each_run_once(shared_data):
    """Samples of one scene share their map: the table (each distinct run once) is far
    smaller than a point per slot, and so is the batch."""
    source = str(shared_data / "scenarionet" / "nuscenes-boston")
    _, (onehot, _, points) = _three("small", source, n=32)
    d = points["input_dict"]
    real = int(d["map_polylines_mask"].sum())
    table = d[MAP_POINTS_KEY]
    assert table.shape[1] < real / 2
    nbytes = lambda b: sum(v.numel() * v.element_size() for v in b["input_dict"].values()  # noqa: E731
                           if isinstance(v, torch.Tensor))
    assert nbytes(points) < nbytes(onehot) / 3


def test_point_index_without_any_map_gathers_all_invalid_polylines():
    cfg, (onehot, _, points) = _three("small", "synthetic:urban?n=2&seed=0", n=2)
    d = dict(points["input_dict"])
    d["map_polylines_mask"] = torch.zeros_like(d["map_polylines_mask"])
    d[MAP_POINT_INDEX_KEY] = torch.zeros_like(d[MAP_POINT_INDEX_KEY])
    g = gathered_map(d)
    assert not bool(g["map_polylines"].abs().sum()) and bool((g[MAP_TYPE_KEY] == -1).all())


def _malformed(d, key, value):
    out = dict(d)
    if value is None:
        del out[key]
    else:
        out[key] = value
    return out


@pytest.mark.parametrize("key,make", [
    (MAP_POINT_INDEX_KEY, lambda d: d[MAP_POINT_INDEX_KEY] + d[MAP_POINTS_KEY].shape[1]),  # past the table
    (MAP_POINT_INDEX_KEY, lambda d: d[MAP_POINT_INDEX_KEY] - 1 - d[MAP_POINT_INDEX_KEY].max()),  # negative
    (MAP_POINT_INDEX_KEY, lambda d: d[MAP_POINT_INDEX_KEY][:, :1]),  # not the mask's shape
    (MAP_POINTS_KEY, lambda d: d[MAP_POINTS_KEY][:3]),
    (MAP_POINTS_KEY, lambda d: d[MAP_POINTS_KEY].double()),
    (MAP_POINTS_TYPE_KEY, lambda d: d[MAP_POINTS_TYPE_KEY][1:]),
    (MAP_TO_LOCAL_KEY, lambda d: d[MAP_TO_LOCAL_KEY][1:]),
    (MAP_RULES_KEY, lambda d: torch.tensor([3, 0], dtype=torch.int8)),
    (MAP_PREV_KEY, lambda d: d[MAP_PREV_KEY][:, 1:]),
    (MAP_PREV_KEY, lambda d: None),
    (MAP_POINTS_KEY, lambda d: None),
    (MAP_RULES_KEY, lambda d: [0, 0]),
])
def test_a_malformed_point_table_names_its_key(key, make):
    _, (_, _, points) = _three("small", "synthetic:urban?n=2&seed=0", n=3)
    d = points["input_dict"]
    bad = _malformed(d, key, make(d))
    with pytest.raises(InvalidValueError) as err:
        gathered_map(bad)
    assert err.value.field == key


def test_validate_batch_and_the_experts_refuse_a_bad_index():
    import apekit
    from apekit.data.geometry import BatchGeometry

    cfg, (_, _, points) = _three("small", "synthetic:urban?n=2&seed=0", n=3)
    d = points["input_dict"]
    bad = {**points, "input_dict": _malformed(d, MAP_POINT_INDEX_KEY, d[MAP_POINT_INDEX_KEY] + 10 ** 6)}
    with pytest.raises(InvalidValueError, match=MAP_POINT_INDEX_KEY):
        validate_batch(bad, cfg.replace(map_encoding="point_index"))
    model = apekit.create_expert("mtr", variant="small", geometry=BatchGeometry.from_builder(cfg)).eval()
    with pytest.raises(InvalidValueError) as err, torch.no_grad():
        model.predict(bad)
    assert err.value.field == MAP_POINT_INDEX_KEY


def test_a_single_sample_of_a_point_index_dataset_is_type_index():
    """``SampleDataset[i]`` cannot split a batch's table: a sample comes in the type_index
    form, and its collated batch holds the same map as the point_index batch gathered."""
    from apekit.data.collate import collate

    cfg = builder_config("small", map_encoding="point_index")
    ds = SampleDataset(build_store("synthetic:urban?n=2&seed=0", cfg, workers=1, progress=False))
    one = ds[0]
    assert MAP_TYPE_KEY in one and not any(k in one for k in POINT_INDEX_KEYS)
    stacked = collate([ds[0], ds[1]])["input_dict"]
    batch = gathered_map(ds.batch([0, 1])["input_dict"])
    assert is_compact(stacked) and torch.equal(stacked["map_polylines"], batch["map_polylines"])
    assert torch.equal(stacked[MAP_TYPE_KEY], batch[MAP_TYPE_KEY])


def test_the_loader_guard_names_the_table_row_of_a_nan_point(monkeypatch):
    """``APEKIT_CHECK_BATCHES=1``: a NaN in the point table is reported by its table row (the
    table is not batch-first), and the gathered batch names the sample that reads it."""
    from apekit.data.batch import check_batch_finite

    _, (_, _, points) = _three("small", "synthetic:urban?n=2&seed=0", n=3)
    d = dict(points["input_dict"])
    row = int(d[MAP_POINT_INDEX_KEY][d["map_polylines_mask"]][0])
    table = d[MAP_POINTS_KEY].clone()
    table[1, row] = float("nan")
    d[MAP_POINTS_KEY] = table
    with pytest.raises(InvalidValueError, match=f"table row {row}") as err:
        check_batch_finite(d)
    assert err.value.field == MAP_POINTS_KEY
    with pytest.raises(InvalidValueError) as err:
        check_batch_finite(gathered_map(d))
    assert err.value.field == "map_polylines" and "sample 0" in str(err.value)


def test_the_table_is_the_same_whether_segments_are_marked_or_sorted(monkeypatch):
    """A store with many segments finds a batch's distinct ones by a sort instead of marking
    every store segment: the same batch either way."""
    import apekit.data.collate as collate

    _, (_, _, marked) = _three("small", "synthetic:urban?n=3&seed=0", n=4)
    monkeypatch.setattr(collate, "MARK_LIMIT", 0)
    _, (_, _, sorted_) = _three("small", "synthetic:urban?n=3&seed=0", n=4)
    _assert_same(marked, sorted_)


def test_an_ensemble_gathers_a_point_index_map_once_for_all_its_experts(monkeypatch):
    """``APE.predict`` gathers the map once, before its deep experts and its router read it,
    and predicts what it predicts from the one-hot batch."""
    import apekit
    import apekit.data.map_points as map_points
    from apekit.data.geometry import BatchGeometry
    from apekit.routing.ensemble import APE

    cfg, (dense, _, points) = _three("small", "synthetic:urban?n=3&seed=0", n=4)
    geometry = BatchGeometry.from_builder(cfg)
    torch.manual_seed(0)
    mtr = apekit.create_expert("mtr", variant="small", geometry=geometry)
    wayformer = apekit.create_expert("wayformer", variant="small", geometry=geometry)
    cv = apekit.create_expert("constvel", future_len=cfg.future_len)
    router = apekit.create_router("learned", embedding_dim=mtr.embedding_dim, future_len=cfg.future_len,
                                  num_modes=6, num_experts=3)
    ape = APE([mtr, wayformer, cv], router).eval()
    a = ape.predict(dense)
    calls = []
    real = map_points.local_map_planes
    monkeypatch.setattr(map_points, "local_map_planes", lambda *args, **kw: calls.append(1) or real(*args, **kw))
    b = ape.predict(points)
    assert len(calls) == 1
    assert torch.equal(a.prediction.trajectories, b.prediction.trajectories) and torch.equal(a.choice, b.choice)
