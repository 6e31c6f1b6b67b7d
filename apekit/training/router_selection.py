"""Router checkpoint selection on source-validation regret (``TrainingConfig.router_selection``).

The router co-evolves with the deep expert, so an earlier router scored beside an earlier deep
model says little about it beside the final one. :class:`RouterSnapshots` therefore keeps the
router's weights after every validation epoch and, at the end of training, scores *every*
snapshot beside the *final* deep experts on the source's validation split: regret = mean over
samples of (error of the routed candidate − error of the best candidate), metres, in the
error the router is trained to rank by (``TrainingConfig.rank_metric``; minADE_K by default). The
snapshot with the lowest regret is restored (ties: the latest). The candidates and scene
features are computed once per validation batch; only the router runs once per snapshot.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Callable, Dict, Iterable, List, Optional

import torch

from apekit.devices import move_batch
from apekit.routing.config import ROUTER_SELECTIONS  # noqa: F401 - re-exported
from apekit.routing.ensemble import APE
from apekit.routing.ranking import candidate_rank_error, ground_truth
from apekit.typing import Batch


@dataclass
class Snapshot:
    """The router's weights (CPU copies) after the validation of ``epoch``."""

    epoch: int
    state_dict: Dict[str, torch.Tensor]


class RouterSnapshots:
    """Router weights per validation epoch and the selection among them (see the module docstring)."""

    def __init__(self) -> None:
        self.snapshots: List[Snapshot] = []

    def record(self, epoch: int, router: torch.nn.Module) -> None:
        """Keep ``router``'s current weights as the snapshot of ``epoch`` (replacing an earlier
        one of the same epoch)."""
        state = {k: v.detach().cpu().clone() for k, v in router.state_dict().items()}
        self.snapshots = [s for s in self.snapshots if s.epoch != int(epoch)] + [Snapshot(int(epoch), state)]

    @torch.no_grad()
    def regrets(self, ape: APE, batches: Iterable[Batch], *, device: torch.device,
                reduce_sum: Callable[[torch.Tensor], torch.Tensor] = lambda t: t,
                rank_metric: str = "min_ade") -> torch.Tensor:
        """``[S]`` mean validation regret (m, in ``rank_metric``'s error) of each snapshot beside
        ``ape``'s current deep experts; ``reduce_sum`` sums ``[2, S]`` (regret sum, count) over
        ranks. NaN without a valid sample."""
        router = copy.deepcopy(ape.router)
        sums = torch.zeros(2, len(self.snapshots), dtype=torch.float64)
        for batch in batches:
            batch = move_batch(batch, device)
            features, _, candidates = ape.propose(batch)
            gt, valid = ground_truth(batch)
            ade = candidate_rank_error(candidates, gt.float(), valid, rank_metric)  # [B, E]
            ok = valid.any(dim=1)
            if not bool(ok.any()):
                continue
            best = ade[ok].min(dim=1).values
            rows = torch.arange(int(ok.sum()), device=ade.device)
            for s, snap in enumerate(self.snapshots):
                router.load_state_dict(snap.state_dict)
                choice = router.score(features, batch, candidates).argmax(dim=1)[ok]
                sums[0, s] += float((ade[ok][rows, choice] - best).double().sum())
                sums[1, s] += float(ok.sum())
        total = reduce_sum(sums)
        return torch.where(total[1] > 0, total[0] / total[1].clamp(min=1), torch.full_like(total[0], float("nan")))

    def select(self, regrets: torch.Tensor) -> Optional[int]:
        """Index of the snapshot with the lowest finite regret (ties: the latest); None if none."""
        best: Optional[int] = None
        for i, r in enumerate(regrets.tolist()):
            if r == r and (best is None or r <= regrets[best]):
                best = i
        return best

    def state(self) -> List[Dict[str, object]]:
        """Plain payload for a weights-only checkpoint."""
        return [{"epoch": s.epoch, "state_dict": s.state_dict} for s in self.snapshots]

    def load(self, payload: Optional[List[Dict[str, object]]]) -> None:
        self.snapshots = [Snapshot(int(p["epoch"]), dict(p["state_dict"])) for p in (payload or [])]
