"""The oracle router (plugin ``oracle``): the per-sample best candidate, for analysis only.

**It reads the future.** Its score is ``−minADE_K`` of each candidate against the batch's
ground truth (``center_gt_trajs`` / ``center_gt_trajs_mask``), so it can only run on labelled
data and is never a deployable router. It is the upper bound of every router (a router only
chooses, so no APE beats the per-sample best candidate) and the reference that
:func:`apekit.routing.diagnostics.gap_closed` measures APE against.

Ties (exactly equal minADE_K, e.g. a sample with no valid ground-truth step, where every
candidate scores 0) go to the *later* candidate — the rule expert, since APE puts deep
experts first and rules after — exactly as :func:`apekit.routing.ranking.oracle_choice` and
the router's training labels break them. :meth:`OracleRouter.select` overrides the base
class's first-on-ties argmax to match.
"""

from __future__ import annotations

from typing import Mapping, Optional

import torch

from apekit.errors import InvalidValueError, MissingFieldError
from apekit.hookspecs import hookimpl
from apekit.interfaces import SceneFeatures
from apekit.routing.base import Candidates, Router, RoutingDecision
from apekit.routing.ranking import candidate_min_ade, ground_truth
from apekit.typing import Batch

_GT_KEYS = ("center_gt_trajs", "center_gt_trajs_mask")


class OracleRouter(Router):
    """Scores each candidate by ``−minADE_K`` (metres) against the ground truth.

    Not trainable, no parameters, no configuration. ``features`` are ignored.
    """

    name = "oracle"
    trainable = False
    needs_ground_truth = True

    def __init__(self) -> None:
        super().__init__()
        self.config: dict = {}

    def min_ade(self, batch: Batch, candidates: Candidates) -> torch.Tensor:
        """``[B, E]`` minADE_K (metres) of each candidate against the batch's ground truth."""
        d = batch.get("input_dict") if isinstance(batch, Mapping) else None
        if d is None:
            raise MissingFieldError("the oracle router needs a UniTraj batch", field="input_dict")
        for key in _GT_KEYS:
            if key not in d:
                raise MissingFieldError("the oracle router reads the ground-truth future", field=f"input_dict.{key}")
        gt, valid = ground_truth(batch)
        B, E, K, F, _ = candidates.trajectories.shape
        if gt.shape[0] != B or gt.shape[1] != F:
            raise InvalidValueError(
                f"ground truth is {list(gt.shape[:2])} [B, F] but the candidates are [B={B}, F={F}]",
                field="input_dict.center_gt_trajs",
            )
        return candidate_min_ade(candidates, gt.to(candidates.trajectories), valid.to(candidates.trajectories.device))

    def score(self, features: Optional[SceneFeatures], batch: Batch, candidates: Candidates) -> torch.Tensor:
        """``[B, E]`` = ``−minADE_K`` (higher = better); 0 for every candidate of a sample with no
        valid ground-truth step (nothing to rank: the tie goes to the rule expert)."""
        return -torch.nan_to_num(self.min_ade(batch, candidates), nan=0.0)

    def select(self, features: Optional[SceneFeatures], batch: Batch, candidates: Candidates) -> RoutingDecision:
        """The lowest-minADE candidate; exact ties go to the later candidate (the rule expert)."""
        scores = self.score(features, batch, candidates)
        E = scores.shape[1]
        choice = E - 1 - torch.flip(scores, dims=[1]).argmax(dim=1)  # == oracle_choice(−scores)
        pred = candidates.take(choice)
        pred.expert = f"ape:{self.name}"
        return RoutingDecision(choice=choice, scores=scores, prediction=pred)


@hookimpl
def apekit_register_routers(registry) -> None:
    registry.register_router("oracle", OracleRouter,
                             description="per-sample best candidate by minADE (reads the ground truth; analysis only)")
