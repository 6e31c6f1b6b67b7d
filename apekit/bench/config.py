"""Configuration of ``apekit bench`` (a dataclass; a JSON file given with ``--config`` overrides
any field).

Defaults are the embedded run: the synthetic ``urban`` and ``highway`` domains both ways, the
``small`` builder preset (11 past / 80 future steps at 10 Hz: the paper's 8 s horizon) and the
``small`` expert variants; 240 scenarios per synthetic domain split 40/5/55 by scenario — 96 to
train, 12 to validate and calibrate, 132 to test, so every in-distribution test split holds over
500 samples (other sources: 70/10/20; zero-shot domains are scored on all their samples). With the 3 bootstrap members that is 6 trainings.
``quick`` shrinks data and epochs (about 1 minute a seed on 2 CPU cores; the default, about 7). Sizes are compute
budgets; nothing is tuned on the reported domains (``benchmarks/dev_protocol.py``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

from apekit.routing.config import TrainingConfig
from apekit.routing.novelty import DEFAULT_SUPPORT_QUANTILE
from apekit.routing.set_fallback import DEFAULT_MAX_SHARE

@dataclass
class BenchConfig:
    """Everything ``apekit bench`` needs.

    Attributes:
        experts: registry names; deep ones are trained, rule ones are not.
        routers: ``learned`` and/or ``bootstrap`` (the oracle is always reported).
        support: novelty scores of the support-aware learned-router rows (``knn``, ``kin``,
            ``net``, ``bs``, ``cons``, or several joined by ``+``; :mod:`apekit.routing.novelty`);
            each is one ``APE (<deep>, learned+<name>)`` row. An entry ending in ``@set``
            (``cons@set``) is that row with the set-level fallback
            (:mod:`apekit.routing.set_fallback`): a test set more than ``set_fallback_share`` of
            whose samples are outside the support goes to the rule expert as a whole; one ending
            in ``@set-only`` (``cons@set-only``) keeps the plain learned router's choices on the
            other sets (no per-sample fallback). Each set-level entry also adds the composed
            row ``APE (<deep>, mix, <entry>)`` (:mod:`apekit.routing.output_mode`);
            ``mix+cons@set-only`` (with ``support_quantile`` 0.99) is the default APE (chosen on
            the development shifts of ``benchmarks/dev_protocol.py``; README, "Development
            protocol", item 21).
        support_quantile: their threshold, a quantile of the score on the source's validation split.
        set_fallback_share: the share of the ``@set`` and ``@set-only`` rows.
        train: training source (any path/spec the data layer reads); None = embedded default.
        test: test sources evaluated zero-shot.
        both_ways: also train on the (first) test source and test on the training source.
        builder_preset: :mod:`apekit.data.config` preset.
        synthetic_scenarios: scenarios drawn per synthetic domain.
        val_fraction, test_fraction: held-out shares of the training source, split by scenario.
        synthetic_fractions: ``(val, test)`` shares for synthetic sources instead (None: the two
            above); the default 5%/55% of 240 scenarios holds over 500 test samples per domain
            while training on 96 scenarios.
        epochs, batch_size: training length and per-step batch size.
        training: Algorithm 1's hyper-parameters, the same :class:`~apekit.routing.config.TrainingConfig`
            a user's ``fit_ape`` takes (its ``seed`` is set per trained model from ``seed``). The
            bench's compute budget (6 epochs, not the paper's 30) overrides two defaults:
            ``lr = router_lr = 1e-3`` (instead of 1e-4) and ``buffer_capacity = 20000``.
        accelerator: Lightning accelerator for training (``"auto"``: a GPU where CUDA is available,
            else the CPU; ``"cpu"``, ``"gpu"``).
        bootstrap_members: deep experts per bootstrap router; bootstrap_quantile: its threshold.
        expert_config: per-expert factory keywords (merged over the defaults).
        convention: metric convention (``waymo`` or ``av2``); k: modes scored.
        seed: global seed. seeds: run the whole bench once per seed and report mean ± std (and
            paired intervals); None = ``seed`` alone.
        workers: data-building processes. max_train_batches: cap per epoch.
        router_config: extra keywords of the learned router (e.g. ``{"compare_candidates": true}``).
    """

    experts: Tuple[str, ...] = ("mtr", "constvel")
    routers: Tuple[str, ...] = ("learned", "bootstrap")
    support: Tuple[str, ...] = ("knn", "kin", "net", "bs", "cons", "cons@set", "cons@set-only")
    support_quantile: float = DEFAULT_SUPPORT_QUANTILE
    set_fallback_share: float = DEFAULT_MAX_SHARE
    train: Optional[str] = None
    test: Tuple[str, ...] = ()
    both_ways: bool = False
    builder_preset: str = "small"
    synthetic_scenarios: int = 240
    val_fraction: float = 0.1
    test_fraction: float = 0.2
    synthetic_fractions: Optional[Tuple[float, float]] = (0.05, 0.55)
    epochs: int = 6
    batch_size: int = 32
    training: TrainingConfig = field(default_factory=lambda: TrainingConfig(lr=1e-3, router_lr=1e-3,
                                                                            buffer_capacity=20000))
    accelerator: str = "auto"
    bootstrap_members: int = 3
    bootstrap_quantile: float = 0.9
    expert_config: Dict[str, Dict[str, Any]] = field(default_factory=lambda: {
        "mtr": {"variant": "small"}, "wayformer": {"variant": "small"}})
    convention: str = "waymo"
    k: int = 6
    seed: int = 0
    seeds: Optional[Tuple[int, ...]] = None
    workers: Optional[int] = None
    max_train_batches: Optional[int] = None
    router_config: Dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def quick() -> "BenchConfig":
        """The ``--quick`` sizes (about 1 minute a seed on 2 cores)."""
        return BenchConfig(synthetic_scenarios=60, synthetic_fractions=None, epochs=3, bootstrap_members=2,
                           expert_config={"mtr": {"variant": "small", "d_model": 32, "num_decoder_layers": 1},
                                          "wayformer": {"variant": "small"}})

    def split_fractions(self, source: str) -> Tuple[float, float]:
        """``(val, test)`` shares of a source's scenarios."""
        if self.synthetic_fractions is not None and str(source).startswith("synthetic:"):
            val, test = self.synthetic_fractions
            return float(val), float(test)
        return float(self.val_fraction), float(self.test_fraction)

    def replace(self, **changes: Any) -> "BenchConfig":
        known = {f.name for f in dataclasses.fields(self)}
        unknown = set(changes) - known
        if unknown:
            raise ValueError(f"unknown bench config field(s): {sorted(unknown)}; known: {sorted(known)}")
        for key in ("experts", "routers", "test", "support", "seeds", "synthetic_fractions"):
            if key in changes and changes[key] is not None:
                changes[key] = tuple(changes[key])
        if isinstance(changes.get("training"), dict):
            changes["training"] = self.training.replace(**changes["training"])
        return dataclasses.replace(self, **changes)

    def with_file(self, path: str) -> "BenchConfig":
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"cannot read bench config {path}: {err}") from err
        if not isinstance(data, dict):
            raise ValueError(f"bench config {path} must hold a JSON object")
        return self.replace(**data)

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        for key in ("experts", "routers", "test", "support"):
            d[key] = list(d[key])
        d["seeds"] = None if self.seeds is None else list(self.seeds)
        return d
