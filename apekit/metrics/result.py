"""The result type of one metric under one convention, and the helpers that fill it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np

from apekit.typing import NDArrayFloat


@dataclass(frozen=True)
class MetricValue:
    """One metric under one convention.

    Attributes:
        name: metric name (``"minADE"``, ``"minFDE"``, ``"miss_rate"``, ``"mAP"``, ...).
        convention: ``"waymo"`` or ``"av2"``.
        value: the aggregate; None when nothing could be measured.
        per_sample: ``[N]`` (av2) or ``[N, S]`` (waymo, one column per measurement time) values,
            NaN where the sample was skipped (invalid ground truth, unclassifiable, ...).
            Empty for mAP, which is not a per-sample quantity.
        count: number of (sample, step) measurements behind ``value``.
        measurement_times_s: the times the metric was measured at (seconds after the current
            state); fewer than Waymo's three when the future is shorter than 8 s.
        breakdown: per (type, time) values, keys like ``"VEHICLE@3s"`` (waymo); empty for av2.
        notes: anything the reader should know (dropped measurement times, skipped samples).
    """

    name: str
    convention: str
    value: Optional[float]
    per_sample: NDArrayFloat
    count: int
    measurement_times_s: Tuple[float, ...]
    breakdown: Mapping[str, float] = field(default_factory=dict)
    notes: Tuple[str, ...] = ()

    def as_dict(self) -> Dict[str, Any]:
        """JSON-able summary (per-sample values left out)."""
        return {
            "name": self.name,
            "convention": self.convention,
            "value": self.value,
            "count": self.count,
            "measurement_times_s": list(self.measurement_times_s),
            "breakdown": dict(self.breakdown),
            "notes": list(self.notes),
        }


def mean_defined(values: NDArrayFloat) -> Tuple[Optional[float], int]:
    """Mean over the finite entries (None if there are none) and their number."""
    ok = np.isfinite(values)
    n = int(ok.sum())
    return (float(values[ok].mean()) if n else None), n


def skip_note(n_skipped: int, why: str) -> Tuple[str, ...]:
    """``("<n> sample(s) skipped: <why>",)``, or ``()`` when nothing was skipped."""
    return (f"{n_skipped} sample(s) skipped: {why}",) if n_skipped else ()
