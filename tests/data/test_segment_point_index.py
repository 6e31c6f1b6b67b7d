"""``segment_point_index``: a run of at most P points fills its first slots; a longer run is
thinned exactly as UniTraj's ``segment[np.linspace(0, count - 1, P, dtype=int)]``."""

from __future__ import annotations

import numpy as np
import pytest

from apekit.data.preprocess import segment_point_index


def _reference(start: int, count: int, num_points: int):
    """One run, written out with UniTraj's own ``np.linspace`` thinning."""
    idx = np.zeros(num_points, np.int64)
    valid = np.zeros(num_points, bool)
    if count > num_points:
        idx[:] = start + np.linspace(0, count - 1, num_points, dtype=int)
        valid[:] = True
    else:
        idx[:count] = start + np.arange(count)
        valid[:count] = True
    return idx, valid


@pytest.mark.parametrize("num_points", [1, 2, 20, 30])
@pytest.mark.parametrize("shape", [(), (7,), (4, 5), (3, 0)])
def test_every_run_matches_the_written_out_rule(num_points, shape):
    rng = np.random.default_rng(num_points)
    count = rng.integers(0, 4 * num_points + 3, shape)
    if count.size:
        count.flat[0] = num_points + 1  # just over P: thinned
    start = rng.integers(0, 10_000, shape)
    idx, valid = segment_point_index(start, count, num_points)
    assert idx.shape == valid.shape == shape + (num_points,) and idx.dtype == np.int64
    for pos in np.ndindex(*shape):
        want_idx, want_valid = _reference(int(start[pos]), int(count[pos]), num_points)
        assert np.array_equal(valid[pos], want_valid)
        assert np.array_equal(idx[pos], want_idx)  # invalid slots index 0


def test_runs_with_the_same_count_share_offsets_but_keep_their_starts():
    idx, valid = segment_point_index(np.array([0, 100, 5000]), np.array([45, 45, 3]), 20)
    assert np.array_equal(idx[1] - 100, idx[0]) and valid[0].all() and valid[1].all()
    assert idx[2].tolist() == [5000, 5001, 5002] + [0] * 17 and valid[2].sum() == 3


def test_int32_indices_are_the_same_numbers():
    rng = np.random.default_rng(5)
    start, count = rng.integers(0, 1 << 20, (6, 9)), rng.integers(0, 70, (6, 9))
    idx64, valid64 = segment_point_index(start, count, 20)
    idx32, valid32 = segment_point_index(start, count, 20, index_dtype=np.int32)
    assert idx32.dtype == np.int32 and np.array_equal(idx32, idx64) and np.array_equal(valid32, valid64)


def test_start_and_count_of_different_shapes_are_refused():
    with pytest.raises(ValueError, match="differ in shape"):
        segment_point_index(np.zeros(3, np.int64), np.zeros(4, np.int64), 20)
