"""How well a router routes: accuracy against the oracle, AUROC, shares, gap closed.

Inputs are per-sample arrays (numpy or torch, any device) over an evaluation set: ``min_ade``
``[N, E]`` (metres, NaN refused), ``choice`` ``[N]`` int, ``scores`` ``[N, E]`` and optionally
``domains`` ``[N]`` str. Candidate 0 is the deep expert, the *last* the rule expert; exact ties
go to the rule expert (:func:`apekit.metrics.ties.best_index`). Details (oracle label, AUROC,
gap closed): ``docs/routing.md`` (Routing diagnostics).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Dict, Optional, Sequence

import numpy as np
from sklearn.metrics import roc_auc_score

from apekit.errors import InvalidValueError
from apekit.metrics.ties import best_index
from apekit.typing import NDArrayBool, NDArrayFloat, NDArrayInt


def _np(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def oracle_labels(min_ade: NDArrayFloat) -> NDArrayInt:
    """``[N]`` index of the lowest-minADE candidate; exact ties go to the later candidate."""
    return np.asarray(best_index(np.asarray(min_ade)), dtype=np.int64)


def rule_is_better(min_ade: NDArrayFloat, deep_index: int = 0, rule_index: int = -1) -> NDArrayBool:
    """``[N]`` True where the rule candidate's minADE is ≤ the deep candidate's (ties → rule)."""
    ade = np.asarray(min_ade)
    return ade[:, rule_index] <= ade[:, deep_index]


def routing_accuracy(choice: NDArrayInt, min_ade: NDArrayFloat) -> Optional[float]:
    """Share of samples routed to the oracle's candidate (None for no samples)."""
    choice = np.asarray(choice)
    if choice.shape[0] == 0:
        return None
    return float(np.mean(choice == oracle_labels(min_ade)))


def rule_preference_auroc(scores: NDArrayFloat, min_ade: NDArrayFloat, deep_index: int = 0,
                          rule_index: int = -1) -> Optional[float]:
    """AUROC of ``scores[:, rule] − scores[:, deep]`` for "rule is better"; None with one class."""
    labels = rule_is_better(min_ade, deep_index, rule_index)
    if labels.size == 0 or labels.all() or not labels.any():
        return None
    s = np.asarray(scores, dtype=np.float64)
    return float(roc_auc_score(labels, s[:, rule_index] - s[:, deep_index]))


def routing_shares(choice: NDArrayInt, names: Sequence[str]) -> Dict[str, float]:
    """Share of samples routed to each of the E candidates (named; zeros for no samples)."""
    choice = np.asarray(choice, dtype=np.int64)
    counts = np.bincount(choice, minlength=len(names)).astype(np.float64)
    total = max(int(choice.shape[0]), 1)
    return {n: float(c) / total for n, c in zip(names, counts)}


def gap_closed(best_single: float, ape: float, oracle: float, noise: float = 0.0) -> Optional[float]:
    """``(best_single − ape) / (best_single − oracle)``: the share of the gap between the best
    single expert and the oracle that APE closes (1 = oracle-level, 0 = no better than the best
    single expert, negative = worse). None (n/a) when the gap is not larger than ``noise``
    (metres; e.g. :func:`gap_noise`) or is zero."""
    best_single, ape, oracle = float(best_single), float(ape), float(oracle)
    gap = best_single - oracle
    if gap == 0.0 or abs(gap) <= max(float(noise), 1e-12 * max(abs(best_single), abs(oracle))):
        return None
    return (best_single - ape) / gap


def gap_noise(best_single_ade: np.ndarray, oracle_ade: np.ndarray) -> float:
    """Two standard errors (metres) of the mean per-sample gap ``best_single − oracle``: a
    gap below this is within sampling noise and "gap closed" is not reported."""
    d = np.asarray(best_single_ade, dtype=np.float64) - np.asarray(oracle_ade, dtype=np.float64)
    if d.size < 2:
        return float("inf")
    return float(2.0 * d.std(ddof=1) / np.sqrt(d.size))


@dataclass
class RoutingDiagnostics:
    """Diagnostics of one set of samples.

    Attributes:
        num_samples: N.
        accuracy: share routed to the oracle's candidate (None for N = 0).
        auroc: AUROC of the rule preference for "rule is better" (None with one class).
        share_routed: share routed to each expert.
        oracle_share: share the oracle routes to each expert.
        mean_min_ade: each expert's mean minADE_K (metres) — the single-expert baselines.
        routed_min_ade: mean minADE_K of the routed candidate (APE), metres.
        oracle_min_ade: mean minADE_K of the oracle's candidate, metres.
        gap_closed: share of the best-single-expert-to-oracle gap closed (None without a gap).
    """

    num_samples: int
    accuracy: Optional[float]
    auroc: Optional[float]
    share_routed: Dict[str, float]
    oracle_share: Dict[str, float]
    mean_min_ade: Dict[str, float]
    routed_min_ade: Optional[float]
    oracle_min_ade: Optional[float]
    gap_closed: Optional[float]

    def as_dict(self) -> Dict[str, Any]:
        return asdict(self)


@dataclass
class DiagnosticsReport:
    """Overall diagnostics and the same per domain label (sorted by label)."""

    overall: RoutingDiagnostics
    per_domain: Dict[str, RoutingDiagnostics] = field(default_factory=dict)

    def as_dict(self) -> Dict[str, Any]:
        return {"overall": self.overall.as_dict(), "per_domain": {k: v.as_dict() for k, v in self.per_domain.items()}}


def _closed(ade: np.ndarray, predicted_ade: np.ndarray) -> tuple:
    """``(routed mean, oracle mean, gap closed)`` of per-sample ``predicted_ade`` ``[N]`` against
    the candidates' ``ade`` ``[N, E]`` (N ≥ 1, finite)."""
    rows = np.arange(ade.shape[0])
    oracle = oracle_labels(ade)
    per_expert = ade.mean(axis=0)
    routed = float(predicted_ade.mean())
    best = float(ade[rows, oracle].mean())
    noise = gap_noise(ade[:, int(per_expert.argmin())], ade[rows, oracle])
    return routed, best, gap_closed(float(per_expert.min()), routed, best, noise)


def prediction_gap_closed(min_ade: Any, predicted_ade: Any) -> Optional[float]:
    """The gap closed (:func:`gap_closed`, with :func:`gap_noise`) by any prediction whose
    per-sample minADE_K is ``predicted_ade`` ``[N]`` (metres) — a composed output, say, which
    chooses no candidate — against the candidates' ``min_ade`` ``[N, E]``; samples where any
    value is NaN are left out. None (n/a) with no sample or no gap beyond noise."""
    ade = _np(min_ade).astype(np.float64)
    pred = _np(predicted_ade).astype(np.float64)
    if ade.ndim != 2 or pred.shape != (ade.shape[0],):
        raise InvalidValueError(f"min_ade {list(ade.shape)} and predicted_ade {list(pred.shape)}: expected [N, E] and [N]",
                                field="predicted_ade")
    ok = np.isfinite(ade).all(axis=1) & np.isfinite(pred)
    if not ok.any():
        return None
    return _closed(ade[ok], pred[ok])[2]


def _diagnose(ade: np.ndarray, choice: np.ndarray, scores: np.ndarray, names: Sequence[str]) -> RoutingDiagnostics:
    N = ade.shape[0]
    oracle = oracle_labels(ade)
    if N:
        per_expert = ade.mean(axis=0)
        routed, best, closed = _closed(ade, ade[np.arange(N), choice])
        mean_ade = {n: float(a) for n, a in zip(names, per_expert)}
    else:
        routed = best = closed = None
        mean_ade = {n: float("nan") for n in names}
    return RoutingDiagnostics(
        num_samples=int(N),
        accuracy=routing_accuracy(choice, ade),
        auroc=rule_preference_auroc(scores, ade),
        share_routed=routing_shares(choice, names),
        oracle_share=routing_shares(oracle, names),
        mean_min_ade=mean_ade,
        routed_min_ade=routed,
        oracle_min_ade=best,
        gap_closed=closed,
    )


def routing_diagnostics(min_ade: Any, choice: Any, scores: Any, domains: Optional[Sequence[str]] = None,
                        names: Optional[Sequence[str]] = None) -> DiagnosticsReport:
    """Diagnostics overall and per domain (``docs/routing.md`` for every definition).

    Args:
        min_ade: ``[N, E]`` minADE_K per candidate (metres), finite.
        choice: ``[N]`` chosen candidate index.
        scores: ``[N, E]`` router scores.
        domains: ``[N]`` domain labels (optional).
        names: E expert names (default ``"expert0"...``).

    Raises:
        InvalidValueError: shapes that disagree, a choice out of range, a non-finite minADE.
    """
    ade = _np(min_ade).astype(np.float64)
    ch = _np(choice)
    sc = _np(scores).astype(np.float64)
    if ade.ndim != 2 or ade.shape[1] < 2:
        raise InvalidValueError(f"min_ade has shape {list(ade.shape)}, expected [N, E >= 2]", field="min_ade")
    N, E = ade.shape
    if sc.shape != (N, E):
        raise InvalidValueError(f"scores have shape {list(sc.shape)}, expected [N={N}, E={E}]", field="scores")
    if ch.shape != (N,) or (N and not np.issubdtype(ch.dtype, np.integer)):
        raise InvalidValueError(f"choice has shape {list(ch.shape)} dtype {ch.dtype}, expected [N={N}] int",
                                field="choice")
    ch = ch.astype(np.int64)
    if N and (ch.min() < 0 or ch.max() >= E):
        raise InvalidValueError(f"choice outside [0, {E})", field="choice")
    if not np.isfinite(ade).all():
        raise InvalidValueError(f"{int((~np.isfinite(ade)).sum())} non-finite minADE values", field="min_ade")
    if names is None:
        names = tuple(f"expert{i}" for i in range(E))
    names = tuple(str(n) for n in names)
    if len(names) != E:
        raise InvalidValueError(f"{len(names)} names for E={E} candidates", field="names")
    overall = _diagnose(ade, ch, sc, names)
    per_domain: Dict[str, RoutingDiagnostics] = {}
    if domains is not None:
        dom = _np(domains).astype(str)
        if dom.shape != (N,):
            raise InvalidValueError(f"domain labels have shape {list(dom.shape)}, expected [N={N}]", field="domains")
        for label in np.unique(dom).tolist():
            sel = dom == label
            per_domain[label] = _diagnose(ade[sel], ch[sel], sc[sel], names)
    return DiagnosticsReport(overall=overall, per_domain=per_domain)
