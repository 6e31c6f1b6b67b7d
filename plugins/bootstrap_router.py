"""The bootstrapped-variance router (plugin ``bootstrap``), the APE paper's "APE (MTR-bs)" ablation.

N deep experts of one architecture (default N = 3, different seeds) disagree where epistemic
uncertainty is high: :func:`prediction_variance` (per sample, m²) is the mean over the F future
steps of the trace of the members' covariance of their summary positions ``[2]``. Above
``threshold_`` (:meth:`BootstrapRouter.fit_threshold`, a quantile on in-distribution data) a
sample goes to the rule expert (the last candidate), else to the deep expert (candidate 0).
Details: ``docs/routing.md`` (The bootstrapped-variance router).
"""

from __future__ import annotations

import math
import weakref
from typing import Any, Iterable, List, Mapping, Optional, Sequence, Union

import torch
from torch import nn

from apekit.data.geometry import expert_past_len
from apekit.errors import InvalidValueError, MissingFieldError, NotFittedError
from apekit.hookspecs import hookimpl
from apekit.interfaces import Expert, Prediction, SceneFeatures
from apekit.registry import create_expert
from apekit.routing.base import Candidates, Router
from apekit.typing import Batch

#: The summary positions :func:`member_summary` knows.
STATISTICS = ("mixture_mean", "top_mode")


def create_bootstrap_members(expert_name: str, n: int = 3, seeds: Optional[Sequence[int]] = None,
                             **config: Any) -> List[Expert]:
    """N experts ``apekit.create_expert(expert_name, **config)``, member i initialised under
    ``torch.manual_seed(seeds[i])`` (default seeds ``0..n-1``). The global RNG state is left as
    it was. The members are untrained: train each on the same data before calibrating."""
    n = int(n)
    if n < 2:
        raise ValueError(f"a bootstrap ensemble needs at least 2 members, got n={n}")
    seeds = tuple(range(n)) if seeds is None else tuple(int(s) for s in seeds)
    if len(seeds) != n:
        raise ValueError(f"{len(seeds)} seeds given for n={n} members")
    if len(set(seeds)) != n:
        raise ValueError(f"bootstrap members need different seeds, got {seeds}")
    members = []
    for seed in seeds:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            members.append(create_expert(expert_name, **config))
    return members


def member_summary(prediction: Prediction, statistic: str = "mixture_mean") -> torch.Tensor:
    """``[B, F, 2]`` summary positions (metres) of one member's K-mode prediction."""
    traj, probs = prediction.trajectories, prediction.probabilities  # [B, K, F, 2], [B, K]
    if statistic == "mixture_mean":
        w = probs / probs.sum(dim=1, keepdim=True).clamp(min=1e-12)
        return (w[:, :, None, None] * traj).sum(dim=1)
    if statistic == "top_mode":
        top = probs.argmax(dim=1)
        return traj[torch.arange(traj.shape[0], device=traj.device), top]
    raise ValueError(f"unknown statistic {statistic!r}; choose one of {STATISTICS}")


def prediction_variance(summaries: torch.Tensor) -> torch.Tensor:
    """``[B]`` mean over steps of the trace of the members' (population) covariance, m².

    Computed from pairwise differences, ``tr Cov = 1/(2N²) Σ_{n,m} ‖μ_n − μ_m‖²`` (equal to
    ``1/N Σ_n ‖μ_n − μ̄‖²``), so identical members give exactly 0 (no rounding of the mean).

    Args:
        summaries: ``[N, B, F, 2]`` the N members' summary positions (metres).
    """
    N = summaries.shape[0]
    diff = summaries[:, None] - summaries[None]  # [N, N, B, F, 2]
    trace = diff.square().sum(dim=-1).sum(dim=(0, 1)) / (2.0 * N * N)  # [B, F]
    return trace.mean(dim=-1)


def _past_len(member: Expert) -> Optional[int]:
    """The history length the member was built for (:func:`apekit.data.layout.expert_past_len`)."""
    return expert_past_len(member)


class BootstrapRouter(Router):
    """Routes to the rule expert where N deep experts disagree (bootstrapped variance).

    Args:
        members: N ≥ 2 deep experts (``nn.Module`` experts with ``predict``) of one horizon F.
        statistic: the summary position, ``"mixture_mean"`` or ``"top_mode"`` (``docs/routing.md``).
        quantile: default calibration quantile of :meth:`fit_threshold`.
        cache: reuse the statistic when asked again about the same, unmodified batch with
            unmodified members.

    Fitted state (after :meth:`fit_threshold` or :meth:`set_threshold`): ``threshold_`` (m²),
    ``quantile_``, ``calibration_size_``; kept in buffers, so in the state dict.
    """

    name = "bootstrap"
    trainable = False
    needs_ground_truth = False

    def __init__(self, members: Sequence[Expert], *, statistic: str = "mixture_mean", quantile: float = 0.9,
                 cache: bool = True) -> None:
        super().__init__()
        members = list(members)
        if len(members) < 2:
            raise ValueError(f"a bootstrap router needs at least 2 members, got {len(members)}")
        bad = [type(m).__name__ for m in members if not (isinstance(m, nn.Module) and hasattr(m, "predict"))]
        if bad:
            raise TypeError(f"bootstrap members must be deep experts (nn.Module with predict), got {bad}")
        if statistic not in STATISTICS:
            raise ValueError(f"unknown statistic {statistic!r}; choose one of {STATISTICS}")
        horizons = {getattr(m, "future_len", None) for m in members}
        if len(horizons) != 1:
            raise ValueError(f"bootstrap members disagree on future_len: {sorted(map(str, horizons))}")
        _check_quantile(quantile)
        self.members = nn.ModuleList(members)
        first = members[0]
        self.config = {
            "num_members": len(members),
            "statistic": statistic,
            "quantile": float(quantile),
            "cache": bool(cache),
            "member": getattr(first, "name", type(first).__name__),
            "future_len": horizons.pop(),
            "num_modes": getattr(first, "num_modes", None),
            "past_len": _past_len(first),
        }
        member_config = getattr(first, "get_config", None)
        if callable(member_config):  # lets from_config rebuild the architecture (weights: state dict)
            self.config["member_config"] = dict(member_config())
        self.config = {k: v for k, v in self.config.items() if v is not None}
        self.register_buffer("calibrated_threshold", torch.tensor(float("nan"), dtype=torch.float64))
        self.register_buffer("calibrated_quantile", torch.tensor(float("nan"), dtype=torch.float64))
        self.register_buffer("calibration_size", torch.tensor(0, dtype=torch.int64))
        self._cache: Optional[tuple] = None

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "BootstrapRouter":
        """An unfitted router of the same architecture as the one ``config`` (``get_config()``)
        came from, members freshly initialised; ``load_state_dict`` then restores the trained
        members and the threshold. Needs a registered member expert (``config["member"]``)."""
        if "member_config" not in config or "member" not in config:
            raise ValueError("this bootstrap router's config has no member_config: its members are not "
                             "registry experts, so it cannot be rebuilt from its config")
        members = create_bootstrap_members(config["member"], n=int(config["num_members"]),
                                           **dict(config["member_config"]))
        return cls(members, statistic=config.get("statistic", "mixture_mean"),
                   quantile=config.get("quantile", 0.9), cache=config.get("cache", True))

    # ------------------------------------------------------------------ fitted state
    @property
    def is_fitted(self) -> bool:
        return not math.isnan(float(self.calibrated_threshold))

    @property
    def threshold_(self) -> float:
        """The calibrated threshold on the statistic (m²)."""
        if not self.is_fitted:
            raise NotFittedError("BootstrapRouter is not fitted: call fit_threshold(validation_batches) "
                                 "(or set_threshold) before routing")
        return float(self.calibrated_threshold)

    @property
    def quantile_(self) -> Optional[float]:
        """The calibration quantile (None when the threshold was set by hand)."""
        self.threshold_  # noqa: B018 - raises when unfitted
        q = float(self.calibrated_quantile)
        return None if math.isnan(q) else q

    @property
    def calibration_size_(self) -> int:
        """Number of calibration samples (0 when the threshold was set by hand)."""
        self.threshold_  # noqa: B018
        return int(self.calibration_size)

    def fit_threshold(self, batches: Union[Batch, Iterable[Batch]], quantile: Optional[float] = None) -> "BootstrapRouter":
        """Calibrate ``threshold_`` = the ``quantile`` of the statistic over every sample of
        ``batches`` (in-distribution validation data; one batch or an iterable of them).
        ``quantile`` defaults to the constructor's. Returns ``self``."""
        q = self.config["quantile"] if quantile is None else quantile
        _check_quantile(q)
        if isinstance(batches, Mapping):
            batches = [batches]
        stats = [self.variance(b).detach().double().cpu() for b in batches]
        v = torch.cat(stats) if stats else torch.zeros(0, dtype=torch.float64)
        if v.numel() == 0:
            raise ValueError("fit_threshold got no calibration samples")
        if not torch.isfinite(v).all():
            raise InvalidValueError(f"{int((~torch.isfinite(v)).sum())} calibration samples have a non-finite "
                                    "variance (the members predict NaN/inf)", field="members")
        self.calibrated_threshold.fill_(float(torch.quantile(v, float(q))))
        self.calibrated_quantile.fill_(float(q))
        self.calibration_size.fill_(int(v.numel()))
        return self

    def set_threshold(self, value: float) -> "BootstrapRouter":
        """Set ``threshold_`` (m²) by hand, e.g. from an ROC analysis. Returns ``self``."""
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"threshold must be finite, got {value}")
        self.calibrated_threshold.fill_(value)
        self.calibrated_quantile.fill_(float("nan"))
        self.calibration_size.fill_(0)
        return self

    # ------------------------------------------------------------------ the statistic
    def _state_key(self, batch: Batch) -> Optional[tuple]:
        """What the cached statistic depends on: the batch tensors (identity and version) and
        the members' parameters and buffers (version). None when versions are unavailable."""
        d = batch["input_dict"]
        items = [(k, v) for k, v in d.items() if isinstance(v, torch.Tensor)]
        own = list(self.members.parameters()) + list(self.members.buffers())
        try:
            versions = tuple(v._version for _, v in items) + tuple(t._version for t in own)
        except RuntimeError:  # inference-mode tensors keep no version counter
            return None
        return tuple(k for k, _ in items), tuple(v for _, v in items), versions

    def _cached(self, key: Optional[tuple]) -> Optional[torch.Tensor]:
        if key is None or self._cache is None or not self.config["cache"]:
            return None
        names, refs, versions, value = self._cache
        if names != key[0] or versions != key[2] or len(refs) != len(key[1]):
            return None
        if all(r() is t for r, t in zip(refs, key[1])):
            return value.clone()
        return None

    def variance(self, batch: Batch) -> torch.Tensor:
        """``[B]`` float32 statistic (m², module docstring) of the members on ``batch``.

        Runs every member in eval mode without gradient (their training mode is restored).
        With ``cache=True`` the last batch's result is reused while that batch's tensors and
        the members' parameters and buffers are the same objects, unmodified (tracked by
        their version counters, which in-place updates such as optimiser steps bump).
        """
        if not isinstance(batch, Mapping) or "input_dict" not in batch:
            raise MissingFieldError("the bootstrap router needs a UniTraj batch", field="input_dict")
        d = batch["input_dict"]
        B = int(batch.get("batch_size", d["obj_trajs"].shape[0] if "obj_trajs" in d else 0))
        if B == 0:
            return torch.zeros(0, dtype=torch.float32, device=self.calibrated_threshold.device)
        key = self._state_key(batch)
        hit = self._cached(key)
        if hit is not None:
            return hit
        summaries = []
        with torch.no_grad():
            for m in self.members:
                p = m.predict(batch)
                summaries.append(member_summary(p, self.config["statistic"]).float())
        v = prediction_variance(torch.stack(summaries, dim=0))
        if v.shape[0] != B:
            raise InvalidValueError(f"members predicted {v.shape[0]} samples for a batch of {B}", field="batch_size")
        if key is not None and self.config["cache"]:
            self._cache = (key[0], tuple(weakref.ref(t) for t in key[1]), key[2], v.detach().clone())
        return v

    def clear_cache(self) -> None:
        """Forget the cached statistic."""
        self._cache = None

    # ------------------------------------------------------------------ routing
    def score(self, features: Optional[SceneFeatures], batch: Batch, candidates: Candidates) -> torch.Tensor:
        """``[B, E]`` scores: 0 for the deep expert (candidate 0), ``v − threshold_`` (m²) for the
        rule expert (the last candidate), and ``min(v − threshold_, 0) − 1`` for any candidate in
        between (never chosen). The argmax is the rule expert exactly where ``v > threshold_``.
        ``features`` are ignored.

        Raises:
            NotFittedError: before :meth:`fit_threshold`.
        """
        tau = self.threshold_
        B, E = candidates.probabilities.shape[:2]
        if E < 2:
            raise ValueError(f"routing needs at least 2 candidates, got {E}")
        v = self.variance(batch)
        if v.shape[0] != B:
            raise InvalidValueError(f"batch has {v.shape[0]} samples but candidates have {B}", field="batch_size")
        dev = candidates.probabilities.device
        v64 = v.to(device=dev, dtype=torch.float64)
        rule_wins = v64 > tau
        margin = (v64 - tau).float()
        # Keep the sign of v − τ exact after the float32 cast (argmax must match the rule).
        margin = torch.where(rule_wins, margin.clamp(min=torch.finfo(torch.float32).tiny), margin.clamp(max=0.0))
        scores = (margin.clamp(max=0.0) - 1.0)[:, None].repeat(1, E)
        scores[:, 0] = 0.0
        scores[:, E - 1] = margin
        return scores

    def extra_repr(self) -> str:
        fitted = f"threshold_={self.threshold_:.4g} m²" if self.is_fitted else "not fitted"
        return f"statistic={self.config['statistic']!r}, {fitted}"


def _check_quantile(q: Any) -> None:
    try:
        ok = 0.0 <= float(q) <= 1.0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"quantile must be in [0, 1], got {q!r}")


def create_bootstrap_router(members: Optional[Sequence[Expert]] = None, *, expert: Optional[str] = None, n: int = 3,
                            seeds: Optional[Sequence[int]] = None, statistic: str = "mixture_mean",
                            quantile: float = 0.9, cache: bool = True, **expert_config: Any) -> BootstrapRouter:
    """The registry factory: ``members=[...]`` (trained experts), or ``expert="mtr"`` plus its
    configuration to build N fresh members with :func:`create_bootstrap_members`."""
    if members is None:
        if expert is None:
            raise ValueError("the bootstrap router needs members=[...] or expert=<expert name> (+ its config)")
        members = create_bootstrap_members(expert, n=n, seeds=seeds, **expert_config)
    elif expert is not None or expert_config:
        raise ValueError("give either members=[...] or expert=<name> with its config, not both")
    return BootstrapRouter(members, statistic=statistic, quantile=quantile, cache=cache)


@hookimpl
def apekit_register_routers(registry) -> None:
    registry.register_router("bootstrap", create_bootstrap_router,
                             description="rule expert where N seeded deep experts disagree (APE MTR-bs ablation)")
