"""One Algorithm 1: ``apekit bench``'s training, ``fit_ape`` (Lightning) and ``apekit.wrap``'s
``update_router`` give bit-identical router updates on the same batch, seed and config."""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import torch
from torch.utils.data import DataLoader

import apekit
from apekit.bench.config import BenchConfig
from apekit.bench.runner import Domain, train_ape
from apekit.data.collate import collate
from apekit.routing.config import TrainingConfig
from apekit.seeding import SEED_STEP, mix_seed
from apekit.training import fit_ape, make_sampler

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "training"))
from _resume_script import RandomBatchDataset, tiny_ape  # noqa: E402

CONFIG = TrainingConfig(seed=5, lr=1e-3, router_lr=3e-3, buffer_capacity=64, router_batch_size=16,
                        router_updates_per_step=2)


def _router_after_lightning(ds, via_bench: bool, tmp: Path):
    torch.manual_seed(0)
    ape = tiny_ape(seed=0)
    if via_bench:
        domain = Domain("random", "random", ds, ds, ds)
        bench = BenchConfig(epochs=1, batch_size=len(ds), training=CONFIG)
        train_ape(ape, domain, bench, seed=CONFIG.seed, desc="", progress=False)
    else:
        fit_ape(ape, ds, None, config=CONFIG, max_epochs=1, batch_size=len(ds), out_dir=tmp, logger=False)
    return ape.router


def _router_after_wrap(ds):
    ape = tiny_ape(seed=0)
    mtr, router = ape.deep_experts[0], ape.router
    mtr.fit_data_priors(DataLoader(ds, batch_size=256, shuffle=False, collate_fn=collate))
    wrapped = apekit.wrap(mtr, encoder="encoder", rule_experts=ape.rule_experts, router=router, config=CONFIG,
                          feature_fn=lambda out, batch: out.center)
    sampler = make_sampler(len(ds), CONFIG.seed, True)
    sampler.set_epoch(0)
    batch = collate(ds.__getitems__(list(sampler)))
    opt = torch.optim.AdamW(mtr.parameters(), lr=CONFIG.lr, weight_decay=CONFIG.weight_decay)
    mtr.train()
    torch.manual_seed(mix_seed(CONFIG.seed, SEED_STEP, 0, 0))  # what the Lightning step seeds
    out = wrapped(batch)
    loss = mtr.loss(batch, out.model_output)["loss"]
    opt.zero_grad()
    loss.backward()
    opt.step()
    wrapped.update_router(batch, out)
    return router, wrapped.buffer


def test_bench_lightning_and_wrap_make_bit_identical_router_updates(tmp_path):
    torch.set_num_threads(1)
    ds = RandomBatchDataset(8, seed=3)
    initial = copy.deepcopy(tiny_ape(seed=0).router.state_dict())
    r_fit = _router_after_lightning(ds, False, tmp_path / "fit")
    r_bench = _router_after_lightning(ds, True, tmp_path / "bench")
    r_wrap, buffer = _router_after_wrap(ds)
    assert len(buffer) == 8
    moved = [k for k, v in r_fit.state_dict().items() if not torch.equal(v, initial[k])]
    assert moved, "the router did not learn at all"
    for name, ref in r_fit.state_dict().items():
        assert torch.equal(ref, r_bench.state_dict()[name]), f"bench differs from fit_ape at {name}"
        assert torch.equal(ref, r_wrap.state_dict()[name]), f"wrap differs from fit_ape at {name}"
