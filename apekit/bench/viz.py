"""Pictures of routed predictions over the map (the paper's Fig. 3).

:func:`draw_cases` runs a trained APE over a test set, picks samples where the deep expert is
the better candidate and samples where a rule expert is (by minADE_K against the ground
truth), and draws each in the centre-agent frame: map polylines, the other agents' histories,
the centre agent's history, the ground-truth future, every candidate's modes (line width by
probability) and which candidate the router chose.
"""

from __future__ import annotations

import numpy as np
import torch

from apekit.data.dataset import SampleDataset
from apekit.data.map_encoding import with_dense_map
from apekit.devices import module_device, move_batch
from apekit.metrics.inputs import to_numpy
from apekit.routing.ensemble import APE
from apekit.routing.ranking import candidate_min_ade, ground_truth, oracle_choice

COLOURS = ("tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink")


def _pick(ape: APE, ds: SampleDataset, per_kind: int, max_batches: int = 20):
    """Samples where the deep expert wins and where a rule expert wins (first found)."""
    picks = {"deep": [], "rule": []}
    loader = ds.loader(batch_size=64, shuffle=True, seed=0)
    device = module_device(ape)
    for i, batch in enumerate(loader):
        if i >= max_batches or all(len(v) >= per_kind for v in picks.values()):
            break
        batch = move_batch(batch, device)
        out = ape.predict(batch)
        gt, valid = ground_truth(batch)
        ade = candidate_min_ade(out.candidates, gt.to(out.candidates.trajectories.dtype), valid)
        best = oracle_choice(ade)
        margin = (ade[:, 0] - ade[:, 1:].min(dim=1).values).abs()
        for b in torch.argsort(margin, descending=True).tolist():
            kind = "deep" if int(best[b]) == 0 else "rule"
            if len(picks[kind]) < per_kind and bool(valid[b].any()):
                picks[kind].append((batch, out, ade, b))
    return picks


def _draw_one(ax, batch, out, ade, b: int) -> None:
    d = with_dense_map(batch)["input_dict"]
    mp, mm = to_numpy(d["map_polylines"][b]), to_numpy(d["map_polylines_mask"][b])
    types = mp[..., 9:].argmax(-1)
    for r in range(mp.shape[0]):
        pts = mp[r][mm[r]]
        if len(pts) < 2:
            continue
        lane = types[r][mm[r]][0] <= 3
        ax.plot(pts[:, 0], pts[:, 1], color="0.8" if lane else "0.6", lw=0.6 if lane else 0.4, zorder=1)
    obj, om = to_numpy(d["obj_trajs"][b]), to_numpy(d["obj_trajs_mask"][b])
    for a in range(1, obj.shape[0]):
        h = obj[a][om[a]]
        if len(h):
            ax.plot(h[:, 0], h[:, 1], color="0.45", lw=0.8, zorder=2)
            ax.scatter(h[-1:, 0], h[-1:, 1], s=6, color="0.45", zorder=2)
    h = obj[0][om[0]]
    ax.plot(h[:, 0], h[:, 1], color="black", lw=1.6, zorder=4, label="history")
    gt = to_numpy(d["center_gt_trajs"][b, :, :2])[to_numpy(d["center_gt_trajs_mask"][b])]
    ax.plot(gt[:, 0], gt[:, 1], color="tab:green", lw=2.0, zorder=5, label="ground truth")
    cands = out.candidates
    choice = int(out.choice[b])
    for e, name in enumerate(cands.names):
        tr = to_numpy(cands.trajectories[b, e])
        pr = to_numpy(cands.probabilities[b, e])
        for k in range(tr.shape[0]):
            if pr[k] <= 0:
                continue
            ax.plot(tr[k, :, 0], tr[k, :, 1], color=COLOURS[e % len(COLOURS)], lw=0.6 + 2.5 * float(pr[k]),
                    alpha=0.9 if e == choice else 0.45, ls="-" if e == choice else "--", zorder=3,
                    label=f"{name}{' (routed)' if e == choice else ''}" if k == int(pr.argmax()) else None)
    allpts = np.concatenate([gt, h[:, :2], to_numpy(cands.trajectories[b].reshape(-1, 2))], axis=0)
    lo, hi = allpts.min(axis=0) - 10, allpts.max(axis=0) + 10
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    errs = ", ".join(f"{n} {float(ade[b, e]):.2f} m" for e, n in enumerate(cands.names))
    ax.set_title(f"{d['scenario_id'][b]}: minADE {errs}", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.legend(fontsize=5, loc="best")


def draw_cases(ape: APE, ds: SampleDataset, path: str, *, per_kind: int = 3, title: str = "") -> str:
    """Save a grid (row 1: deep expert better; row 2: rule expert better) as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = _pick(ape, ds, per_kind)
    fig, axes = plt.subplots(2, per_kind, figsize=(4.2 * per_kind, 8.2), dpi=120, squeeze=False)
    for row, kind in enumerate(("deep", "rule")):
        for col in range(per_kind):
            ax = axes[row][col]
            if col < len(picks[kind]):
                _draw_one(ax, *picks[kind][col])
            else:
                ax.axis("off")
        axes[row][0].set_ylabel(f"{'deep expert' if kind == 'deep' else 'rule expert'} better\n y (m)", fontsize=8)
    fig.suptitle(title or "APE routed predictions (centre-agent frame, metres)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
