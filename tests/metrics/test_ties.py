"""The tie rule (`apekit.metrics.ties`) on inputs with leading dimensions, in numpy and torch."""

from __future__ import annotations

import numpy as np
import torch

from apekit.metrics.ties import beats, best_index


def _reference(errors: np.ndarray) -> np.ndarray:
    """Plain loops: the last position of the minimum along the last axis, NaN as +inf."""
    flat = errors.reshape(-1, errors.shape[-1])
    out = []
    for row in flat:
        key = [np.inf if np.isnan(v) else v for v in row]
        low = min(key)
        out.append(max(i for i, v in enumerate(key) if v == low))
    return np.asarray(out, dtype=np.int64).reshape(errors.shape[:-1])


def test_best_index_over_the_last_axis_with_leading_dimensions():
    rng = np.random.default_rng(0)
    errors = rng.integers(0, 3, size=(4, 5, 3)).astype(np.float64)  # many ties; E = 3 ≠ the other sizes
    errors[0, 0] = np.nan
    errors[1, 2, 1] = np.nan
    want = _reference(errors)
    got_np = best_index(errors)
    got_t = best_index(torch.from_numpy(errors))
    assert got_np.dtype == np.int64 and got_np.shape == (4, 5)
    assert np.array_equal(got_np, want)
    assert torch.is_tensor(got_t) and got_t.dtype == torch.int64 and np.array_equal(got_t.numpy(), want)


def test_beats_is_strict_and_nan_is_worse_than_any_number():
    earlier = np.array([1.0, 2.0, np.nan, 1.0, np.nan])
    later = np.array([2.0, 2.0, 1.0, np.nan, np.nan])
    assert beats(earlier, later).tolist() == [True, False, False, True, False]
    assert beats(torch.from_numpy(earlier), torch.from_numpy(later)).tolist() == [True, False, False, True, False]
    # a plain list is numpy, not torch
    assert isinstance(best_index([[1.0, 1.0]]), np.ndarray) and best_index([[1.0, 1.0]]).tolist() == [1]
