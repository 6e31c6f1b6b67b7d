"""``apekit bench``: the paper's cross-dataset table (Table I) on the user's data or the
embedded synthetic domains.

For each direction (a source domain): every deep expert is trained on the source's training
split with the learned router concurrently (Algorithm 1, through :func:`apekit.training.fit_ape`, the path a user trains on);
the bootstrap router's extra members are trained likewise without a router and its threshold is
calibrated on the source's validation split. Every domain's held-out *test* split is then
evaluated: the source's in distribution, the others zero-shot. Each domain is split by
scenario (``val_fraction`` / ``test_fraction``) with the run's seed.
"""

from __future__ import annotations

import platform
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from apekit.bench.config import BenchConfig
from apekit.bench.seeds import aggregate_rows, paired_interval, per_sample_difference
from apekit.data.cache_build import load_or_build
from apekit.data.config import BuilderConfig, builder_config
from apekit.data.dataset import SampleDataset
from apekit.data.geometry import BatchGeometry
from apekit.routing.ensemble import APE
from apekit.routing.novelty import needs_bootstrap, support_aware
from apekit.routing.output_mode import MIX
from apekit.routing.set_fallback import SupportEntry, set_fallback, split_support
from apekit.evaluation import Collected, collect, score
from apekit.interfaces import DeepExpert
from apekit.registry import create_expert, create_router
from apekit.routing.diagnostics import prediction_gap_closed, routing_diagnostics


@dataclass
class Domain:
    """One dataset split by scenario into train / val / test sample datasets."""

    name: str
    source: str
    train: SampleDataset
    val: SampleDataset
    test: SampleDataset
    all: Optional[SampleDataset] = None

    def __post_init__(self) -> None:
        if self.all is None:
            self.all = self.test


@dataclass
class DirectionResult:
    """One training direction: table rows, routing diagnostics, the trained ensembles and the
    per-sample evaluation arrays (keyed by ``(deep expert, test domain)``) for ablations/pictures."""

    source: str
    rows: List[Dict[str, Any]]
    diagnostics: List[Dict[str, Any]]
    apes: Dict[str, APE] = field(default_factory=dict)
    collected: Dict[Tuple[str, str], Collected] = field(default_factory=dict)
    test_sets: Dict[str, SampleDataset] = field(default_factory=dict)


@dataclass
class BenchResult:
    """Rows of the table plus what produced them."""

    rows: List[Dict[str, Any]]
    config: Dict[str, Any]
    meta: Dict[str, Any] = field(default_factory=dict)
    diagnostics: List[Dict[str, Any]] = field(default_factory=list)
    directions: List[DirectionResult] = field(default_factory=list)
    per_seed: List[List[Dict[str, Any]]] = field(default_factory=list)
    #: Every seed's directions, in seed order (``directions`` is the last seed's).
    seed_directions: List[List[DirectionResult]] = field(default_factory=list)


def _progress(it, total, desc, enabled=True):
    if not enabled:
        return it
    from tqdm.auto import tqdm

    return tqdm(it, total=total, desc=desc, leave=False, unit="batch")


def domain_name(source) -> str:
    """A short name of a source (``urban`` for ``synthetic:urban?n=8``, the last path part
    otherwise); several sources (a list) are joined with ``+``."""
    if not isinstance(source, str):
        return "+".join(domain_name(s) for s in source)
    if source.startswith("synthetic:"):
        return source.split(":", 1)[1].split("?", 1)[0]
    return source.rstrip("/").split("/")[-1]


def split_domain(source, builder: BuilderConfig, cfg: BenchConfig, *, progress: bool = True) -> Domain:
    """Build (or open from cache) a source's samples (one source string, or a list read as one
    data set) and split them by scenario."""
    store = load_or_build(source, builder, workers=cfg.workers, progress=progress)
    if len(store) == 0:
        raise ValueError(f"source {source} yields no sample with builder preset {cfg.builder_preset}")
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(store.num_scenes)
    val_fraction, test_fraction = cfg.split_fractions(source)
    n_test = max(1, int(round(test_fraction * store.num_scenes)))
    n_val = max(1, int(round(val_fraction * store.num_scenes))) if store.num_scenes > 2 else 0
    test_s, val_s = order[:n_test], order[n_test : n_test + n_val]
    train_s = order[n_test + n_val :]
    if train_s.size == 0:
        train_s = order[n_test:]
    mask = lambda scenes: np.isin(np.arange(store.num_scenes), scenes)  # noqa: E731
    full = SampleDataset(store)
    sub = lambda scenes: full.subset(store.subset_scenes(mask(scenes)))  # noqa: E731
    return Domain(domain_name(source), source, sub(train_s), sub(val_s if val_s.size else test_s), sub(test_s), full)


def _expert_kwargs(name: str, builder: BuilderConfig, cfg: BenchConfig) -> Dict[str, Any]:
    """Factory keywords: the batch geometry of the builder preset, then ``cfg.expert_config``."""
    return {"geometry": BatchGeometry.from_builder(builder), **cfg.expert_config.get(name, {})}


def make_expert(name: str, builder: BuilderConfig, cfg: BenchConfig, seed: int):
    """A registered expert with the builder's geometry and ``cfg.expert_config[name]``,
    initialised after ``torch.manual_seed(seed)``."""
    torch.manual_seed(seed)
    return create_expert(name, **_expert_kwargs(name, builder, cfg))


_make_expert = make_expert  # the name benchmarks/ scripts import


def split_experts(names: Sequence[str], builder: BuilderConfig, cfg: BenchConfig) -> Tuple[List[str], List[str]]:
    """``(deep, rule)`` expert names, each in the given order."""
    deep = [n for n in names if isinstance(make_expert(n, builder, cfg, 0), DeepExpert)]
    return deep, [n for n in names if n not in deep]


def make_ape(deep_names: Sequence[str], rule_names: Sequence[str], builder: BuilderConfig, cfg: BenchConfig,
             seed: int, *, router: str = "learned") -> APE:
    """The ensemble ``apekit bench`` and ``apekit train`` train: deep expert i initialised with
    ``seed + i``, the rule experts with ``seed``, then the router (``learned``: on the first deep
    expert's encoder over all candidates, ``cfg.router_config`` added; any other registered
    router from ``cfg.router_config`` alone)."""
    deeps = [make_expert(n, builder, cfg, seed + i) for i, n in enumerate(deep_names)]
    rules = [make_expert(r, builder, cfg, seed) for r in rule_names]
    if router == "learned":
        if not deeps:
            raise ValueError("the learned router needs a deep expert (its encoder's features)")
        made = create_router("learned", embedding_dim=deeps[0].embedding_dim, future_len=builder.future_len,
                             num_modes=max(cfg.k, 1), num_experts=len(deeps) + len(rules), **cfg.router_config)
    else:
        made = create_router(router, **cfg.router_config)
    return APE(deeps + rules, made)


def _batches(ds: SampleDataset, batch_size: int, *, shuffle: bool = False, seed: int = 0):
    yield from ds.loader(batch_size=batch_size, shuffle=shuffle, seed=seed)


def train_ape(ape: APE, domain: Domain, cfg: BenchConfig, *, seed: int, desc: str, progress: bool = True,
              out_dir: Optional[Path] = None, validate: bool = False, **fit_options: Any) -> List[Dict[str, float]]:
    """Algorithm 1 for ``cfg.epochs`` epochs on the domain's training split, through
    :func:`apekit.training.fit_ape` (Lightning) with ``cfg.training`` seeded by ``seed``: the
    same training a user runs. Checkpoints go to ``out_dir`` (a temporary directory if None).
    ``validate``: validate on the domain's validation split after every epoch (also done when
    the router is selected on it). ``fit_options`` override the bench's ``fit_ape`` keywords
    (``resume``, ``devices``, ``logger``, ...: ``apekit train`` sets them).
    Returns the per-epoch training history."""
    from apekit.training import fit_ape

    config = cfg.training.replace(seed=seed)
    limit = {"limit_train_batches": cfg.max_train_batches} if cfg.max_train_batches else {}
    with tempfile.TemporaryDirectory(prefix="apekit-bench-") as tmp:
        target = Path(out_dir) if out_dir is not None else Path(tmp)
        if progress:
            print(desc, flush=True)
        # validation each epoch (it costs a pass) when asked or when the router is selected on it
        val = domain.val if (validate or config.router_selection != "last") and len(domain.val) else None
        options: Dict[str, Any] = dict(resume=False, enable_progress_bar=progress, logger=out_dir is not None,
                                       save_epoch_files=False, accelerator=cfg.accelerator, trainer_kwargs=limit)
        options.update(fit_options)
        module = fit_ape(ape, domain.train, val, config=config, max_epochs=cfg.epochs, batch_size=cfg.batch_size,
                         out_dir=target, **options)
    ape.eval()
    return module.history


def _metrics_row(method: str, test: str, train: str, pred, probs, data: Collected, cfg: BenchConfig) -> Dict[str, Any]:
    r = score(pred, probs, data, convention=cfg.convention, k=cfg.k)
    return {"method": method, "test": test, "train": train, "mAP": r.mAP, "minADE": r.minADE, "minFDE": r.minFDE,
            "miss_rate": r.miss_rate, "brier_minFDE": r.brier_minFDE, "convention": r.convention,
            "num_samples": r.num_samples}


def run_direction(source: Domain, targets: Sequence[Domain], builder: BuilderConfig, cfg: BenchConfig,
                  *, progress: bool = True, out_dir: Optional[Path] = None) -> DirectionResult:
    """Train on ``source``; evaluate on its test split (in distribution) and on *all* samples of
    every other domain (zero-shot)."""
    deep_names, rule_names = split_experts(cfg.experts, builder, cfg)
    if not deep_names or not rule_names:
        raise ValueError(f"bench needs at least one deep and one rule expert, got {list(cfg.experts)}")
    tests = [source] + [t for t in targets if t.name != source.name]
    result = DirectionResult(source.name, [], [], test_sets={t.name: scored_split(t, source.name) for t in tests})
    for d_i, deep_name in enumerate(deep_names):
        seed = cfg.seed + 101 * d_i
        ape = make_ape([deep_name], rule_names, builder, cfg, seed)
        deep, rules = ape.deep_experts[0], list(ape.rule_experts)
        train_dir = None if out_dir is None else Path(out_dir) / f"train-{deep_name}-{source.name}"
        train_ape(ape, source, cfg, seed=seed, desc=f"train {deep_name}+router on {source.name}", progress=progress,
                  out_dir=train_dir)
        bootstrap = (_bootstrap_router(deep, deep_name, rules, source, builder, cfg, seed, progress)
                     if "bootstrap" in cfg.routers or needs_bootstrap(cfg.support) else None)
        routers = build_routers(ape, source, cfg, bootstrap)
        result.apes[deep_name] = ape
        evaluate_tests(result, ape, deep_name, rule_names, routers, cfg, with_rules=d_i == 0)
    if len(deep_names) > 1 and "learned" in cfg.routers:
        _run_all_deep(source, tests, deep_names, rule_names, builder, cfg, result, progress)
    return result


def scored_split(domain: Domain, source_name: str) -> SampleDataset:
    """What is scored of a domain: the held-out test split of the training source (named
    ``source_name``); every sample of a zero-shot domain."""
    return domain.test if domain.name == source_name else domain.all


def evaluate_tests(result: DirectionResult, ape: APE, deep_name: str, rule_names: Sequence[str],
                   routers: Dict[str, Any], cfg: BenchConfig, *, with_rules: bool = True,
                   batch_size: int = 64) -> None:
    """Score ``ape`` and ``routers`` on every set of ``result.test_sets`` (one :func:`collect`
    pass each) and add the table rows and routing diagnostics to ``result``: what ``apekit
    bench`` and ``apekit eval`` print. ``rule_names``: the experts reported beside the deep one."""
    set_rows = {e.row: e for e in set_fallback_rows(cfg) if e.support_row in routers and e.choice_row in routers}
    names = []  # row order: each set-level row after the support row whose flags it reads
    for r in routers:
        names.append(r)
        names.extend(row for row, e in set_rows.items() if e.support_row == r)
    for name, dataset in result.test_sets.items():
        data = collect(ape, _batches(dataset, batch_size), routers=routers)
        for row, e in set_rows.items():
            data.choices[row] = set_fallback(data.choices[e.choice_row], data.outside_support[e.support_row],
                                             rule_index=len(data.names) - 1, max_share=cfg.set_fallback_share)
            data.scores[row] = data.scores[e.choice_row]
        result.collected[(deep_name, name)] = data
        _add_rows(result, data, deep_name, rule_names, name, result.source, cfg, names, with_rules=with_rules)


def set_fallback_rows(cfg: BenchConfig) -> List[SupportEntry]:
    """The set-level support entries of ``cfg.support`` (``cons@set``, ``cons@set-only``), parsed:
    each names its row, the row whose choices it keeps and the row whose flags it reads."""
    return [e for e in map(split_support, cfg.support) if e.at_set]


def build_routers(ape: APE, source: Domain, cfg: BenchConfig, bootstrap) -> Dict[str, Any]:
    """Every router the table reports, in row order: ``bootstrap``, ``learned``, the
    support-aware ``learned+<novelty>`` variants (calibrated on the source's validation split),
    and the ``oracle``."""
    routers: Dict[str, Any] = {}
    if "bootstrap" in cfg.routers:
        routers["bootstrap"] = bootstrap
    if "learned" in cfg.routers:
        routers["learned"] = ape.router
        for spec in dict.fromkeys(split_support(entry).spec for entry in cfg.support):  # ``cons@set`` uses ``cons``'s
            guarded = support_aware(ape, spec, train_batches=lambda: _batches(source.train, 256),
                                    val_batches=lambda: _batches(source.val, 256), bootstrap_router=bootstrap,
                                    quantile=cfg.support_quantile)
            routers[guarded.name] = guarded
    routers["oracle"] = create_router("oracle")
    return routers


def _label(router: str, deep: str) -> str:
    if router == "bootstrap":
        return f"APE ({deep}-bs)"
    if router == "learned":
        return f"APE ({deep})"
    return f"APE ({deep}, {router})"


def composed_outputs(cfg: BenchConfig, data: Collected) -> List[str]:
    """The composed outputs (:mod:`apekit.routing.output_mode`) the table reports for a set, in
    row order: ``mix``, then ``mix+<entry>`` for each set-level support entry of ``cfg.support``
    whose flags were collected (``mix+cons@set``, ``mix+cons@set-only``: the default APE)."""
    names = [MIX] + [f"{MIX}+{e.row[len('learned+'):]}" for e in set_fallback_rows(cfg)]
    return [n for n in names if data.has_output(n)]


def _composed_label(name: str, deep: str) -> str:
    """``APE (mtr, mix)``, ``APE (mtr, mix, cons@set-only)``."""
    return f"APE ({deep}, {name.replace('+', ', ', 1)})"


def _add_rows(result: DirectionResult, data: Collected, deep_name: str, rule_names: Sequence[str], test: str,
              train: str, cfg: BenchConfig, router_names: Sequence[str], *, with_rules: bool) -> None:
    in_d = test == train
    rows = result.rows
    rows.append(_metrics_row(f"{deep_name} ({'in-distribution' if in_d else 'zero-shot'})", test, train,
                             *data.candidate(deep_name), data, cfg))
    if with_rules:
        rows.extend(_metrics_row(r, test, train, *data.candidate(r), data, cfg) for r in rule_names)
    for rname in [r for r in router_names if r != "oracle"]:
        row = _metrics_row(_label(rname, deep_name), test, train, *data.routed(rname), data, cfg)
        diag = _diagnostics(rname, deep_name, test, train, data)
        row["gap_closed_minADE"] = diag["gap_closed"]
        row["router"] = rname
        rows.append(row)
        result.diagnostics.append(diag)
    if "learned" in router_names:
        for name in composed_outputs(cfg, data):
            traj, probs = data.output(name, k=cfg.k, max_share=cfg.set_fallback_share)
            row = _metrics_row(_composed_label(name, deep_name), test, train, traj, probs, data, cfg)
            row["gap_closed_minADE"] = prediction_gap_closed(data.min_ade, data.prediction_min_ade(traj))
            row["router"] = name
            rows.append(row)
    rows.append(_metrics_row(f"Oracle ({deep_name})", test, train, *data.routed("oracle"), data, cfg))


def _run_all_deep(source: Domain, tests, deep_names, rule_names, builder, cfg: BenchConfig,
                  result: DirectionResult, progress: bool) -> None:
    """APE over all deep experts + the rule experts: every deep expert trained jointly (their
    losses summed) with one learned router over all candidates on the first one's encoder."""
    seed = cfg.seed + 997
    ape = make_ape(deep_names, rule_names, builder, cfg, seed)
    router = ape.router
    train_ape(ape, source, cfg, seed=seed, desc=f"train {'+'.join(deep_names)}+router on {source.name}",
              progress=progress)
    result.apes["all"] = ape
    routers = {"learned": router, "oracle": create_router("oracle")}
    for test in tests:
        data = collect(ape, _batches(result.test_sets[test.name], 64), routers=routers)
        result.collected[("all", test.name)] = data
        row = _metrics_row("APE (all)", test.name, source.name, *data.routed("learned"), data, cfg)
        diag = _diagnostics("learned", "all", test.name, source.name, data)
        row["gap_closed_minADE"] = diag["gap_closed"]
        result.rows.append(row)
        result.diagnostics.append(diag)
        result.rows.append(_metrics_row("Oracle (all)", test.name, source.name, *data.routed("oracle"), data, cfg))


def _diagnostics(router: str, deep: str, test: str, train: str, data: Collected) -> Dict[str, Any]:
    """Routing accuracy / AUROC against the oracle and the routed shares (one test domain)."""
    data = data.subset(np.isfinite(data.min_ade).all(axis=1))  # samples without a valid step are not ranked
    rep = routing_diagnostics(data.min_ade, data.choices[router], data.scores[router], names=data.names)
    return {"router": router, "deep_expert": deep, "test": test, "train": train, **rep.overall.as_dict()}


def _bootstrap_router(deep, deep_name, rules, source: Domain, builder, cfg: BenchConfig, seed: int, progress: bool):
    """N deep experts (the trained one plus N-1 more seeds) and a calibrated threshold."""
    members = [deep]
    for m in range(1, cfg.bootstrap_members):
        member = make_expert(deep_name, builder, cfg, seed + m)
        ape_m = APE([member] + rules, create_router("oracle"))
        train_ape(ape_m, source, cfg, seed=seed + m, desc=f"train {deep_name} member {m + 1} on {source.name}",
                  progress=progress)
        member.eval()
        members.append(member)
    router = create_router("bootstrap", members=members, quantile=cfg.bootstrap_quantile)
    router.fit_threshold(_batches(source.val, 64))
    return router


def run_bench(cfg: BenchConfig, *, progress: bool = True, out_dir: Optional[str] = None) -> BenchResult:
    """The whole benchmark for every seed of ``cfg.seeds`` (default: ``cfg.seed`` alone): build
    and split the domains, train per direction, evaluate. With several seeds the rows are
    mean ± std over seeds (:func:`apekit.bench.seeds.aggregate_rows`) and ``meta["intervals"]``
    holds each APE row's paired bootstrap interval of (APE − best single expert) minADE_K."""
    from apekit.registry import get_registry

    for name in cfg.experts:  # fail on a typo before any data is built
        get_registry().get("expert", name)
    for name in cfg.routers:
        get_registry().get("router", name)
    t0 = time.perf_counter()
    seeds = list(cfg.seeds) if cfg.seeds else [cfg.seed]
    runs = []
    for s in seeds:
        sub = None if out_dir is None else (Path(out_dir) / f"seed-{s}" if len(seeds) > 1 else Path(out_dir))
        runs.append(_run_seed(cfg.replace(seed=s, seeds=None), progress=progress, out_dir=sub))
        if sub is not None and len(seeds) > 1:  # each seed's table as soon as it is done
            from apekit.bench.report import write_outputs

            write_outputs(runs[-1], str(sub))
    rows = aggregate_rows([r.rows for r in runs]) if len(runs) > 1 else runs[0].rows
    meta = dict(runs[0].meta, seconds=round(time.perf_counter() - t0, 1), seeds=seeds,
                intervals=_intervals(runs, cfg))
    return BenchResult(rows=rows, config=cfg.to_dict(), meta=meta,
                       diagnostics=[g for r in runs for g in r.diagnostics], directions=runs[-1].directions,
                       per_seed=[r.rows for r in runs], seed_directions=[r.directions for r in runs])


def _intervals(runs: Sequence[BenchResult], cfg: BenchConfig) -> List[Dict[str, Any]]:
    """Per APE row (router or composed output, deep expert, test, train): the paired interval
    over all seeds."""
    out = []
    for run_dirs in zip(*[r.directions for r in runs]):
        source = run_dirs[0].source
        for key in run_dirs[0].collected:
            deep, test = key
            first = run_dirs[0].collected[key]
            routers = [n for n in first.choices if n != "oracle"]
            if "learned" in first.choices:
                routers += composed_outputs(cfg, first)
            for router in routers:
                diffs = [per_sample_difference(d.collected[key], router, k=cfg.k, max_share=cfg.set_fallback_share)
                         for d in run_dirs]
                mean, low, high = paired_interval(diffs)
                out.append({"router": router, "deep_expert": deep, "test": test, "train": source,
                            "ape_minus_best_minADE": mean, "ci95_low": low, "ci95_high": high})
    return out


def _run_seed(cfg: BenchConfig, *, progress: bool, out_dir: Optional[Path]) -> BenchResult:
    torch.manual_seed(cfg.seed)
    builder = builder_config(cfg.builder_preset)
    if cfg.train is None:
        n = cfg.synthetic_scenarios
        sources = [f"synthetic:urban?n={n}&seed={cfg.seed}", f"synthetic:highway?n={n}&seed={cfg.seed}"]
        both = True
    else:
        sources = [cfg.train] + list(cfg.test)
        both = cfg.both_ways
    domains = [split_domain(s, builder, cfg, progress=progress) for s in sources]
    directions = [run_direction(domains[0], domains[1:], builder, cfg, progress=progress, out_dir=out_dir)]
    if both and len(domains) > 1:
        directions.append(run_direction(domains[1], [domains[0]], builder, cfg, progress=progress, out_dir=out_dir))
    meta = {
        "sources": sources,
        "samples": {d.name: {"train": len(d.train), "val": len(d.val), "test": len(d.test), "all": len(d.all)}
                    for d in domains},
        "builder": builder.to_dict(),
        "versions": _versions(),
        "torch_threads": torch.get_num_threads(),
    }
    return BenchResult(rows=[r for d in directions for r in d.rows], config=cfg.to_dict(), meta=meta,
                       diagnostics=[g for d in directions for g in d.diagnostics], directions=directions)


def _versions() -> Dict[str, str]:
    import numpy
    import sklearn

    import apekit

    return {"apekit": apekit.__version__, "torch": torch.__version__, "numpy": numpy.__version__,
            "scikit-learn": sklearn.__version__, "python": platform.python_version()}
