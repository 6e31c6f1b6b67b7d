"""``apekit bench``: the paper's cross-dataset table (Table I) on the user's data or the
embedded synthetic domains.

For each direction (a source domain): every deep expert is trained on the source's training
split with the learned router concurrently (Algorithm 1, :class:`~apekit.ensemble.ConcurrentTrainer`);
the bootstrap router's extra members are trained likewise without a router and its threshold is
calibrated on the source's validation split. Every domain's held-out *test* split is then
evaluated: the source's in distribution, the others zero-shot. Each domain is split by
scenario (``val_fraction`` / ``test_fraction``) with the run's seed.
"""

from __future__ import annotations

import math
import platform
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from apekit.bench.config import GEOMETRY_KWARGS, BenchConfig
from apekit.data.build import load_or_build
from apekit.data.config import BuilderConfig, builder_config
from apekit.data.dataset import SampleDataset
from apekit.ensemble import APE, ConcurrentTrainer
from apekit.evaluation import Collected, collect, score
from apekit.interfaces import DeepExpert
from apekit.registry import create_expert, create_router
from apekit.routing.buffer import FootprintBuffer
from apekit.routing.diagnostics import routing_diagnostics


@dataclass
class Domain:
    """One dataset split by scenario into train / val / test sample datasets."""

    name: str
    source: str
    train: SampleDataset
    val: SampleDataset
    test: SampleDataset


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


def _progress(it, total, desc, enabled=True):
    if not enabled:
        return it
    from tqdm.auto import tqdm

    return tqdm(it, total=total, desc=desc, leave=False, unit="batch")


def domain_name(source: str) -> str:
    if source.startswith("synthetic:"):
        return source.split(":", 1)[1].split("?", 1)[0]
    return source.rstrip("/").split("/")[-1]


def split_domain(source: str, builder: BuilderConfig, cfg: BenchConfig, *, progress: bool = True) -> Domain:
    """Build (or open from cache) a source's samples and split them by scenario."""
    store = load_or_build(source, builder, workers=cfg.workers, progress=progress)
    if len(store) == 0:
        raise ValueError(f"source {source} yields no sample with builder preset {cfg.builder_preset}")
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(store.num_scenes)
    n_test = max(1, int(round(cfg.test_fraction * store.num_scenes)))
    n_val = max(1, int(round(cfg.val_fraction * store.num_scenes))) if store.num_scenes > 2 else 0
    test_s, val_s = order[:n_test], order[n_test : n_test + n_val]
    train_s = order[n_test + n_val :]
    if train_s.size == 0:
        train_s = order[n_test:]
    mask = lambda scenes: np.isin(np.arange(store.num_scenes), scenes)  # noqa: E731
    full = SampleDataset(store)
    sub = lambda scenes: full.subset(store.subset_scenes(mask(scenes)))  # noqa: E731
    return Domain(domain_name(source), source, sub(train_s), sub(val_s if val_s.size else test_s), sub(test_s))


def _expert_kwargs(name: str, builder: BuilderConfig, cfg: BenchConfig) -> Dict[str, Any]:
    env = {"T": builder.past_len, "N": builder.max_num_agents, "R": builder.max_num_roads,
           "P": builder.num_points_per_polyline}
    kw: Dict[str, Any] = {"future_len": builder.future_len}
    for key, expr in GEOMETRY_KWARGS.get(name, {}).items():
        kw[key] = sum(int(env.get(t, t)) for t in expr.split("+"))
    kw.update(cfg.expert_config.get(name, {}))
    return kw


def _make_expert(name: str, builder: BuilderConfig, cfg: BenchConfig, seed: int):
    torch.manual_seed(seed)
    return create_expert(name, **_expert_kwargs(name, builder, cfg))


def _batches(ds: SampleDataset, batch_size: int, *, shuffle: bool, seed: int, limit: Optional[int] = None):
    loader = ds.loader(batch_size=batch_size, shuffle=shuffle, seed=seed)
    for i, b in enumerate(loader):
        if limit is not None and i >= limit:
            break
        yield b


def train_ape(ape: APE, domain: Domain, cfg: BenchConfig, *, seed: int, desc: str, progress: bool = True) -> List[Dict[str, float]]:
    """Algorithm 1 for ``cfg.epochs`` epochs on the domain's training split."""
    torch.manual_seed(seed)
    deep_params = [p for e in ape.deep_experts for p in e.parameters()]
    for e in ape.deep_experts:
        e.fit_data_priors(_batches(domain.train, 256, shuffle=False, seed=seed))
    opt = torch.optim.AdamW(deep_params, lr=cfg.lr, weight_decay=cfg.weight_decay) if deep_params else None
    router = ape.router
    ropt = (torch.optim.AdamW(router.parameters(), lr=cfg.router_lr, weight_decay=cfg.weight_decay)
            if router.trainable else None)
    scheds = [torch.optim.lr_scheduler.StepLR(o, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
              for o in (opt, ropt) if o is not None]
    trainer = ConcurrentTrainer(ape, opt, ropt, buffer=FootprintBuffer(cfg.buffer_capacity), seed=seed)
    ape.train()
    history = []
    n_batches = math.ceil(len(domain.train) / cfg.batch_size)
    if cfg.max_train_batches:
        n_batches = min(n_batches, cfg.max_train_batches)
    for epoch in range(cfg.epochs):
        sums: Dict[str, float] = {}
        it = _batches(domain.train, cfg.batch_size, shuffle=True, seed=seed * 1000 + epoch, limit=cfg.max_train_batches)
        for batch in _progress(it, n_batches, f"{desc} epoch {epoch + 1}/{cfg.epochs}", progress):
            for k, v in trainer.step(batch).items():
                sums[k] = sums.get(k, 0.0) + v
        for s in scheds:
            s.step()
        history.append({k: v / max(n_batches, 1) for k, v in sums.items()})
    ape.eval()
    return history


def _metrics_row(method: str, test: str, train: str, pred, probs, data: Collected, cfg: BenchConfig) -> Dict[str, Any]:
    r = score(pred, probs, data, convention=cfg.convention, k=cfg.k)
    return {"method": method, "test": test, "train": train, "mAP": r.mAP, "minADE": r.minADE, "minFDE": r.minFDE,
            "miss_rate": r.miss_rate, "brier_minFDE": r.brier_minFDE, "convention": r.convention,
            "num_samples": r.num_samples}


def run_direction(source: Domain, targets: Sequence[Domain], builder: BuilderConfig, cfg: BenchConfig,
                  *, progress: bool = True) -> DirectionResult:
    """Train on ``source`` and evaluate on every domain's test split."""
    deep_names = [n for n in cfg.experts if isinstance(_make_expert(n, builder, cfg, 0), DeepExpert)]
    rule_names = [n for n in cfg.experts if n not in deep_names]
    if not deep_names or not rule_names:
        raise ValueError(f"bench needs at least one deep and one rule expert, got {list(cfg.experts)}")
    rows: List[Dict[str, Any]] = []
    diags: List[Dict[str, Any]] = []
    tests = [source] + [t for t in targets if t.name != source.name]
    result = DirectionResult(source.name, rows, diags, test_sets={t.name: t.test for t in tests})
    for d_i, deep_name in enumerate(deep_names):
        seed = cfg.seed + 101 * d_i
        deep = _make_expert(deep_name, builder, cfg, seed)
        rules = [_make_expert(r, builder, cfg, seed) for r in rule_names]
        E = 1 + len(rules)
        router = create_router("learned", embedding_dim=deep.embedding_dim, future_len=builder.future_len,
                               num_modes=max(cfg.k, 1), num_experts=E, **cfg.router_config)
        ape = APE([deep] + rules, router)
        train_ape(ape, source, cfg, seed=seed, desc=f"train {deep_name}+router on {source.name}", progress=progress)
        routers: Dict[str, Any] = {}
        if "learned" in cfg.routers:
            routers["learned"] = router
        if "bootstrap" in cfg.routers:
            routers["bootstrap"] = _bootstrap_router(deep, deep_name, rules, source, builder, cfg, seed, progress)
        routers["oracle"] = create_router("oracle")
        result.apes[deep_name] = ape
        for test in tests:
            data = collect(ape, _batches(test.test, 64, shuffle=False, seed=0), routers=routers)
            result.collected[(deep_name, test.name)] = data
            in_d = test.name == source.name
            label = f"{deep_name} ({'in-distribution' if in_d else 'zero-shot'})"
            row_deep = _metrics_row(label, test.name, source.name, *data.candidate(deep_name), data, cfg)
            rows.append(row_deep)
            singles = [row_deep]
            for r in rule_names:
                row = _metrics_row(r, test.name, source.name, *data.candidate(r), data, cfg)
                if d_i == 0:
                    rows.append(row)
                singles.append(row)
            oracle_row = _metrics_row(f"Oracle ({deep_name})", test.name, source.name, *data.routed("oracle"), data, cfg)
            for rname in [r for r in ("bootstrap", "learned") if r in routers]:
                label = f"APE ({deep_name}-bs)" if rname == "bootstrap" else f"APE ({deep_name})"
                row = _metrics_row(label, test.name, source.name, *data.routed(rname), data, cfg)
                diag = _diagnostics(rname, deep_name, test.name, source.name, data)
                # Gap closed on per-sample minADE_K (the oracle's own ranking), so that the
                # oracle is by construction no worse than any single expert.
                row["gap_closed_minADE"] = diag["gap_closed"]
                rows.append(row)
                diags.append(diag)
            rows.append(oracle_row)
    if len(deep_names) > 1 and "learned" in cfg.routers:
        _run_all_deep(source, tests, deep_names, rule_names, builder, cfg, result, progress)
    return result


def _run_all_deep(source: Domain, tests, deep_names, rule_names, builder, cfg: BenchConfig,
                  result: DirectionResult, progress: bool) -> None:
    """APE over all deep experts + the rule experts: every deep expert trained jointly (their
    losses summed) with one learned router over all candidates on the first one's encoder."""
    seed = cfg.seed + 997
    deeps = [_make_expert(n, builder, cfg, seed + i) for i, n in enumerate(deep_names)]
    rules = [_make_expert(r, builder, cfg, seed) for r in rule_names]
    router = create_router("learned", embedding_dim=deeps[0].embedding_dim, future_len=builder.future_len,
                           num_modes=max(cfg.k, 1), num_experts=len(deeps) + len(rules), **cfg.router_config)
    ape = APE(deeps + rules, router)
    train_ape(ape, source, cfg, seed=seed, desc=f"train {'+'.join(deep_names)}+router on {source.name}",
              progress=progress)
    result.apes["all"] = ape
    routers = {"learned": router, "oracle": create_router("oracle")}
    for test in tests:
        data = collect(ape, _batches(test.test, 64, shuffle=False, seed=0), routers=routers)
        result.collected[("all", test.name)] = data
        row = _metrics_row("APE (all)", test.name, source.name, *data.routed("learned"), data, cfg)
        diag = _diagnostics("learned", "all", test.name, source.name, data)
        row["gap_closed_minADE"] = diag["gap_closed"]
        result.rows.append(row)
        result.diagnostics.append(diag)
        result.rows.append(_metrics_row("Oracle (all)", test.name, source.name, *data.routed("oracle"), data, cfg))


def _diagnostics(router: str, deep: str, test: str, train: str, data: Collected) -> Dict[str, Any]:
    """Routing accuracy / AUROC against the oracle and the routed shares (one test domain)."""
    rep = routing_diagnostics(data.min_ade, data.choices[router], data.scores[router], names=data.names)
    return {"router": router, "deep_expert": deep, "test": test, "train": train, **rep.overall.as_dict()}


def _bootstrap_router(deep, deep_name, rules, source: Domain, builder, cfg: BenchConfig, seed: int, progress: bool):
    """N deep experts (the trained one plus N-1 more seeds) and a calibrated threshold."""
    members = [deep]
    for m in range(1, cfg.bootstrap_members):
        member = _make_expert(deep_name, builder, cfg, seed + m)
        ape_m = APE([member] + rules, create_router("oracle"))
        train_ape(ape_m, source, cfg, seed=seed + m, desc=f"train {deep_name} member {m + 1} on {source.name}",
                  progress=progress)
        members.append(member)
    router = create_router("bootstrap", members=members, quantile=cfg.bootstrap_quantile)
    router.fit_threshold(_batches(source.val, 64, shuffle=False, seed=0))
    return router


def run_bench(cfg: BenchConfig, *, progress: bool = True) -> BenchResult:
    """The whole benchmark: build/split the domains, train per direction, evaluate, table rows."""
    t0 = time.perf_counter()
    from apekit.registry import get_registry

    for name in cfg.experts:  # fail on a typo before any data is built
        get_registry().get("expert", name)
    for name in cfg.routers:
        get_registry().get("router", name)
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
    directions = [run_direction(domains[0], domains[1:], builder, cfg, progress=progress)]
    if both and len(domains) > 1:
        directions.append(run_direction(domains[1], [domains[0]], builder, cfg, progress=progress))
    rows = [r for d in directions for r in d.rows]
    diags = [g for d in directions for g in d.diagnostics]
    meta = {
        "seconds": round(time.perf_counter() - t0, 1),
        "sources": sources,
        "samples": {d.name: {"train": len(d.train), "val": len(d.val), "test": len(d.test)} for d in domains},
        "builder": builder.to_dict(),
        "versions": _versions(),
        "torch_threads": torch.get_num_threads(),
    }
    return BenchResult(rows=rows, config=cfg.to_dict(), meta=meta, diagnostics=diags, directions=directions)


def _versions() -> Dict[str, str]:
    import numpy
    import sklearn

    import apekit

    return {"apekit": apekit.__version__, "torch": torch.__version__, "numpy": numpy.__version__,
            "scikit-learn": sklearn.__version__, "python": platform.python_version()}
