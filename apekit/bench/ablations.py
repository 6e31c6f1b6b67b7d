"""The paper's two ablations, computed from one evaluation pass (no retraining).

- :func:`ood_mix_curve`: Perf Gain of APE over its deep expert as the share of
  out-of-distribution samples in the test set goes from 0 to 100% (the paper's Fig. 4, left).
  Each point draws a test set of ``n`` samples (the smaller of the two pools), ``share·n`` from
  the OOD pool and the rest from the in-distribution pool, without replacement, ``repeats``
  times with a seeded generator; the curve is the mean (and standard deviation) over repeats.
- :func:`horizon_curve`: Perf Gain vs prediction horizon ``h = 1..F`` steps (Fig. 4, right):
  both predictions truncated to their first ``h`` steps. The router's decisions are the ones
  made for the full horizon (APE routes once per sample).

Perf Gain = 100 · (1 − metric(APE) / metric(deep expert)), per :func:`apekit.metrics.perf_gain`;
metrics are per-sample minADE_K / minFDE_K (best mode per sample, UniTraj's convention) averaged
over the samples.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence

import numpy as np

from apekit.evaluation import Collected
from apekit.metrics.displacement import min_ade, min_fde


def _per_sample_errors(traj: np.ndarray, data: Collected) -> np.ndarray:
    """``[N, K, F]`` L2 errors (metres) against the ground truth."""
    return np.linalg.norm(traj - data.gt[:, None], axis=-1)


def _gain(proposed: float, baseline: float) -> float:
    return float(100.0 * (1.0 - proposed / baseline)) if baseline > 0 else float("nan")


def _routed_and_deep(data: Collected, router: str, deep: str):
    routed, _ = data.routed(router)
    deep_traj, _ = data.candidate(deep)
    return routed, deep_traj


def ood_mix_curve(id_data: Collected, ood_data: Collected, *, router: str, deep: str,
                  shares: Sequence[float] = tuple(np.linspace(0.0, 1.0, 11)), n: Optional[int] = None,
                  repeats: int = 5, seed: int = 0) -> List[Dict[str, float]]:
    """Rows ``{ood_share, gain_minADE, gain_minFDE, gain_minADE_std, gain_minFDE_std, n}``."""
    per = {}
    for key, data in (("id", id_data), ("ood", ood_data)):
        routed, deep_traj = _routed_and_deep(data, router, deep)
        ra, rf = min_ade(routed, data.gt, data.gt_valid), min_fde(routed, data.gt, data.gt_valid)
        da, df = min_ade(deep_traj, data.gt, data.gt_valid), min_fde(deep_traj, data.gt, data.gt_valid)
        ok = np.isfinite(ra) & np.isfinite(rf) & np.isfinite(da) & np.isfinite(df)
        per[key] = np.stack([ra[ok], rf[ok], da[ok], df[ok]], axis=1)  # [n, 4]
    size = int(n or min(len(per["id"]), len(per["ood"])))
    if size < 1:
        raise ValueError("ood_mix_curve needs samples in both pools")
    rng = np.random.default_rng(seed)
    rows = []
    for share in shares:
        n_ood = int(round(share * size))
        n_id = size - n_ood
        gains = []
        for _ in range(repeats):
            pick_ood = per["ood"][rng.choice(len(per["ood"]), n_ood, replace=n_ood > len(per["ood"]))]
            pick_id = per["id"][rng.choice(len(per["id"]), n_id, replace=n_id > len(per["id"]))]
            m = np.concatenate([pick_id, pick_ood], axis=0).mean(axis=0)
            gains.append((_gain(m[0], m[2]), _gain(m[1], m[3])))
        g = np.asarray(gains)
        rows.append({"ood_share": float(share), "gain_minADE": float(g[:, 0].mean()), "gain_minFDE": float(g[:, 1].mean()),
                     "gain_minADE_std": float(g[:, 0].std()), "gain_minFDE_std": float(g[:, 1].std()), "n": size})
    return rows


def horizon_curve(data: Collected, *, router: str, deep: str, steps: Optional[Sequence[int]] = None) -> List[Dict[str, float]]:
    """Rows ``{horizon_steps, horizon_s, gain_minADE, gain_minFDE, n}`` for ``h`` in ``steps``
    (default every step 1..F), vectorised over samples and horizons."""
    routed, deep_traj = _routed_and_deep(data, router, deep)
    F = data.gt.shape[1]
    steps = list(range(1, F + 1)) if steps is None else [int(h) for h in steps]
    valid = data.gt_valid.astype(np.float64)  # [N, F]
    out = {}
    for key, traj in (("routed", routed), ("deep", deep_traj)):
        err = _per_sample_errors(traj, data) * valid[:, None]  # [N, K, F]
        csum = np.cumsum(err, axis=2)
        ccount = np.cumsum(valid, axis=1)  # [N, F]
        idx = np.asarray(steps) - 1
        ade = csum[:, :, idx] / np.maximum(ccount[:, None, idx], 1.0)  # [N, K, H]
        fde = err[:, :, idx]
        out[key] = (ade.min(axis=1), fde.min(axis=1))  # [N, H]
    rows = []
    for j, h in enumerate(steps):
        ok_ade = ccount[:, h - 1] > 0
        ok_fde = data.gt_valid[:, h - 1]
        rows.append({
            "horizon_steps": h, "horizon_s": round(h * data.dt_s, 3),
            "gain_minADE": _gain(out["routed"][0][ok_ade, j].mean(), out["deep"][0][ok_ade, j].mean()) if ok_ade.any() else None,
            "gain_minFDE": _gain(out["routed"][1][ok_fde, j].mean(), out["deep"][1][ok_fde, j].mean()) if ok_fde.any() else None,
            "n": int(ok_fde.sum()),
        })
    return rows


def plot_curve(rows: List[Dict[str, float]], x: str, ys: Sequence[str], path: str, *, title: str, xlabel: str) -> str:
    """A line plot of ``ys`` against ``x`` (Perf Gain in %), saved as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=120)
    xs = [r[x] for r in rows]
    for y in ys:
        vals = [np.nan if r[y] is None else r[y] for r in rows]
        ax.plot(xs, vals, marker="o" if len(xs) <= 20 else None, label=y.replace("gain_", "Perf Gain "))
        std = y + "_std"
        if std in rows[0]:
            lo = [v - r[std] for v, r in zip(vals, rows)]
            hi = [v + r[std] for v, r in zip(vals, rows)]
            ax.fill_between(xs, lo, hi, alpha=0.2)
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("Perf Gain over the deep expert (%)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
