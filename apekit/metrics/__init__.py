"""Motion-forecasting metrics as pure array functions (numpy; torch tensors are accepted).

- :func:`evaluate` → :class:`MetricResult`: minADE, minFDE, miss rate, mAP, Soft mAP,
  brier-minFDE in one call, under a named convention (``"waymo"`` or ``"av2"``).
- :func:`official_min_ade`, :func:`official_min_fde`, :func:`missrate`, :func:`brier_minfde`,
  :func:`mean_average_precision` → :class:`MetricValue` (aggregate + per-sample array).
- :func:`ade_per_mode`, :func:`fde_per_mode`, :func:`min_ade`, :func:`min_fde`,
  :func:`min_ade_fde_at_horizons`: UniTraj's per-mode errors and per-sample minima (NaN for a
  sample with no valid step); the torch twins live in :mod:`apekit.metrics.torch_displacement`.
- :func:`best_index`, :func:`beats`: the tie rule for ranking candidates (ties → later one).
- :func:`average_precision`, :func:`classify_trajectory` (the mAP buckets, from
  :mod:`apekit.data.trajectory_type`), :func:`perf_gain` (the paper's Performance Gain, %).

Shapes: predictions ``[N, K, F, 2]`` metres, probabilities ``[N, K]``, ground truth
``[N, F, 2]``, validity ``[N, F]``; 10 Hz by default. Definitions: ``docs/metrics.md``.
"""

from apekit.data.trajectory_type import (
    TrajectoryType,
    classify_from_deltas,
    classify_trajectory,
    map_bucket,
)
from apekit.metrics.displacement import (
    ade_per_mode,
    fde_per_mode,
    min_ade,
    min_ade_fde_at_horizons,
    min_fde,
)
from apekit.metrics.inputs import CONVENTIONS, MAX_ABS_COORDINATE_M
from apekit.metrics.bucket_ap import average_precision
from apekit.metrics.map_ap import mean_average_precision
from apekit.metrics.miss_rate import av2_miss_rate, missrate, speed_scale, waymo_miss_rate
from apekit.metrics.official import brier_minfde, official_min_ade, official_min_fde
from apekit.metrics.result import MetricValue
from apekit.metrics.suite import MetricResult, evaluate, perf_gain
from apekit.metrics.ties import beats, best_index
from apekit.metrics.waymo import waymo_steps

__all__ = [
    "CONVENTIONS",
    "MAX_ABS_COORDINATE_M",
    "MetricResult",
    "MetricValue",
    "TrajectoryType",
    "ade_per_mode",
    "av2_miss_rate",
    "average_precision",
    "beats",
    "best_index",
    "brier_minfde",
    "classify_from_deltas",
    "classify_trajectory",
    "evaluate",
    "fde_per_mode",
    "map_bucket",
    "mean_average_precision",
    "min_ade",
    "min_ade_fde_at_horizons",
    "min_fde",
    "missrate",
    "official_min_ade",
    "official_min_fde",
    "perf_gain",
    "speed_scale",
    "waymo_miss_rate",
    "waymo_steps",
]
