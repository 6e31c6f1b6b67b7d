"""Configuration of ``apekit bench`` (a dataclass; a JSON file given with ``--config`` overrides
any field).

Defaults are the embedded run: the synthetic ``urban`` and ``highway`` domains both ways, the
``small`` builder preset (11 past / 80 future steps at 10 Hz: the paper's 8 s horizon) and the
``small`` expert variants, sized to finish in about 10 minutes on 2 CPU cores. ``quick`` shrinks
data and epochs to finish in about 2 minutes. These sizes are compute budgets, fixed before any
result was seen; nothing is tuned on the out-of-distribution test domain.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

#: Extra factory keywords of the built-in deep experts that depend on the batch geometry.
#: ``{T}`` past_len, ``{N}`` max_num_agents, ``{R}`` max_num_roads, ``{P}`` points per polyline.
GEOMETRY_KWARGS: Dict[str, Dict[str, str]] = {
    "mtr": {"num_input_attr_agent": "18+T"},
    "wayformer": {"past_len": "T", "max_num_agents": "N", "max_num_roads": "R", "max_points_per_lane": "P"},
}


@dataclass
class BenchConfig:
    """Everything ``apekit bench`` needs.

    Attributes:
        experts: registry names; deep ones are trained, rule ones are not.
        routers: ``learned`` and/or ``bootstrap`` (the oracle is always reported).
        train: training source (any path/spec the data layer reads); None = embedded default.
        test: test sources evaluated zero-shot.
        both_ways: also train on the (first) test source and test on the training source.
        builder_preset: :mod:`apekit.data.config` preset.
        synthetic_scenarios: scenarios drawn per synthetic domain.
        val_fraction, test_fraction: held-out shares of the training source, split by scenario.
        epochs, batch_size, lr, router_lr, weight_decay, lr_step_epochs, lr_gamma: optimisation
            (AdamW, lr halved every ``lr_step_epochs`` epochs as in the paper).
        buffer_capacity: footprint buffer size.
        bootstrap_members: deep experts per bootstrap router; bootstrap_quantile: its threshold.
        expert_config: per-expert factory keywords (merged over the defaults).
        convention: metric convention (``waymo`` or ``av2``); k: modes scored.
        seed: global seed. workers: data-building processes. max_train_batches: cap per epoch.
        router_config: extra keywords of the learned router (e.g. ``{"compare_candidates": true}``).
    """

    experts: Tuple[str, ...] = ("mtr", "constvel")
    routers: Tuple[str, ...] = ("learned",)
    train: Optional[str] = None
    test: Tuple[str, ...] = ()
    both_ways: bool = False
    builder_preset: str = "small"
    synthetic_scenarios: int = 120
    val_fraction: float = 0.1
    test_fraction: float = 0.2
    epochs: int = 6
    batch_size: int = 32
    lr: float = 1e-3
    router_lr: float = 1e-3
    weight_decay: float = 0.01
    lr_step_epochs: int = 2
    lr_gamma: float = 0.5
    buffer_capacity: int = 20000
    bootstrap_members: int = 3
    bootstrap_quantile: float = 0.9
    expert_config: Dict[str, Dict[str, Any]] = field(default_factory=lambda: {
        "mtr": {"variant": "small"}, "wayformer": {"variant": "small"}})
    convention: str = "waymo"
    k: int = 6
    seed: int = 0
    workers: Optional[int] = None
    max_train_batches: Optional[int] = None
    router_config: Dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def quick() -> "BenchConfig":
        """The ``--quick`` sizes (about 2 minutes on 2 cores)."""
        return BenchConfig(synthetic_scenarios=60, epochs=3,
                           expert_config={"mtr": {"variant": "small", "d_model": 32, "num_decoder_layers": 1},
                                          "wayformer": {"variant": "small"}})

    def replace(self, **changes: Any) -> "BenchConfig":
        known = {f.name for f in dataclasses.fields(self)}
        unknown = set(changes) - known
        if unknown:
            raise ValueError(f"unknown bench config field(s): {sorted(unknown)}; known: {sorted(known)}")
        for key in ("experts", "routers", "test"):
            if key in changes and changes[key] is not None:
                changes[key] = tuple(changes[key])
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
        for key in ("experts", "routers", "test"):
            d[key] = list(d[key])
        return d
