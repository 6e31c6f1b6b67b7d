"""The one set of Algorithm-1 hyper-parameters: :class:`TrainingConfig`.

Every way of training an APE reads it — :func:`apekit.training.fit_ape` (Lightning), ``apekit
bench`` (which trains through ``fit_ape``) and :meth:`apekit.wrapping.WrappedAPE.update_router`
— so a setting means the same thing everywhere. Defaults are the paper's (AdamW, lr 1e-4 halved
every 2 epochs), except ``router_selection`` and ``router_updates_per_step`` (beyond the paper,
chosen by ``benchmarks/dev_protocol.py``); ``apekit bench`` states its own compute-budget overrides in
:class:`apekit.bench.config.BenchConfig`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any, Dict, Optional

from apekit.routing.ranking import RANK_METRICS

BUFFER_POLICIES = ("reservoir", "fifo")
#: ``TrainingConfig.router_selection`` values (:mod:`apekit.training.router_selection`).
ROUTER_SELECTIONS = ("last", "val_regret")


@dataclass
class TrainingConfig:
    """Hyper-parameters of APE training (Algorithm 1).

    Attributes:
        lr: AdamW learning rate of the deep experts (paper: 1e-4).
        router_lr: AdamW learning rate of the router (None: ``lr``).
        weight_decay: AdamW weight decay of both optimisers.
        lr_step_epochs: ``StepLR`` step size in epochs (paper: halve every 2 epochs).
        lr_gamma: ``StepLR`` factor (paper: 0.5).
        router_batch_size: replayed samples per router update (None: the training batch size).
        router_updates_per_step: router updates after each deep update (default 4, beyond the
            paper's one: the development protocol's two-scale grid, README "Development
            protocol" items 16–17 — with one, a router beside a strong deep expert collapsed onto it).
        buffer_capacity: footprint buffer size (samples).
        buffer_policy: ``"reservoir"`` (uniform over all footprints) or ``"fifo"``.
        grad_clip: clip each optimiser's gradient norm to this (None: no clipping).
        router_selection: ``"val_regret"`` (default; beyond the paper, chosen by the
            development protocol) restores, at the end of training, the router snapshot (one
            per validation epoch) with the lowest source-validation regret beside the final
            deep experts (:mod:`apekit.training.router_selection`; without validation data
            nothing is selected); ``"last"`` (the paper) keeps the router of the last step.
        rank_metric: the error the router's training ranks candidates by, and its snapshot
            selection scores regret in (:data:`apekit.routing.ranking.RANK_METRICS`):
            ``"min_ade"`` (the paper) or ``"min_ade+min_fde"`` (their mean).
        seed: seeds the per-step RNG, the buffer's generator and the sampler.
    """

    lr: float = 1e-4
    router_lr: Optional[float] = None
    weight_decay: float = 0.01
    lr_step_epochs: int = 2
    lr_gamma: float = 0.5
    router_batch_size: Optional[int] = None
    router_updates_per_step: int = 4
    buffer_capacity: int = 10000
    buffer_policy: str = "reservoir"
    grad_clip: Optional[float] = None
    router_selection: str = "val_regret"
    rank_metric: str = "min_ade"
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("lr", "weight_decay", "lr_gamma"):
            _check_real(name, getattr(self, name))
        if self.router_lr is not None:
            _check_real("router_lr", self.router_lr)
        for name in ("lr_step_epochs", "router_updates_per_step", "buffer_capacity"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainingConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.router_batch_size is not None and int(self.router_batch_size) < 1:
            raise ValueError(f"TrainingConfig.router_batch_size must be >= 1 or None, got {self.router_batch_size!r}")
        if self.buffer_policy not in BUFFER_POLICIES:
            raise ValueError(f"TrainingConfig.buffer_policy must be one of {BUFFER_POLICIES}, "
                             f"not {self.buffer_policy!r}")
        if self.router_selection not in ROUTER_SELECTIONS:
            raise ValueError(f"TrainingConfig.router_selection must be one of {ROUTER_SELECTIONS}, "
                             f"not {self.router_selection!r}")
        if self.rank_metric not in RANK_METRICS:
            raise ValueError(f"TrainingConfig.rank_metric must be one of {RANK_METRICS}, "
                             f"not {self.rank_metric!r}")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ValueError(f"TrainingConfig.grad_clip must be > 0 or None, got {self.grad_clip!r}")

    @property
    def effective_router_lr(self) -> float:
        return float(self.lr if self.router_lr is None else self.router_lr)

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> "TrainingConfig":
        return TrainingConfig.from_dict({**self.to_dict(), **changes})

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "TrainingConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown TrainingConfig field(s): {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)


def _check_real(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v < 0:
        raise ValueError(f"TrainingConfig.{name} must be a finite number >= 0, got {v!r}")
