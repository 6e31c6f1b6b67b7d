"""The development protocol of the routing design (issue "APE that wins out of distribution").

Designs and defaults are chosen here, on development shifts only — never on the reported
``urban`` ↔ ``highway`` table or real data: train on ``synthetic:urban`` (scenario seeds 100+,
disjoint from the reported runs' seeds 0-2), test in distribution on its held-out split and
zero-shot on ``urban_lht``, ``arterial``, ``stopgo``, ``junction`` and ``noisy``
(``docs/synthetic.md``); with ``--train arterial`` the source is the fast ``arterial`` domain
and the targets are the other (slower, urban-like) development domains — "trained fast, tested
slow"; with ``--train rural`` a junction-free open road and the urban-like development
domains except ``urban_lht`` — "trained on open road, tested in town". Both have the shape of
the reported highway → urban direction. Each variant runs through ``apekit bench`` (the same training path a
user gets) at the default bench sizes (``--sizes quick``: the ``--quick`` ones) over ``--seeds``.
The sizes matter: at the ``--quick`` sizes the training split holds too few endpoints for MTR's
k-means intention points (fewer than 5 per point), so MTR keeps its default fan there and is
a different model from the default bench's. The script prints, per variant and test
domain, the mean per-sample minADE_K of the deep expert, constant velocity, each APE row and
the oracle, the composed-modes row ``mix`` (the bench's ``APE (<deep>, mix)``), and a summary:
mean regret of each APE row against the best single expert (m), and its worst regret over
every test set and seed.

    python benchmarks/dev_protocol.py --seeds 100,101 --out dev-protocol.json
    python benchmarks/dev_protocol.py --train arterial --support cons,dcons --out dev-arterial.json
    python benchmarks/dev_protocol.py --train rural --support cons,knn --out dev-rural.json
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any, Dict, List

import numpy as np

from apekit.bench.config import BenchConfig
from apekit.bench.runner import run_bench
from apekit.evaluation import score
from apekit.routing.novelty import needs_bootstrap

DEV_TARGETS = ("urban_lht", "arterial", "stopgo", "junction", "noisy")
#: Training domains of the protocol: ``urban`` (the reported source), ``arterial`` (a fast
#: source: "trained fast, tested slow") and ``rural`` (a junction-free open road: "trained on
#: open road, tested in town"), so that the shape of the reported highway → urban direction is
#: developed on without touching it.
DEV_SOURCES = ("urban", "arterial", "rural")
#: Targets left out per source: from the open-road source, ``urban_lht`` (the mirror image of
#: the reported ``urban``) would make "rural → urban_lht" a near-copy of the reported
#: highway → urban shift.
EXCLUDED_TARGETS = {"rural": ("urban_lht",)}
#: Scenarios of a source domain where the bench's count would leave MTR too few training
#: endpoints for its k-means intention points (≥ 5 per point): ``rural`` has ~3.5 tracks to
#: predict per scenario, so 240 scenarios give ~300 endpoints and MTR would keep its fan;
#: 300 give ≥ 320, as the reported sources have (363-404).
SOURCE_SCENARIOS = {"rural": 300}
VARIANTS: Dict[str, Dict[str, Any]] = {
    "paper (uniform pairs, 1 update/step)": {"router_config": {"pair_weighting": "uniform"},
                                             "training": {"router_updates_per_step": 1, "router_selection": "last"}},
    "regret pairs, 1 update/step": {"router_config": {"pair_weighting": "regret"},
                                    "training": {"router_updates_per_step": 1, "router_selection": "last"}},
    "uniform pairs, 8 updates/step": {"router_config": {"pair_weighting": "uniform"},
                                      "training": {"router_updates_per_step": 8, "router_selection": "last"}},
    "regret pairs, 8 updates/step": {"router_config": {"pair_weighting": "regret"},
                                     "training": {"router_updates_per_step": 8, "router_selection": "last"}},
    "paper, router selected on val regret": {"router_config": {"pair_weighting": "uniform"},
                                             "training": {"router_updates_per_step": 1,
                                                          "router_selection": "val_regret"}},
    # The bench's own defaults, and the same with candidates ranked by the mean of minADE_K and
    # minFDE_K (``TrainingConfig.rank_metric``; the paper ranks "by minADE / minFDE").
    "defaults": {},
    "defaults, ranked by (minADE+minFDE)/2": {"training": {"rank_metric": "min_ade+min_fde"}},
    # a narrower router (the throughput issue's router overhead at batch 1; the paper's is 256)
    "defaults, router width 64": {"router_config": {"width": 64}},
    "defaults, router width 128": {"router_config": {"width": 128}},
    "defaults, router width 128, 2 updates/step": {"router_config": {"width": 128},
                                                   "training": {"router_updates_per_step": 2}},
    # a multimodal rule expert: constant velocity's six speed / yaw-rate hypotheses
    # (plugins/constvel.py SPEED_YAW_HYPOTHESES) instead of one mode, so that where the rule is
    # chosen its endpoints are hedged by its own modes (the in-distribution minFDE / miss rate)
    "defaults, rule with 6 speed/yaw hypotheses": {"expert_config": {"constvel": {"hypotheses": "speed_yaw",
                                                                                  "num_modes": 6}}},
    # a deep expert trained twice as long (the bench's 6 epochs are a compute budget, not the
    # paper's 30): a stronger in-distribution MTR should win its own domain's samples, and with
    # them the endpoints, while the support score still catches what it has not seen
    "defaults, 12 epochs": {"epochs": 12},
    # twice the source's scenarios (train, validation and test splits alike): the deep expert
    # at the bench's sizes may be short of data rather than of epochs
    "defaults, source x2 scenarios": {"source_scale": 2},
    # against the router collapsing onto the majority expert when the deep expert is strong
    # (item 14 of the README's development protocol): the regret-weighted pairs, and
    # more router updates per deep step, both at twice the source scenarios
    "defaults, source x2 scenarios, regret pairs": {"source_scale": 2, "router_config": {"pair_weighting": "regret"}},
    "defaults, source x2 scenarios, 4 updates/step": {"source_scale": 2, "training": {"router_updates_per_step": 4}},
    # the same two at the bench's own sizes (since item 17 the defaults themselves
    # take 4 updates per step, so "defaults, 4 updates/step" now repeats "defaults")
    "defaults, regret pairs": {"router_config": {"pair_weighting": "regret"}},
    "defaults, 4 updates/step": {"training": {"router_updates_per_step": 4}},
    "defaults, 2 updates/step": {"training": {"router_updates_per_step": 2}},
    "defaults, source x2 scenarios, 2 updates/step": {"source_scale": 2, "training": {"router_updates_per_step": 2}},
    # with four updates per step (the defaults since item 17), the narrower router again: the
    # throughput issue's router overhead at batch 1 and the training step's with four updates
    "defaults, source x2 scenarios, router width 128": {"source_scale": 2, "router_config": {"width": 128}},
    # since item 22 the defaults themselves take width 128 beside the small MTR (so the two
    # "router width 128" variants repeat "defaults" / "defaults, source x2 scenarios"); the
    # paper's width, to reproduce the cells before it
    "defaults, router width 256": {"router_config": {"width": 256}},
    "defaults, source x2 scenarios, router width 256": {"source_scale": 2, "router_config": {"width": 256}},
}

#: Variant keys this script reads itself (not BenchConfig fields): ``source_scale`` multiplies
#: the source domain's scenario count.
SCRIPT_KEYS = ("source_scale",)


def endpoint_metrics(data, cfg) -> Dict[str, Dict[str, float]]:
    """``{"minFDE": {row: m}, "miss_rate": {row: share}}`` of the deep expert, the rule expert
    and every routed row of one test set, scored as the bench scores its table."""
    names = {"deep": data.candidate(data.names[0]), "rule": data.candidate(data.names[-1])}
    names.update({r: data.routed(r) for r in data.choices if r != "oracle"})
    out: Dict[str, Dict[str, float]] = {"minFDE": {}, "miss_rate": {}}
    for row, (traj, probs) in names.items():
        r = score(traj, probs, data, convention=cfg.convention, k=cfg.k)
        out["minFDE"][row], out["miss_rate"][row] = float(r.minFDE), float(r.miss_rate)
    return out


def summarise(result, cfg) -> List[Dict[str, Any]]:
    """Per test domain and router: mean per-sample minADE_K of deep, rule, APE, oracle (all seeds);
    on the source's own test split also minFDE_K and miss rate (:func:`endpoint_metrics`, and the
    ``mix`` rows' from the bench's table)."""
    out = []
    for direction in [result.directions[-1]]:
        for (deep, test), data in direction.collected.items():
            ok = np.isfinite(data.min_ade).all(axis=1)
            ade = data.min_ade[ok]
            rows = np.arange(ade.shape[0])
            entry = {"test": test, "n": int(ok.sum()), "deep": float(ade[:, 0].mean()),
                     "rule": float(ade[:, -1].mean()), "oracle": float(ade.min(axis=1).mean())}
            for router, choice in data.choices.items():
                if router != "oracle":
                    entry[router] = float(ade[rows, choice[ok]].mean())
            # the composed-modes rows (`APE (<deep>, mix)` and `APE (<deep>, mix, <entry>)`, the
            # latter the rule expert where a set-level support entry falls back): the table's
            # rows, scored by the bench over the samples with a valid ground truth, as above
            mixed = [r for r in direction.rows if str(r.get("router", "")).startswith("mix") and r["test"] == test
                     and r["method"].startswith(f"APE ({deep}, mix")]
            for r in mixed:
                if r["num_samples"] != entry["n"]:
                    raise RuntimeError(f"{r['method']} row of {test!r} scored {r['num_samples']} samples, "
                                       f"the per-sample table {entry['n']}")
                entry[r["router"]] = float(r["minADE"])
            if test == direction.source:
                entry["endpoints"] = endpoint_metrics(data, cfg)
                for r in mixed:  # the composed modes' endpoints, as the bench's table rows score them
                    entry["endpoints"]["minFDE"][r["router"]] = float(r["minFDE"])
                    entry["endpoints"]["miss_rate"][r["router"]] = float(r["miss_rate"])
            out.append(entry)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="100,101")
    ap.add_argument("--train", choices=DEV_SOURCES, default="urban",
                    help="training domain; the zero-shot targets are the development domains other than it")
    ap.add_argument("--scenarios", type=int, default=40, help="scenarios per zero-shot development domain")
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS))
    ap.add_argument("--support", default="knn,kin", help="novelty scores of the support-aware rows")
    ap.add_argument("--sizes", choices=("default", "quick"), default="default",
                    help="bench sizes of the training domain (default: the default bench's)")
    ap.add_argument("--quantile", type=float, default=None,
                    help="support_quantile of the support-aware rows (default: the bench's)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    report: Dict[str, Any] = {}
    for name in args.variants:
        per_seed = []
        t0 = time.perf_counter()
        for seed in seeds:
            base = BenchConfig.quick() if args.sizes == "quick" else BenchConfig()
            tests = [f"synthetic:{t}?n={args.scenarios}&seed={seed}" for t in DEV_TARGETS
                     if t != args.train and t not in EXCLUDED_TARGETS.get(args.train, ())]
            support = [s for s in args.support.split(",") if s]
            variant = {k: v for k, v in VARIANTS[name].items() if k not in SCRIPT_KEYS}
            n_train = base.synthetic_scenarios if args.sizes == "quick" else SOURCE_SCENARIOS.get(args.train, base.synthetic_scenarios)
            n_train = int(round(n_train * VARIANTS[name].get("source_scale", 1)))
            cfg = base.replace(train=f"synthetic:{args.train}?n={n_train}&seed={seed}", test=tests,
                               routers=["learned"] + (["bootstrap"] if needs_bootstrap(support) else []), support=support,
                               seed=seed, **variant)
            if args.quantile is not None:
                cfg = cfg.replace(support_quantile=args.quantile)
            per_seed.append(summarise(run_bench(cfg, progress=False), cfg))
        merged = []
        for i, entry in enumerate(per_seed[0]):
            keys = [k for k in entry if k not in ("test", "n", "endpoints")]
            merged.append({"test": entry["test"], "n": sum(p[i]["n"] for p in per_seed),
                           **{k: float(np.mean([p[i][k] for p in per_seed])) for k in keys}})
        for i, entry in enumerate(per_seed[0]):
            if "endpoints" in entry:
                merged[i]["endpoints"] = {m: {r: float(np.mean([p[i]["endpoints"][m][r] for p in per_seed]))
                                              for r in entry["endpoints"][m]} for m in entry["endpoints"]}
        report[name] = {"seconds": round(time.perf_counter() - t0, 1), "per_test": merged, "per_seed": per_seed}
        print(f"== {name}  ({report[name]['seconds']} s, seeds {seeds}; mean per-sample minADE_K, m)")
        routers = [k for k in merged[0] if k not in ("test", "n", "deep", "rule", "oracle", "endpoints")]
        cols = ["deep", "rule", *routers, "oracle"]
        width = {c: max(12, len(c) + 2) for c in cols}
        print("test".ljust(10) + "n".rjust(8) + "".join(c.rjust(width[c]) for c in cols))
        for m in merged:
            print(m["test"].ljust(10) + f"{m['n']:8d}" + "".join(f"{m[c]:{width[c]}.3f}" for c in cols))
        for r in routers:
            regret = [m[r] - min(m["deep"], m["rule"]) for m in merged]
            worst = max(p[r] - min(p["deep"], p["rule"]) for ps in per_seed for p in ps)
            wins = sum(x <= 1e-9 for x in regret)
            print(f"  {r}: mean regret vs best single {np.mean(regret):+.3f} m; worst set×seed {worst:+.3f} m; "
                  f"≤ best single on {wins}/{len(regret)} sets")
        for i, m in enumerate(merged):
            if "endpoints" in m:
                for metric, rows in m["endpoints"].items():
                    print(f"  in distribution ({m['test']}) {metric}: "
                          + ", ".join(f"{r} {v:.3f}" for r, v in rows.items())
                          + "; per seed " + ", ".join(f"{r} " + "/".join(
                              f"{ps[i]['endpoints'][metric][r]:.3f}" for ps in per_seed)
                              for r in rows))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
