"""Set-level fallback (beyond the paper): a test set most of whose samples lie outside the
calibrated support is out of distribution as a whole, and every sample of it goes to the rule
expert.

A support-aware router (:class:`~apekit.routing.novelty.SupportAwareRouter`) decides per
sample: outside the support it falls back, inside it trusts the learned router. On a shift
where the deep model is wrong everywhere, the samples it scores as inside the support are not
the ones where the deep model is right; they are the ones where its error is unremarkable
(README, "Development protocol", item 7). The share of samples outside the support tells the
two kinds of shift apart: calibrated at the source's validation quantile q, about 1 − q of
in-distribution samples are outside (at q = 0.95, where the share was chosen: on the
development sources' test splits 2.5–27%, the validation split being small); on the development shifts where the router should still decide
it stayed at or below 34%, on those where the deep model fails everywhere at or above 56%.

Two set-level forms of a support entry (``apekit bench --support``):

- ``cons@set``: on a set at most ``max_share`` outside, the support-aware router's per-sample
  choices (the rule expert outside the support, the learned router inside);
- ``cons@set-only``: on such a set the learned router's own choices for every sample — the
  support score only decides, per set, whether the learned router is trusted at all.

The default APE is the composed output under ``cons@set-only`` calibrated at q = 0.99
(``mix+cons@set-only``: :mod:`apekit.routing.output_mode`; README, "Development protocol",
items 10–11 and 21).

:func:`set_fallback` applies the rule to one set (what ``apekit bench`` and ``apekit eval``
report as ``learned+<novelty>@set`` / ``@set-only``); :func:`fallback_mask` gives the samples an
entry sends to the rule expert whatever the router chose (the bench's ``APE (<deep>, mix,
<entry>)`` rows keep the composed modes for the others); :class:`SupportShareMonitor` is the
streaming form for a deployment that sees its domain batch by batch.
"""

from __future__ import annotations

from typing import NamedTuple, Union

import numpy as np
import torch

ArrayLike = Union[np.ndarray, torch.Tensor]

#: The share above which a set falls back, chosen on the development shifts only
#: (``benchmarks/dev_protocol.py``; README, "Development protocol", item 7).
DEFAULT_MAX_SHARE = 0.45


#: Suffix of a support entry (``apekit bench --support``) with the set-level fallback over the
#: per-sample support-aware choices.
SET_SUFFIX = "@set"

#: Suffix of a support entry with the set-level fallback over the learned router's own choices
#: (no per-sample fallback).
SET_ONLY_SUFFIX = "@set-only"


class SupportEntry(NamedTuple):
    """A parsed support entry: ``"cons@set-only"`` → ``SupportEntry("cons", True, False)``.

    Attributes:
        spec: the novelty families (``"cons"``, ``"knn+cons"``).
        at_set: the set-level fallback applies (``@set`` or ``@set-only``).
        per_sample: inside a set that does not fall back, samples outside the support go to the
            rule expert (False only for ``@set-only``).
    """

    spec: str
    at_set: bool
    per_sample: bool

    @property
    def support_row(self) -> str:
        """The per-sample support-aware router whose outside-the-support flags the entry reads
        (``learned+<spec>``)."""
        return f"learned+{self.spec}"

    @property
    def choice_row(self) -> str:
        """The router whose per-sample choices the entry keeps where its set does not fall back:
        ``learned+<spec>``, or ``learned`` for ``@set-only``."""
        return self.support_row if self.per_sample else "learned"

    @property
    def row(self) -> str:
        """The entry's own row name (``learned+cons@set-only``)."""
        suffix = "" if not self.at_set else (SET_SUFFIX if self.per_sample else SET_ONLY_SUFFIX)
        return self.support_row + suffix


def split_support(entry: str) -> SupportEntry:
    """The parts of a support entry: ``"cons@set"`` → ``("cons", True, True)``, ``"cons@set-only"``
    → ``("cons", True, False)``, ``"knn+cons"`` → ``("knn+cons", False, True)``. A row name
    (``"learned+cons@set"``) parses the same way, without its ``learned+``."""
    entry = str(entry)
    if entry.startswith("learned+"):
        entry = entry[len("learned+"):]
    if entry.endswith(SET_ONLY_SUFFIX):
        return SupportEntry(entry[: -len(SET_ONLY_SUFFIX)], True, False)
    if entry.endswith(SET_SUFFIX):
        return SupportEntry(entry[: -len(SET_SUFFIX)], True, True)
    return SupportEntry(entry, False, True)


def _check_share(max_share: float) -> float:
    share = float(max_share)
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"max_share must be in [0, 1], got {max_share!r}")
    return share


def set_fallback(choice: ArrayLike, outside: ArrayLike, *, rule_index: int,
                 max_share: float = DEFAULT_MAX_SHARE) -> ArrayLike:
    """``choice`` ``[N]`` unchanged, or every entry ``rule_index`` when more than ``max_share``
    of ``outside`` ``[N]`` (bool: the sample is outside the support) is true. Same type (numpy
    or torch) as ``choice``; an empty set is returned unchanged."""
    share = _check_share(max_share)
    if tuple(choice.shape) != tuple(outside.shape) or len(choice.shape) != 1:
        raise ValueError(f"choice and outside must both be [N], got {tuple(choice.shape)} and {tuple(outside.shape)}")
    if int(choice.shape[0]) == 0:
        return choice
    return _all(choice, rule_index) if set_falls_back(outside, max_share=share) else choice


def set_falls_back(outside: ArrayLike, *, max_share: float = DEFAULT_MAX_SHARE) -> bool:
    """True when more than ``max_share`` of ``outside`` ``[N]`` (bool: the sample is outside the
    support) is true: the set goes to the rule expert as a whole. False for an empty set."""
    share = _check_share(max_share)
    n = int(outside.shape[0])
    return n > 0 and float(outside.sum()) / n > share


def fallback_mask(outside: np.ndarray, *, per_sample: bool, max_share: float = DEFAULT_MAX_SHARE) -> np.ndarray:
    """``[N]`` bool: the samples a set-level entry sends to the rule expert whatever the router
    chose — every sample of a set that falls back (:func:`set_falls_back`); on a set that stays,
    the samples outside the support for ``@set`` (``per_sample``) and none for ``@set-only``.
    What the ``APE (<deep>, mix, <entry>)`` rows of ``apekit bench`` keep the rule expert for
    (the composed modes elsewhere)."""
    outside = np.asarray(outside, dtype=bool)
    if outside.ndim != 1:
        raise ValueError(f"outside must be [N], got {outside.shape}")
    return _mask(outside, per_sample=per_sample, falls_back=set_falls_back(outside, max_share=max_share))


def _mask(outside: ArrayLike, *, per_sample: bool, falls_back: bool) -> ArrayLike:
    """The rule expert's samples of a set (bool ``outside`` ``[N]``, numpy or torch, as given):
    all of them when the set ``falls_back``, else those outside (``per_sample``) or none."""
    lib = torch if isinstance(outside, torch.Tensor) else np
    if falls_back:
        return lib.ones_like(outside)
    if not per_sample:
        return lib.zeros_like(outside)
    return outside.clone() if lib is torch else outside.copy()


def _all(choice: ArrayLike, rule_index: int) -> ArrayLike:
    """``choice`` with every entry ``rule_index`` (numpy or torch, as given)."""
    if isinstance(choice, torch.Tensor):
        return torch.full_like(choice, int(rule_index))
    return np.full_like(choice, int(rule_index))


class SupportShareMonitor:
    """The streaming form of :func:`set_fallback` for one deployment domain.

    :meth:`update` adds a batch's outside-the-support flags; :attr:`falls_back` is True once at
    least ``min_samples`` samples were seen and more than ``max_share`` of them were outside.
    :meth:`route` applies it to a batch's choices.
    """

    def __init__(self, max_share: float = DEFAULT_MAX_SHARE, *, min_samples: int = 200) -> None:
        self.max_share = _check_share(max_share)
        if int(min_samples) < 1:
            raise ValueError(f"min_samples must be >= 1, got {min_samples!r}")
        self.min_samples = int(min_samples)
        self.seen = 0
        self.outside = 0

    @property
    def share(self) -> float:
        """Share of the samples seen so far that were outside the support (NaN before any)."""
        return self.outside / self.seen if self.seen else float("nan")

    @property
    def falls_back(self) -> bool:
        return self.seen >= self.min_samples and self.share > self.max_share

    def update(self, outside: ArrayLike) -> "SupportShareMonitor":
        self.seen += int(outside.shape[0])
        self.outside += int(outside.sum())
        return self

    def route(self, choice: ArrayLike, *, rule_index: int) -> ArrayLike:
        """``choice`` unchanged, or all ``rule_index`` while :attr:`falls_back`."""
        return _all(choice, rule_index) if self.falls_back else choice

    def fallback(self, outside: torch.Tensor, *, per_sample: bool = False) -> torch.Tensor:
        """``[B]`` bool, the streaming :func:`fallback_mask` of a batch: every sample while
        :attr:`falls_back`; otherwise the samples ``outside`` the support with ``per_sample``
        (``@set``) and none without (``@set-only``, the default APE). For
        :meth:`apekit.routing.ensemble.APEOutput.mixed`'s ``fallback``; call :meth:`update`
        with the batch first."""
        return _mask(torch.as_tensor(outside, dtype=torch.bool), per_sample=per_sample, falls_back=self.falls_back)
