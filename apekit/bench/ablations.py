"""The paper's two ablations, computed from one evaluation pass (no retraining).

- :func:`ood_mix_curve`: Perf Gain of APE over its deep expert as the share of
  out-of-distribution samples in the test set goes from 0 to 100% (the paper's Fig. 4, left).
  Each point draws a test set of ``n`` samples (the smaller of the two pools), ``share·n`` from
  the OOD pool and the rest from the in-distribution pool, without replacement, ``repeats``
  times with a seeded generator; the curve is the mean (and standard deviation) over repeats.
- :func:`horizon_curve`: Perf Gain vs prediction horizon ``h = 1..F`` steps (Fig. 4, right):
  both predictions and the ground truth cut to their first ``h`` steps, with the three minADEs
  the gain comes from. The router's decisions are the ones made for the full horizon (APE
  routes once per sample).

With several seeds (``apekit ablate --seeds``) each seed's curve is computed from its own
training and :func:`across_seeds` reports, per point, the mean over seeds and their standard
deviation (``*_std``), the samples summed.

Perf Gain is :func:`apekit.metrics.perf_gain` of the mean per-sample minADE_K / minFDE_K
(:func:`apekit.metrics.min_ade` / :func:`~apekit.metrics.min_fde`: UniTraj's convention, FDE at
the last valid step) over the samples where both are defined.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence

import numpy as np

from apekit.evaluation import Collected
from apekit.metrics import min_ade, min_ade_fde_at_horizons, min_fde, perf_gain
from apekit.routing.output_mode import parse_output
from apekit.routing.set_fallback import DEFAULT_MAX_SHARE


def _gains(proposed: np.ndarray, baseline: np.ndarray) -> np.ndarray:
    """:func:`perf_gain` element-wise, NaN where it is undefined (a zero or NaN baseline)."""
    p, b = np.asarray(proposed, np.float64), np.asarray(baseline, np.float64)
    out = np.full(np.broadcast(p, b).shape, np.nan)
    ok = np.isfinite(p) & np.isfinite(b) & (b != 0)
    if ok.any():
        out[ok] = perf_gain(np.broadcast_to(p, out.shape)[ok], np.broadcast_to(b, out.shape)[ok])
    return out


def _routed_and_deep(data: Collected, router: str, deep: str, max_share: float = DEFAULT_MAX_SHARE):
    routed, _ = data.output(router, max_share=max_share)
    deep_traj, _ = data.candidate(deep)
    return routed, deep_traj


def _per_sample(data: Collected, router: str, deep: str) -> np.ndarray:
    """``[n, 4]`` (routed minADE, routed minFDE, deep minADE, deep minFDE) of the samples with
    a valid ground-truth step; for a set-level output (``learned+<novelty>@set`` / ``@set-only``,
    ``mix+<novelty>@set`` / ``@set-only``: :mod:`apekit.routing.output_mode`) ``[n, 7]``: the
    two of what it outputs on a set that does not fall back (``learned+<novelty>`` or
    ``learned``; ``mix+<novelty>`` or ``mix``), the deep expert's two, the rule expert's two and
    the outside-the-support flag (the set-level choice depends on the drawn set)."""
    spec = parse_output(router)
    entry = spec.support
    at_set = entry is not None and entry.at_set
    routed, deep_traj = _routed_and_deep(data, spec.inside.name if at_set else router, deep)
    trajs = (routed, deep_traj) + ((data.trajectories[:, -1],) if at_set else ())
    cols = [f(t, data.gt, data.gt_valid) for t in trajs for f in (min_ade, min_fde)]
    if at_set:
        cols.append(data.outside_support[entry.support_row].astype(np.float64))
    m = np.stack(cols, axis=1)
    return m[np.isfinite(m).all(axis=1)]


def ood_mix_curve(id_data: Collected, ood_data: Collected, *, router: str, deep: str,
                  shares: Sequence[float] = tuple(np.linspace(0.0, 1.0, 11)), n: Optional[int] = None,
                  repeats: int = 5, seed: int = 0, max_share: float = DEFAULT_MAX_SHARE) -> List[Dict[str, float]]:
    """Rows ``{ood_share, gain_minADE, gain_minFDE, gain_minADE_std, gain_minFDE_std, n}``.
    A set-level router (``<router>@set`` / ``@set-only``) decides on each drawn test set: all of
    it to the rule expert when more than ``max_share`` of it is outside the support."""
    per = {"id": _per_sample(id_data, router, deep), "ood": _per_sample(ood_data, router, deep)}
    size = int(n or min(len(per["id"]), len(per["ood"])))
    if size < 1:
        raise ValueError("ood_mix_curve needs samples in both pools")
    rng = np.random.default_rng(seed)
    rows = []
    for share in shares:
        n_ood = int(round(share * size))
        n_id = size - n_ood
        means = []
        for _ in range(repeats):
            pick_ood = per["ood"][rng.choice(len(per["ood"]), n_ood, replace=n_ood > len(per["ood"]))]
            pick_id = per["id"][rng.choice(len(per["id"]), n_id, replace=n_id > len(per["id"]))]
            drawn = np.concatenate([pick_id, pick_ood], axis=0)
            if drawn.shape[1] == 7:  # set-level: the routed columns of this set
                fall_back = drawn.shape[0] > 0 and drawn[:, 6].mean() > max_share
                drawn = drawn[:, [4, 5, 2, 3]] if fall_back else drawn[:, :4]
            means.append(drawn.mean(axis=0))
        m = np.asarray(means)  # [repeats, 4]
        g = _gains(m[:, :2], m[:, 2:])  # [repeats, (minADE, minFDE)]
        rows.append({"ood_share": float(share), "gain_minADE": float(g[:, 0].mean()), "gain_minFDE": float(g[:, 1].mean()),
                     "gain_minADE_std": float(g[:, 0].std()), "gain_minFDE_std": float(g[:, 1].std()), "n": size})
    return rows


def horizon_curve(data: Collected, *, router: str, deep: str, steps: Optional[Sequence[int]] = None,
                  max_share: float = DEFAULT_MAX_SHARE) -> List[Dict[str, float]]:
    """Rows ``{horizon_steps, horizon_s, gain_minADE, gain_minFDE, ape_minADE, deep_minADE,
    rule_minADE, n}`` for ``h`` in ``steps`` (default every step 1..F): the gains, and the mean
    minADE_K (m) over the first ``h`` steps of the routed prediction, the deep expert and the
    rule expert (the last candidate) that they come from. ``n`` counts the samples with a valid
    step among the first ``h`` (values None where there is none; gains None where the deep
    expert's error is 0). ``router``: any output name (:meth:`~apekit.evaluation.Collected.output`;
    a set-level one decides on the whole of ``data`` with ``max_share``)."""
    routed, deep_traj = _routed_and_deep(data, router, deep, max_share)
    F = data.gt.shape[1]
    steps = list(range(1, F + 1)) if steps is None else [int(h) for h in steps]
    r_ade, r_fde = min_ade_fde_at_horizons(routed, data.gt, data.gt_valid, steps)  # [N, H]
    d_ade, d_fde = min_ade_fde_at_horizons(deep_traj, data.gt, data.gt_valid, steps)
    rule_ade, _ = min_ade_fde_at_horizons(data.trajectories[:, -1], data.gt, data.gt_valid, steps)
    ok = np.isfinite(r_ade) & np.isfinite(d_ade)  # same samples for FDE: a valid step <= h
    n = ok.sum(axis=0)

    def mean(v: np.ndarray) -> np.ndarray:
        return np.where(n > 0, np.where(ok, v, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)

    g_ade, g_fde = _gains(mean(r_ade), mean(d_ade)), _gains(mean(r_fde), mean(d_fde))
    means = {"ape_minADE": mean(r_ade), "deep_minADE": mean(d_ade), "rule_minADE": mean(rule_ade)}
    as_row = lambda g: float(g) if np.isfinite(g) else None  # noqa: E731
    return [{"horizon_steps": h, "horizon_s": round(h * data.dt_s, 3), "gain_minADE": as_row(g_ade[j]),
             "gain_minFDE": as_row(g_fde[j]), **{k: as_row(v[j]) for k, v in means.items()}, "n": int(n[j])}
            for j, h in enumerate(steps)]


#: Per-point values :func:`across_seeds` averages (the others are the point's coordinates).
AVERAGED = ("gain_minADE", "gain_minFDE", "ape_minADE", "deep_minADE", "rule_minADE")


def across_seeds(curves: Sequence[List[Dict[str, float]]], x: str) -> List[Dict[str, float]]:
    """One curve from one per seed (same points, same order): each :data:`AVERAGED` value the
    mean over seeds and ``<value>_std`` their standard deviation (population; 0 for one seed),
    ``n`` summed, ``seeds`` the count. A single curve is returned as it is."""
    if len(curves) == 1:
        return list(curves[0])
    out = []
    for points in zip(*curves):
        if len({p[x] for p in points}) != 1:
            raise ValueError(f"across_seeds: the curves disagree on {x}: {[p[x] for p in points]}")
        row = {k: v for k, v in points[0].items() if k not in AVERAGED and k != "n"}
        for y in (k for k in AVERAGED if k in points[0]):
            vals = np.array([np.nan if p[y] is None else p[y] for p in points], np.float64)
            ok = np.isfinite(vals)
            row[y] = float(vals[ok].mean()) if ok.any() else None
            row[y + "_std"] = float(vals[ok].std()) if ok.any() else None
        row["n"] = int(sum(p["n"] for p in points))
        row["seeds"] = len(points)
        out.append(row)
    return out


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
            sd = [np.nan if r[std] is None else r[std] for r in rows]
            lo = [v - e for v, e in zip(vals, sd)]
            hi = [v + e for v, e in zip(vals, sd)]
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
