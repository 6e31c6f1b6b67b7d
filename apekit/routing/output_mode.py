"""What the ensemble outputs from its router's scores: one home for the argmax and the composed
("mix") output, under an optional support entry.

An *output name* is what ``apekit bench`` labels a row with and ``apekit predict --router``
takes:

- ``learned``, ``learned+<entry>`` (``learned+cons@set``): argmax routing, the router's chosen
  candidate per sample (the paper's APE; the entry's support-aware or set-level router chooses);
- ``mix``: the K output modes composed from every candidate's modes under the learned router's
  scores (:func:`apekit.routing.mixing.mix_candidates`; the paper's future work);
- ``mix+<entry>`` (``mix+cons@set-only``, the default APE): the composed modes, except where the
  entry falls back — there the rule expert's own prediction (:func:`fallback_for`).

:func:`compose_output` is the one function that builds a composed output; ``apekit bench``'s
``APE (<deep>, mix[, <entry>])`` rows (:meth:`apekit.evaluation.Collected.output`), its ablations,
``apekit predict`` and :meth:`apekit.routing.ensemble.APEOutput.mixed` all call it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from apekit.interfaces import Prediction
from apekit.routing.base import Candidates
from apekit.routing.mixing import mix_candidates
from apekit.routing.set_fallback import DEFAULT_MAX_SHARE, SupportEntry, fallback_mask, split_support

#: Prefix of a composed output name (``mix``, ``mix+cons@set-only``).
MIX = "mix"

#: The default APE's output (README, "Development protocol", item 21): the composed modes, with
#: the whole set sent to the rule expert when more than ``set_fallback_share`` of it is outside
#: the ``cons`` support (calibrated on the source's validation split).
DEFAULT_OUTPUT = "mix+cons@set-only"

#: The router whose scores a composed output mixes under (the concurrently trained one).
MIX_SCORES = "learned"


@dataclass(frozen=True)
class OutputSpec:
    """A parsed output name: ``"mix+cons@set-only"`` → ``OutputSpec("mix", SupportEntry("cons",
    True, False))``; ``"learned+cons@set"`` → ``OutputSpec("argmax", SupportEntry("cons", True,
    True))``; ``"mix"`` → ``OutputSpec("mix", None)``.

    Attributes:
        compose: ``"mix"`` (composed modes) or ``"argmax"`` (the chosen candidate).
        support: the support entry, or None.
    """

    compose: str
    support: Optional[SupportEntry]

    @property
    def name(self) -> str:
        """The output name (``mix+cons@set-only``)."""
        head = MIX if self.compose == MIX else "learned"
        return head if self.support is None else f"{head}+{self.support.row[len('learned+'):]}"

    @property
    def inside(self) -> "OutputSpec":
        """What the output is on a set its entry does not send to the rule expert as a whole:
        ``mix+cons@set`` → ``mix+cons`` (per-sample fallback), ``mix+cons@set-only`` → ``mix``;
        the same spec without a set-level entry."""
        e = self.support
        if e is None or not e.at_set:
            return self
        return OutputSpec(self.compose, SupportEntry(e.spec, False, True) if e.per_sample else None)


def parse_output(name: str) -> OutputSpec:
    """The parts of an output name (module docstring); anything not starting with ``mix`` is an
    argmax router name (``learned``, ``learned+<entry>``, ``bootstrap``, ``oracle``, ...)."""
    name = str(name)
    if name == MIX:
        return OutputSpec(MIX, None)
    if name.startswith(MIX + "+"):
        entry = name[len(MIX) + 1:]
        if not entry:
            raise ValueError(f"bad output name {name!r}: 'mix+<support entry>', e.g. {DEFAULT_OUTPUT!r}")
        return OutputSpec(MIX, split_support(entry))
    return OutputSpec("argmax", split_support(name) if name.startswith("learned+") else None)


def is_composed(name: str) -> bool:
    """Whether ``name`` is a composed output (``mix`` or ``mix+<entry>``)."""
    return parse_output(name).compose == MIX


def fallback_for(entry: Optional[SupportEntry], outside: Optional[np.ndarray], *,
                 max_share: float = DEFAULT_MAX_SHARE) -> Optional[np.ndarray]:
    """``[N]`` bool: the samples of one set that ``entry`` sends to the rule expert whatever the
    router chose — none without an entry; the samples ``outside`` the support for a per-sample
    entry (``cons``); for a set-level one (``cons@set``, ``cons@set-only``)
    :func:`apekit.routing.set_fallback.fallback_mask` over the whole set. ``outside``: ``[N]``
    bool flags of the entry's support-aware router (needed with an entry)."""
    if entry is None:
        return None
    if outside is None:
        raise ValueError(f"support entry {entry.row!r} needs the support-aware router's outside-the-support flags")
    outside = np.asarray(outside, dtype=bool)
    if not entry.at_set:
        if outside.ndim != 1:
            raise ValueError(f"outside must be [N], got {outside.shape}")
        return outside.copy()
    return fallback_mask(outside, per_sample=entry.per_sample, max_share=max_share)


def compose_output(candidates: Candidates, scores: torch.Tensor, k: Optional[int] = None, *,
                   fallback: Optional[torch.Tensor] = None, temperature: float = 1.0) -> Prediction:
    """The composed output: :func:`~apekit.routing.mixing.mix_candidates` of ``candidates``
    (``[B, E, K, F, 2]`` metres / ``[B, E, K]``) under ``scores`` ``[B, E]``, and where
    ``fallback`` ``[B]`` (bool) is true the rule expert's (the last candidate's) own modes and
    probabilities instead. ``k``: output modes (None: the candidates' K; with a fallback it must
    be K, the rule expert's mode count). Returns ``trajectories`` ``[B, k, F, 2]``,
    ``probabilities`` ``[B, k]``."""
    K = int(candidates.probabilities.shape[2])
    k = K if k is None else int(k)
    mixed = mix_candidates(candidates, scores.detach(), k, temperature=temperature)
    if fallback is None:
        return mixed
    fallback = torch.as_tensor(fallback, dtype=torch.bool, device=mixed.trajectories.device)
    B = int(candidates.probabilities.shape[0])
    if tuple(fallback.shape) != (B,):
        raise ValueError(f"fallback must be [B] = [{B}], got {tuple(fallback.shape)}")
    if not bool(fallback.any()):
        return mixed
    if k != K:
        raise ValueError(f"a fallback to the rule expert needs k = its {K} modes, got k = {k}")
    rule_traj = candidates.trajectories[:, -1].to(mixed.trajectories.dtype)
    rule_probs = candidates.probabilities[:, -1].to(mixed.probabilities.dtype)
    traj = torch.where(fallback[:, None, None, None], rule_traj, mixed.trajectories)
    probs = torch.where(fallback[:, None], rule_probs, mixed.probabilities)
    return Prediction(trajectories=traj, probabilities=probs, expert="ape:mix")


def composed_choice(scores: np.ndarray, fallback: Optional[np.ndarray]) -> np.ndarray:
    """``[N]`` the expert a composed output leans on per sample: the one the router scores
    highest (its modes weigh most in the mix; first on ties), or the rule expert (the last)
    where ``fallback`` is true. What ``apekit predict`` writes in ``expert`` for a ``mix``
    output."""
    scores = np.asarray(scores)
    choice = np.argmax(scores, axis=1)
    if fallback is not None:
        choice = np.where(np.asarray(fallback, bool), scores.shape[1] - 1, choice)
    return choice


__all__ = ["DEFAULT_OUTPUT", "MIX", "MIX_SCORES", "OutputSpec", "compose_output", "composed_choice",
           "fallback_for", "is_composed", "parse_output"]
