"""Router checkpoint selection on source-validation regret (``router_selection="val_regret"``):
one snapshot per validation epoch, each scored beside the final deep expert, the lowest regret
restored before the last checkpoint is written."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from apekit.routing.persistence import load_ape
from apekit.routing.ranking import candidate_rank_error, ground_truth
from apekit.training import TrainingConfig, fit_ape
from apekit.training.router_selection import RouterSnapshots

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _resume_script import RandomBatchDataset, tiny_ape  # noqa: E402

torch.set_num_threads(1)
CFG = dict(seed=0, lr=1e-3, router_lr=3e-3, buffer_capacity=64, router_batch_size=16)


def _regret(ape, dataset, rank_metric="min_ade"):
    """Mean (routed − best) ranking error over the dataset, computed independently of the module."""
    from torch.utils.data import DataLoader

    from apekit.data.collate import collate

    total, n = 0.0, 0
    ape.eval()
    with torch.no_grad():
        for batch in DataLoader(dataset, batch_size=8, collate_fn=collate):
            out = ape(batch)
            gt, valid = ground_truth(batch)
            ade = candidate_rank_error(out.candidates, gt.float(), valid, rank_metric)
            ok = valid.any(dim=1)
            rows = torch.arange(ade.shape[0])
            total += float((ade[rows, out.choice] - ade.min(dim=1).values)[ok].sum())
            n += int(ok.sum())
    return total / n


def test_val_regret_selection_restores_the_best_snapshot_and_saves_it(tmp_path):
    train = RandomBatchDataset(48, seed=0, stop_below_speed=6.0)
    val = RandomBatchDataset(24, seed=5, stop_below_speed=6.0)
    module = fit_ape(tiny_ape(seed=0), train, val, config=TrainingConfig(**CFG, router_selection="val_regret"),
                     max_epochs=3, batch_size=8, out_dir=tmp_path, logger=False)
    last = module.history[-1]
    regrets = {e: last[f"router_regret_epoch{e}"] for e in range(3)}
    chosen = last["router_selected_epoch"]
    assert len(module.router_snapshots.snapshots) == 3
    assert regrets[chosen] == min(regrets.values())
    # the restored router is that snapshot, and its regret is what was logged
    snap = {s.epoch: s for s in module.router_snapshots.snapshots}[chosen]
    for k, v in module.ape.router.state_dict().items():
        assert torch.equal(v.cpu(), snap.state_dict[k])
    assert _regret(module.ape, val) == pytest.approx(regrets[chosen], abs=1e-5)
    # last.ckpt carries the selected router (selection runs before the epoch's save)
    saved = load_ape(tmp_path / "last.ckpt")
    for k, v in saved.router.state_dict().items():
        assert torch.equal(v, snap.state_dict[k])


def test_selection_scores_regret_in_the_rank_metric(tmp_path):
    train = RandomBatchDataset(32, seed=0, stop_below_speed=6.0)
    val = RandomBatchDataset(16, seed=5, stop_below_speed=6.0)
    module = fit_ape(tiny_ape(seed=0), train, val, max_epochs=2, batch_size=8, out_dir=tmp_path, logger=False,
                     config=TrainingConfig(**CFG, rank_metric="min_ade+min_fde"))
    last = module.history[-1]
    chosen = last["router_selected_epoch"]
    assert _regret(module.ape, val, "min_ade+min_fde") == pytest.approx(last[f"router_regret_epoch{chosen}"], abs=1e-5)
    assert _regret(module.ape, val, "min_ade+min_fde") != pytest.approx(_regret(module.ape, val), abs=1e-5)


def test_last_selection_keeps_the_final_router_and_takes_no_snapshots(tmp_path):
    train = RandomBatchDataset(32, seed=0, stop_below_speed=6.0)
    val = RandomBatchDataset(16, seed=5, stop_below_speed=6.0)
    module = fit_ape(tiny_ape(seed=0), train, val, config=TrainingConfig(**CFG, router_selection="last"),
                     max_epochs=2, batch_size=8, out_dir=tmp_path, logger=False)
    assert module.router_snapshots.snapshots == []
    assert "router_selected_epoch" not in module.history[-1]


def test_selection_is_the_default_and_needs_validation_data(tmp_path):
    assert TrainingConfig().router_selection == "val_regret"
    module = fit_ape(tiny_ape(seed=0), RandomBatchDataset(16, seed=0), None, config=TrainingConfig(**CFG),
                     max_epochs=1, batch_size=8, out_dir=tmp_path, logger=False)
    assert module.router_snapshots.snapshots == []  # no validation data: nothing to select on


def test_selection_prefers_the_lowest_finite_regret_and_the_latest_on_ties():
    snaps = RouterSnapshots()
    assert snaps.select(torch.tensor([0.5, float("nan"), 0.2, 0.2, 0.9])) == 3
    assert snaps.select(torch.tensor([float("nan")])) is None
    with pytest.raises(ValueError, match="router_selection"):
        TrainingConfig(router_selection="best")
