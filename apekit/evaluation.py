"""Run experts and routers over a dataset and score them with the official metrics.

:func:`collect` runs an :class:`~apekit.routing.ensemble.APE` (its candidates) and any number of
routers over a loader once, keeping per-sample arrays (numpy): candidates ``[N, E, K, F, 2]``,
their probabilities ``[N, E, K]``, each router's choices ``[N]`` and scores ``[N, E]``, and the
ground truth with what the Waymo metrics need (headings, current velocity, types).

:func:`score` evaluates any ``[N, K, F, 2]`` prediction against a :class:`Collected` under a
named convention (:func:`apekit.metrics.suite.evaluate`).

Ground-truth headings for Waymo's miss box come from the raw world-frame track
(``center_gt_trajs_src`` column 6) minus the centre agent's current heading.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Tuple

import numpy as np
import torch

from apekit.devices import module_device, move_batch
from apekit.metrics import torch_displacement as tdisp
from apekit.metrics.inputs import to_numpy
from apekit.metrics.suite import MetricResult, evaluate
from apekit.routing.ensemble import APE
from apekit.routing.base import Candidates, Router
from apekit.routing.ranking import candidate_min_ade, ground_truth
from apekit.routing.output_mode import MIX, MIX_SCORES, compose_output, fallback_for, parse_output
from apekit.routing.set_fallback import DEFAULT_MAX_SHARE
from apekit.typing import Batch


@dataclass
class Collected:
    """Per-sample arrays of one evaluation pass (N samples, E candidates)."""

    names: Tuple[str, ...]
    trajectories: np.ndarray  # [N, E, K, F, 2]
    probabilities: np.ndarray  # [N, E, K]
    min_ade: np.ndarray  # [N, E] minADE_K (UniTraj convention) per candidate
    gt: np.ndarray  # [N, F, 2]
    gt_valid: np.ndarray  # [N, F]
    gt_heading: np.ndarray  # [N, F]
    gt_velocity: np.ndarray  # [N, F, 2]
    current_velocity: np.ndarray  # [N, 2]
    object_type: np.ndarray  # [N]
    trajectory_type: np.ndarray  # [N]
    dataset: np.ndarray  # [N] str
    dt_s: float
    choices: Dict[str, np.ndarray] = field(default_factory=dict)  # router → [N]
    scores: Dict[str, np.ndarray] = field(default_factory=dict)  # router → [N, E]
    outside_support: Dict[str, np.ndarray] = field(default_factory=dict)  # support-aware router → [N] bool

    def __len__(self) -> int:
        return int(self.gt.shape[0])

    def candidate(self, name: str) -> Tuple[np.ndarray, np.ndarray]:
        """``(trajectories [N, K, F, 2], probabilities [N, K])`` of one expert."""
        e = self.names.index(name)
        return self.trajectories[:, e], self.probabilities[:, e]

    def candidates_tensor(self) -> Candidates:
        """The stacked candidates as torch :class:`~apekit.routing.base.Candidates` (CPU)."""
        return Candidates(torch.from_numpy(self.trajectories), torch.from_numpy(self.probabilities), self.names)

    def routed(self, router: str) -> Tuple[np.ndarray, np.ndarray]:
        """The routed prediction of a router: the chosen candidate per sample."""
        c = self.choices[router]
        ar = np.arange(len(self))
        return self.trajectories[ar, c], self.probabilities[ar, c]

    def output(self, name: str, *, k: Optional[int] = None,
               max_share: float = DEFAULT_MAX_SHARE) -> Tuple[np.ndarray, np.ndarray]:
        """``(trajectories [N, k, F, 2], probabilities [N, k])`` of an output name
        (:mod:`apekit.routing.output_mode`): a router's routed prediction (:meth:`routed`) for
        ``learned``, ``learned+cons@set``, ...; for ``mix`` / ``mix+<entry>`` the composed modes
        under the learned router's scores, the rule expert where the entry falls back over this
        set (``max_share``: the set-level share; ``k``: output modes, None = the candidates')."""
        spec = parse_output(name)
        if spec.compose != MIX:
            return self.routed(name)
        if MIX_SCORES not in self.scores:
            raise KeyError(f"output {name!r} mixes under the {MIX_SCORES!r} router's scores, not collected here")
        entry = spec.support
        outside = None if entry is None else self.outside_support.get(entry.support_row)
        if entry is not None and outside is None:
            raise KeyError(f"output {name!r} needs the outside-the-support flags of {entry.support_row!r}, "
                           f"collected: {sorted(self.outside_support)}")
        mask = fallback_for(entry, outside, max_share=max_share)
        out = compose_output(self.candidates_tensor(), torch.from_numpy(self.scores[MIX_SCORES]), k,
                             fallback=None if mask is None else torch.from_numpy(mask))
        return out.trajectories.numpy(), out.probabilities.numpy()

    def per_sample_min_ade(self, name: str, *, k: Optional[int] = None,
                           max_share: float = DEFAULT_MAX_SHARE) -> np.ndarray:
        """``[N]`` minADE_K (metres, NaN without a valid step) of :meth:`output` ``name``: the
        chosen candidate's entry of :attr:`min_ade` for a router, the composed modes' own
        (same convention and precision) for ``mix`` / ``mix+<entry>``."""
        if parse_output(name).compose != MIX:
            return self.min_ade[np.arange(len(self)), self.choices[name]]
        return self.prediction_min_ade(self.output(name, k=k, max_share=max_share)[0])

    def prediction_min_ade(self, trajectories: np.ndarray) -> np.ndarray:
        """``[N]`` minADE_K (metres, NaN without a valid step) of any prediction ``[N, K, F, 2]``
        against this set's ground truth, in :attr:`min_ade`'s convention and precision."""
        traj = torch.from_numpy(trajectories)
        return to_numpy(tdisp.min_ade(traj, torch.from_numpy(self.gt).to(traj.dtype), torch.from_numpy(self.gt_valid)))

    def has_output(self, name: str) -> bool:
        """Whether :meth:`output` can give ``name`` from what was collected."""
        spec = parse_output(name)
        if spec.compose != MIX:
            return name in self.choices
        return MIX_SCORES in self.scores and (spec.support is None or spec.support.support_row in self.outside_support)

    def subset(self, mask: np.ndarray) -> "Collected":
        idx = np.flatnonzero(mask)
        pick = lambda a: a[idx]  # noqa: E731
        return Collected(
            self.names, pick(self.trajectories), pick(self.probabilities), pick(self.min_ade), pick(self.gt),
            pick(self.gt_valid), pick(self.gt_heading), pick(self.gt_velocity), pick(self.current_velocity),
            pick(self.object_type), pick(self.trajectory_type), pick(self.dataset), self.dt_s,
            {k: pick(v) for k, v in self.choices.items()}, {k: pick(v) for k, v in self.scores.items()},
            {k: pick(v) for k, v in self.outside_support.items()},
        )

    @staticmethod
    def concat(parts: List["Collected"]) -> "Collected":
        first = parts[0]
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts], axis=0)  # noqa: E731
        return Collected(
            first.names, cat("trajectories"), cat("probabilities"), cat("min_ade"), cat("gt"), cat("gt_valid"),
            cat("gt_heading"), cat("gt_velocity"), cat("current_velocity"), cat("object_type"),
            cat("trajectory_type"), cat("dataset"), first.dt_s,
            {k: np.concatenate([p.choices[k] for p in parts]) for k in first.choices},
            {k: np.concatenate([p.scores[k] for p in parts]) for k in first.scores},
            {k: np.concatenate([p.outside_support[k] for p in parts]) for k in first.outside_support},
        )


def _truth(batch: Batch) -> Dict[str, np.ndarray]:
    from apekit.data.layout import FUTURE, WORLD, agent_columns_of  # the batch's named columns

    d = batch["input_dict"]
    T = d["obj_trajs"].shape[2]
    cols = agent_columns_of(d["obj_trajs"])
    gt, valid = ground_truth(batch)
    heading = d["center_gt_trajs_src"][:, T:, WORLD.heading] - d["center_objects_world"][:, WORLD.heading, None]
    heading = torch.remainder(heading + torch.pi, 2 * torch.pi) - torch.pi
    rows = torch.arange(gt.shape[0], device=gt.device)
    return {
        "gt": to_numpy(gt).astype(np.float32),
        "gt_valid": to_numpy(valid),
        "gt_heading": to_numpy(heading).astype(np.float32),
        "gt_velocity": to_numpy(d["center_gt_trajs"][..., FUTURE.velocity]).astype(np.float32),
        "current_velocity": to_numpy(d["obj_trajs"][rows, d["track_index_to_predict"], -1, cols.velocity]),
        "object_type": to_numpy(d["center_objects_type"]),
        "trajectory_type": to_numpy(d["trajectory_type"]),
        "dataset": np.asarray(d["dataset_name"]),
    }


@torch.no_grad()
def collect(ape: APE, batches: Iterable[Batch], routers: Optional[Dict[str, Router]] = None) -> Collected:
    """Run ``ape``'s experts once per batch and every router in ``routers`` (default: the
    APE's own router under its name) on the same candidates. Batches are moved to the APE's
    device; what is collected is numpy (CPU)."""
    ape.eval()
    device = module_device(ape)
    routers = routers if routers is not None else {ape.router.name: ape.router}
    parts: List[Collected] = []
    dt = 0.1
    for batch in batches:
        batch = move_batch(batch, device)
        features, _, cands = ape.propose(batch)
        t = _truth(batch)
        gt, valid = ground_truth(batch)
        ade = candidate_min_ade(cands, gt.to(cands.trajectories.dtype), valid)
        choices, scores, outside = {}, {}, {}
        for name, router in routers.items():
            router.eval()
            dec = router.select(features, batch, cands)
            choices[name] = to_numpy(dec.choice)
            scores[name] = to_numpy(dec.scores.float())
            if dec.outside_support is not None:
                outside[name] = to_numpy(dec.outside_support).astype(bool)
        dt = float(batch["input_dict"]["dt_s"][0]) if "dt_s" in batch["input_dict"] else dt
        parts.append(Collected(
            cands.names, to_numpy(cands.trajectories), to_numpy(cands.probabilities), to_numpy(ade),
            t["gt"], t["gt_valid"], t["gt_heading"], t["gt_velocity"], t["current_velocity"], t["object_type"],
            t["trajectory_type"], t["dataset"], dt, choices, scores, outside,
        ))
    if not parts:
        raise ValueError("collect got no batch")
    return Collected.concat(parts)


def score(pred: np.ndarray, probs: np.ndarray, data: Collected, *, convention: str = "waymo", k: int = 6) -> MetricResult:
    """Official metrics of ``pred`` ``[N, K, F, 2]`` / ``probs`` ``[N, K]`` on ``data``."""
    return evaluate(
        pred, probs, data.gt, data.gt_valid, convention=convention, k=k, gt_heading=data.gt_heading,
        current_velocity=data.current_velocity, object_type=data.object_type,
        trajectory_type=data.trajectory_type, gt_velocity=data.gt_velocity, dt_s=data.dt_s,
    )
