"""Several seeds of ``apekit bench``: mean ± std per table cell and, for each APE row, a
paired bootstrap 95% interval of (APE − best single expert) per-sample minADE_K.

Pairing: within one seed, APE and the best single expert (the one with the lower mean
per-sample minADE_K on that test set, that seed) are scored on the same samples; the interval
resamples samples with replacement within every seed (``n_boot`` times, seeded) and averages
the per-seed mean differences. Negative = APE better. The interval "contains 0" when APE is
not distinguishable from the best single expert at this sample size.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from apekit.evaluation import Collected
from apekit.routing.set_fallback import DEFAULT_MAX_SHARE

METRICS = ("mAP", "minADE", "minFDE", "miss_rate", "brier_minFDE", "gap_closed_minADE")


def per_sample_difference(data: Collected, router: str, *, k: Optional[int] = None,
                          max_share: float = DEFAULT_MAX_SHARE) -> np.ndarray:
    """``[N]`` per-sample minADE_K (metres) of output ``router`` (a router's routed prediction,
    or a composed ``mix`` / ``mix+<entry>``: :meth:`~apekit.evaluation.Collected.output`) minus
    the best single expert's, valid samples only."""
    ade = data.min_ade
    routed = data.per_sample_min_ade(router, k=k, max_share=max_share)
    ok = np.isfinite(ade).all(axis=1) & np.isfinite(routed)
    ade = ade[ok]
    best = int(np.argmin(ade.mean(axis=0)))
    return routed[ok] - ade[:, best]


def paired_interval(diffs: Sequence[np.ndarray], *, n_boot: int = 2000, seed: int = 0) -> Tuple[float, float, float]:
    """``(mean, low, high)``: the mean over seeds of the per-seed mean difference and its
    stratified bootstrap 95% interval."""
    diffs = [np.asarray(d, dtype=np.float64) for d in diffs if len(d)]
    if not diffs:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    boots = np.zeros(n_boot)
    for d in diffs:
        idx = rng.integers(0, len(d), size=(n_boot, len(d)))
        boots += d[idx].mean(axis=1)
    boots /= len(diffs)
    mean = float(np.mean([d.mean() for d in diffs]))
    return mean, float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))


def aggregate_rows(per_seed: Sequence[List[Dict[str, Any]]]) -> List[Dict[str, Any]]:
    """One row per (method, test, train) in first-seed order: each metric's mean and, as
    ``<metric>_std``, its standard deviation over seeds (population, ddof 0); ``seeds`` = count."""
    order: List[Tuple[str, str, str]] = []
    groups: Dict[Tuple[str, str, str], List[Dict[str, Any]]] = {}
    for rows in per_seed:
        for r in rows:
            key = (r["method"], r["test"], r["train"])
            if key not in groups:
                order.append(key)
                groups[key] = []
            groups[key].append(r)
    out = []
    for key in order:
        rs = groups[key]
        row: Dict[str, Any] = {k: v for k, v in rs[0].items() if k not in METRICS}
        for m in METRICS:
            if not any(m in r for r in rs):
                continue  # e.g. "gap closed" of a single expert's row
            vals = [r.get(m) for r in rs if r.get(m) is not None]
            if vals:
                row[m] = float(np.mean(vals))
                row[f"{m}_std"] = float(np.std(vals))
            else:
                row[m] = None
        row["seeds"] = len(rs)
        out.append(row)
    return out
