"""Compiled loops over runs of a map-point table.

A map segment is a run ``start .. start + count − 1`` of a point table
(:class:`~apekit.data.preprocess.MapSegments`). Two loops read such runs, compiled by numba
(``cache=True``, as :mod:`apekit.data.agent_frame`):

- :func:`run_point_index` — the ``P`` point slots of each run (thinned as UniTraj thins a longer
  one); :func:`apekit.data.preprocess.segment_point_index` is its public form.
- :func:`copy_runs` — runs of the store's points copied, one after another, into the
  component-major point table of a ``point_index`` batch (:mod:`apekit.data.map_points`).

Both do integer and float64 arithmetic only (the thinning's ``floor(k · (count − 1) / (P − 1))``
in float64, as numpy's ``linspace`` of UniTraj's), so their results are exact.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from apekit.errors import InvalidValueError


@njit(cache=True, nogil=True)
def _run_index(start, count, num_points, index, valid):  # pragma: no cover
    denom = np.float64(max(num_points - 1, 1))
    for i in range(start.shape[0]):
        n = count[i]
        s = start[i]
        if n > num_points:  # thinned: floor(k * step), the last slot the run's last point
            step = np.float64(n - 1) / denom
            for k in range(num_points):
                off = np.int64(np.floor(np.float64(k) * step))
                if num_points > 1 and k == num_points - 1:
                    off = n - 1
                index[i, k] = s + off
                valid[i, k] = True
        else:
            for k in range(num_points):
                if k < n:
                    index[i, k] = s + k
                    valid[i, k] = True
                else:
                    index[i, k] = 0
                    valid[i, k] = False


def run_point_index(start: np.ndarray, count: np.ndarray, num_points: int, index_dtype: type = np.int64):
    """Point indices ``[..., P]`` (``index_dtype``) and validity ``[..., P]`` bool of the runs
    ``start`` / ``count`` (any equal shapes ``[...]``); see
    :func:`~apekit.data.preprocess.segment_point_index` for the rule. Invalid slots index 0."""
    start = np.asarray(start)
    count = np.asarray(count)
    shape = start.shape + (int(num_points),)
    flat_start = np.ascontiguousarray(start.reshape(-1), np.int64)
    flat_count = np.ascontiguousarray(count.reshape(-1), np.int64)
    if flat_start.shape != flat_count.shape:
        raise ValueError(f"start {list(start.shape)} and count {list(count.shape)} differ in shape")
    index = np.empty((flat_start.shape[0], int(num_points)), index_dtype)
    valid = np.empty((flat_start.shape[0], int(num_points)), bool)
    _run_index(flat_start, flat_count, int(num_points), index, valid)
    return index.reshape(shape), valid.reshape(shape)


@njit(cache=True, nogil=True)
def _copy_runs(xyz, direction, point_type, run_start, run_count, run_row, table, table_type):  # pragma: no cover
    for c in range(3):
        table[c, 0] = xyz[0, c]
        table[3 + c, 0] = direction[0, c]
    table_type[0] = point_type[0]
    for u in range(run_start.shape[0]):
        src = run_start[u]
        dst = run_row[u]
        for j in range(run_count[u]):
            for c in range(3):
                table[c, dst + j] = xyz[src + j, c]
                table[3 + c, dst + j] = direction[src + j, c]
            table_type[dst + j] = point_type[src + j]


def _check_runs(xyz, direction, point_type, run_start, run_count, run_row, total: int) -> None:
    """The copy reads and writes without bounds checks: refuse what would leave the arrays (a
    corrupt cache), naming the field."""
    q = xyz.shape[0]
    if xyz.shape != (q, 3) or direction.shape != (q, 3) or point_type.shape != (q,) or q == 0:
        raise InvalidValueError(f"map points must be [Q, 3], [Q, 3] and [Q] with Q >= 1, got {list(xyz.shape)}, "
                                f"{list(direction.shape)}, {list(point_type.shape)}", field="map_point_xyz")
    if not run_start.shape == run_count.shape == run_row.shape or run_start.ndim != 1:
        raise InvalidValueError("run starts, counts and rows must be [U] each", field="segment_start")
    if run_start.size == 0:
        return
    end = run_start + run_count
    if int(run_start.min()) < 0 or int(run_count.min()) < 0 or int(end.max()) > q:
        raise InvalidValueError(f"map segment runs reach points {int(run_start.min())}..{int(end.max()) - 1} of a "
                                f"table of {q} (a corrupt cache: rebuild it)", field="segment_start")
    if int(run_row.min()) < 1 or int((run_row + run_count).max()) > total:
        raise InvalidValueError(f"runs do not fit a table of {total} columns", field="map_points")


def copy_runs(xyz: np.ndarray, direction: np.ndarray, point_type: np.ndarray, run_start: np.ndarray,
              run_count: np.ndarray, run_row: np.ndarray, total: int):
    """The point table of runs of the store's points: the store's point 0 in column 0, then run
    u (points ``run_start[u] ..`` of ``run_count[u]``) from column ``run_row[u]``.

    Args:
        xyz, direction: ``[Q, 3]`` float32 store points (metres) and unit directions.
        point_type: ``[Q]`` int8 map feature type codes.
        run_start, run_count, run_row: ``[U]`` int64.
        total: columns of the table (1 + the runs' points).

    Returns:
        ``(table [6, total] float32, types [total] int8)``: rows x, y, z, dx, dy, dz.
    """
    xyz, direction, point_type = np.asarray(xyz), np.asarray(direction), np.asarray(point_type)
    run_start, run_count, run_row = (np.ascontiguousarray(v, np.int64) for v in (run_start, run_count, run_row))
    _check_runs(xyz, direction, point_type, run_start, run_count, run_row, int(total))
    table = np.empty((6, int(total)), np.float32)
    types = np.empty(int(total), np.int8)
    _copy_runs(xyz, direction, point_type, run_start, run_count, run_row, table, types)
    return table, types
