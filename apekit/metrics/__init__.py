"""Motion-forecasting metrics as pure array functions (numpy; torch tensors are accepted).

Two named conventions, ``"waymo"`` and ``"av2"`` (``../shared/specs/motion-metrics.md``), and
every result says which one it used:

- :func:`evaluate` → :class:`MetricResult`: minADE, minFDE, miss rate, mAP, Soft mAP,
  brier-minFDE in one call.
- :func:`minade`, :func:`minfde`, :func:`missrate`, :func:`brier_minfde`,
  :func:`mean_average_precision` → :class:`MetricValue` (aggregate + per-sample array).
- :func:`min_ade`, :func:`min_fde`: UniTraj-style per-sample minima (ranking candidates).
- :func:`average_precision`: Waymo's AP of one bucket; :func:`classify_trajectory`: the mAP
  buckets; :func:`perf_gain`: the paper's Performance Gain (percent).

Shapes: predictions ``[N, K, F, 2]`` metres, probabilities ``[N, K]``, ground truth
``[N, F, 2]``, validity ``[N, F]``; 10 Hz by default (``dt_s=0.1``, future step 0 = t + 0.1 s).
"""

from apekit.metrics.displacement import (
    CONVENTIONS,
    MetricValue,
    ade_per_mode,
    brier_minfde,
    fde_per_mode,
    min_ade,
    min_fde,
    minade,
    minfde,
    waymo_steps,
)
from apekit.metrics.map_ap import average_precision, mean_average_precision
from apekit.metrics.miss_rate import av2_miss_rate, missrate, speed_scale, waymo_miss_rate
from apekit.metrics.suite import MetricResult, evaluate, perf_gain
from apekit.metrics.trajectory_type import (
    TrajectoryType,
    classify_from_deltas,
    classify_trajectory,
    map_bucket,
)

__all__ = [
    "CONVENTIONS",
    "MetricResult",
    "MetricValue",
    "TrajectoryType",
    "ade_per_mode",
    "av2_miss_rate",
    "average_precision",
    "brier_minfde",
    "classify_from_deltas",
    "classify_trajectory",
    "evaluate",
    "fde_per_mode",
    "map_bucket",
    "mean_average_precision",
    "min_ade",
    "min_fde",
    "minade",
    "minfde",
    "missrate",
    "perf_gain",
    "speed_scale",
    "waymo_miss_rate",
    "waymo_steps",
]
