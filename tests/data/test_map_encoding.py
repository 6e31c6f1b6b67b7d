"""``BuilderConfig.map_encoding = "type_index"``: the compact map batch, its expansion back to
UniTraj's 29-column layout, its validation, and experts that read either encoding."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apekit.data.batch import validate_batch
from apekit.data.cache_build import build_store, cache_key
from apekit.data.collate import assemble_batch
from apekit.data.config import builder_config
from apekit.data.layout import MAP
from apekit.data.map_encoding import (COMPACT_MAP_DIM, MAP_TYPE_KEY, expand_map_polylines, is_compact,
                                      with_dense_map)
from apekit.errors import InvalidValueError


def _batches(preset: str, source: str, n: int = 16, encoding: str = "type_index"):
    dense_cfg = builder_config(preset)
    compact_cfg = dense_cfg.replace(map_encoding=encoding)
    store = build_store(source, dense_cfg, workers=1, progress=False)
    ids = np.arange(min(n, len(store)))
    return dense_cfg, compact_cfg, assemble_batch(store, ids, dense_cfg), assemble_batch(store, ids, compact_cfg)


def _assert_same(a, b):
    x, y = a["input_dict"], b["input_dict"]
    assert set(x) == set(y)
    for k in x:
        if isinstance(x[k], torch.Tensor):
            assert x[k].dtype == y[k].dtype and torch.equal(x[k], y[k]), k
        elif isinstance(x[k], np.ndarray):
            assert np.array_equal(x[k], y[k]), k
        else:
            assert x[k] == y[k], k


@pytest.mark.parametrize("preset", ["small", "unitraj-mtr", "unitraj-wayformer"])
def test_type_index_batch_expands_to_the_onehot_batch_bit_for_bit(preset, shared_data):
    source = str(shared_data / "scenarionet" / "nuscenes-boston")
    dense_cfg, compact_cfg, dense, compact = _batches(preset, source)
    d = compact["input_dict"]
    B, R, P = d["map_polylines_mask"].shape
    assert is_compact(d) and not is_compact(dense["input_dict"])
    assert d["map_polylines"].shape == (B, R, P, COMPACT_MAP_DIM) and d[MAP_TYPE_KEY].dtype == torch.int8
    # a code exactly where a point is
    assert torch.equal(d[MAP_TYPE_KEY] >= 0, d["map_polylines_mask"])
    assert d["map_polylines_mask"].any()
    validate_batch(dense, dense_cfg)
    validate_batch(compact, compact_cfg)
    _assert_same(dense, with_dense_map(compact))
    assert with_dense_map(dense) is dense


def test_both_encodings_share_one_cache():
    cfg = builder_config("small")
    assert cache_key("synthetic:urban?n=2&seed=0", cfg) == cache_key("synthetic:urban?n=2&seed=0",
                                                                       cfg.replace(map_encoding="type_index"))
    assert cache_key("synthetic:urban?n=2&seed=0", cfg) != cache_key("synthetic:urban?n=2&seed=0",
                                                                       cfg.replace(max_num_roads=64))


def test_unknown_encoding_is_refused():
    with pytest.raises(ValueError, match="map_encoding"):
        builder_config("small", map_encoding="sparse")


def test_expand_writes_the_onehot_of_each_code_and_nothing_where_there_is_no_point():
    compact = torch.arange(2 * 3 * COMPACT_MAP_DIM, dtype=torch.float32).view(2, 3, COMPACT_MAP_DIM)
    types = torch.tensor([[0, 19, -1], [5, -1, 7]], dtype=torch.int8)
    dense = expand_map_polylines(compact, types)
    assert dense.shape == (2, 3, MAP.dim)
    assert torch.equal(dense[..., :COMPACT_MAP_DIM], compact)
    onehot = dense[..., MAP.type_onehot]
    assert onehot.sum().item() == 4.0
    assert onehot[0, 0, 0] == 1 and onehot[0, 1, 19] == 1 and onehot[1, 0, 5] == 1 and onehot[1, 2, 7] == 1
    assert onehot[0, 2].abs().sum() == 0 and onehot[1, 1].abs().sum() == 0


@pytest.mark.parametrize("bad", [20, -2])
def test_expand_names_the_type_field_for_a_bad_code(bad):
    with pytest.raises(InvalidValueError) as err:
        expand_map_polylines(torch.zeros(1, 2, COMPACT_MAP_DIM), torch.tensor([[0, bad]], dtype=torch.int8))
    assert err.value.field == MAP_TYPE_KEY


def test_expand_names_the_type_field_for_a_shape_mismatch():
    with pytest.raises(InvalidValueError) as err:
        expand_map_polylines(torch.zeros(1, 2, COMPACT_MAP_DIM), torch.zeros(1, 3, dtype=torch.int8))
    assert err.value.field == MAP_TYPE_KEY
    with pytest.raises(InvalidValueError):
        expand_map_polylines(torch.zeros(1, 2, MAP.dim), torch.zeros(1, 2, dtype=torch.int8))


def test_validate_batch_checks_the_compact_map_and_its_codes():
    _, compact_cfg, _, compact = _batches("small", "synthetic:urban?n=3&seed=0", n=4)
    d = compact["input_dict"]
    wrong = {**compact, "input_dict": {**d, MAP_TYPE_KEY: d[MAP_TYPE_KEY].long()}}
    with pytest.raises(InvalidValueError, match=MAP_TYPE_KEY):
        validate_batch(wrong, compact_cfg)
    onehot_width = {**compact, "input_dict": {**d, "map_polylines": torch.zeros(d["map_polylines"].shape[:-1] + (MAP.dim,))}}
    with pytest.raises(InvalidValueError, match="map_polylines"):
        validate_batch(onehot_width, compact_cfg)


@pytest.mark.parametrize("encoding", ["type_index", "point_index"])
@pytest.mark.parametrize("expert", ["mtr", "wayformer"])
def test_experts_predict_the_same_from_every_encoding(expert, encoding):
    """The compact batch (``type_index``, or ``point_index`` gathered by the expert itself)
    predicts and trains the same numbers as the one-hot one."""
    import apekit
    from apekit.data.geometry import BatchGeometry

    dense_cfg, _, dense, compact = _batches("small", "synthetic:urban?n=3&seed=0", n=4, encoding=encoding)
    torch.manual_seed(0)
    model = apekit.create_expert(expert, variant="small", geometry=BatchGeometry.from_builder(dense_cfg)).eval()
    with torch.no_grad():
        a, b = model.predict(dense), model.predict(compact)
    assert torch.equal(a.trajectories, b.trajectories) and torch.equal(a.probabilities, b.probabilities)
    # the loss reads the same batch too
    model.train()
    torch.manual_seed(1)
    la = model.loss(dense, model.decode(model.encode(dense), dense))
    torch.manual_seed(1)
    lb = model.loss(compact, model.decode(model.encode(compact), compact))
    total = lambda losses: sum(v for v in losses.values() if isinstance(v, torch.Tensor) and v.dim() == 0)  # noqa: E731
    assert torch.equal(total(la), total(lb))


@pytest.mark.parametrize("expert", ["mtr", "wayformer"])
def test_experts_name_the_map_when_a_type_index_batch_has_the_wrong_width(expert):
    import apekit
    from apekit.data.geometry import BatchGeometry

    dense_cfg, _, dense, compact = _batches("small", "synthetic:urban?n=3&seed=0", n=2)
    model = apekit.create_expert(expert, variant="small", geometry=BatchGeometry.from_builder(dense_cfg)).eval()
    # the codes of a compact batch beside the one-hot map: neither layout
    bad = {**dense, "input_dict": {**dense["input_dict"], MAP_TYPE_KEY: compact["input_dict"][MAP_TYPE_KEY]}}
    with pytest.raises(InvalidValueError) as err, torch.no_grad():
        model.predict(bad)
    assert "map_polylines" in str(err.value.field)


def test_map_input_width_is_the_compact_width_only_for_a_29_column_model():
    from apekit.data.map_encoding import map_input_width

    assert map_input_width({}, 29) == 29 and map_input_width({}, 12) == 12
    assert map_input_width({MAP_TYPE_KEY: None}, 29) == COMPACT_MAP_DIM
    with pytest.raises(InvalidValueError) as err:
        map_input_width({MAP_TYPE_KEY: None}, 12, field="input_dict.map_polylines")
    assert err.value.field == "input_dict.map_polylines"
