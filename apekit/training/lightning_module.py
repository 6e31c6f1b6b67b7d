"""APE training on PyTorch Lightning: Algorithm 1 with manual optimisation.

:class:`APELightningModule` holds an :class:`~apekit.routing.ensemble.APE` and runs
:class:`~apekit.routing.concurrent.ConcurrentTrainer`'s step on every training batch, with two
AdamW optimisers (deep experts, router) and a ``StepLR`` each, stepped once per epoch. Every
step seeds the global RNG from ``(seed, step, rank)``; checkpoints carry the buffer, its
generator, the step counter, the running sums and the history, so a resumed run ends with
bit-identical weights. DDP averages gradients by hand (one ``all_reduce`` per optimiser step).
Details: ``docs/training.md``.
"""

from __future__ import annotations

import copy
import math
import os
from functools import partial
from typing import Any, Dict, List, Optional, Sequence, Union

import pytorch_lightning as pl
import torch

from apekit.errors import CheckpointError
from apekit.routing.concurrent import ConcurrentTrainer, OptimizerStep
from apekit.routing.config import TrainingConfig
from apekit.routing.ensemble import APE, APEOutput
from apekit.routing.persistence import TRAINING_FORMAT as CHECKPOINT_FORMAT
from apekit.routing.persistence import ape_from_spec, ape_spec, plain
from apekit.routing.ranking import candidate_min_ade, candidate_min_fde, ground_truth, oracle_choice
from apekit.modes import evaluation_mode
from apekit.optim import adamw
from apekit.seeding import SEED_STEP, mix_seed
from apekit.training.router_selection import RouterSnapshots
from apekit.typing import Batch


# --------------------------------------------------------------------------- validation metrics (torch)
def sample_metrics(out: APEOutput, batch: Batch) -> Dict[str, torch.Tensor]:
    """Per-sample metrics of one batch (all ``[B]`` unless noted).

    ``valid`` (a future step exists), ``ade`` / ``fde`` ``[B, E]`` minADE_K / minFDE_K of each
    candidate, ``routed_ade`` / ``routed_fde`` of the APE's choice, ``oracle_ade`` /
    ``oracle_fde`` of the per-sample best candidate by minADE_K (ties to the later candidate),
    ``correct``: the router chose a candidate as good as the oracle's (minADE_K equal).
    """
    gt, valid = ground_truth(batch)
    gt = gt.float()
    ade = candidate_min_ade(out.candidates, gt, valid)
    fde = candidate_min_fde(out.candidates, gt, valid)
    ar = torch.arange(ade.shape[0], device=ade.device)
    best = oracle_choice(ade)
    routed_ade = ade[ar, out.choice]
    return {
        "valid": valid.any(dim=1), "ade": ade, "fde": fde,
        "routed_ade": routed_ade, "routed_fde": fde[ar, out.choice],
        "oracle_ade": ade[ar, best], "oracle_fde": fde[ar, best],
        "correct": (routed_ade <= ade[ar, best]).to(ade.dtype),
        "choice": out.choice,
    }


# --------------------------------------------------------------------------- DDP gradients
def average_gradients(params: Sequence[torch.nn.Parameter], world_size: int) -> None:
    """Average ``params``' gradients over the default process group in one ``all_reduce``.

    Parameters without a gradient contribute zeros; a parameter gets a gradient afterwards iff
    some rank had one (a flag per parameter is reduced with the values).
    """
    if not params:
        return
    ref = params[0]
    parts = [p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel(), dtype=p.dtype, device=p.device)
             for p in params]
    flags = torch.tensor([p.grad is not None for p in params], dtype=ref.dtype, device=ref.device)
    flat = torch.cat(parts + [flags])
    torch.distributed.all_reduce(flat, op=torch.distributed.ReduceOp.SUM)
    flat[: flat.numel() - len(params)] /= world_size
    offset = 0
    has = flat[flat.numel() - len(params):] > 0
    for p, h in zip(params, has.tolist()):
        n = p.numel()
        if h:
            g = flat[offset : offset + n].view_as(p)
            if p.grad is None:
                p.grad = g.clone()
            else:
                p.grad.copy_(g)
        offset += n


# --------------------------------------------------------------------------- the module
class APELightningModule(pl.LightningModule):
    """Algorithm 1 as a LightningModule (see the module docstring).

    Args:
        ape: the ensemble; its primary deep expert is trained with its own ``loss``, the router
            (if trainable) with the Bradley–Terry loss on replayed footprints.
        config: training hyper-parameters.

    Attributes:
        buffer: the footprint buffer (this rank's).
        history: one dict per finished training epoch: ``epoch``, ``deep_loss`` and
            ``router_loss`` (epoch means over steps and ranks), ``lr``, ``router_lr`` (during
            that epoch), ``buffer_size`` (this rank's), ``steps`` (per process),
            ``best_<expert>`` (share of training samples where that candidate had the lowest
            minADE_K), ``predicted_<expert>`` (share the router sent there, before each
            update), ``buffer_best_<expert>`` (the ``best`` share over the buffer's footprints).
        val_history: one dict of validation metrics per validation epoch run during fit, each
            measured with that epoch's router (the last epoch's before ``router_selection``
            restores a snapshot: ``history[-1]`` then records the choice).
        router_snapshots: the :class:`~apekit.training.router_selection.RouterSnapshots`
            (empty unless ``router_selection="val_regret"`` and validation runs).
        validation_metrics: the last validation run's metrics (python floats, reduced over ranks).
        last_step_logs: the last training step's logs (``deep/...``, ``router/loss``, ``rank/...``).
    """

    def __init__(self, ape: APE, config: Optional[TrainingConfig] = None) -> None:
        super().__init__()
        self.automatic_optimization = False
        self.ape = ape
        self.config = config or TrainingConfig()
        self.core = ConcurrentTrainer(ape, self.config)
        self.buffer = self.core.buffer
        self.steps_done = 0
        self.history: List[Dict[str, float]] = []
        self.val_history: List[Dict[str, float]] = []
        self.validation_metrics: Dict[str, float] = {}
        self.last_step_logs: Dict[str, float] = {}
        self.in_training_step = False
        self._roles: List[str] = []
        self._train_keys = ["deep_loss", "router_loss", "steps", "router_steps", "samples"] + [
            f"best_{n}" for n in ape.expert_names] + [f"predicted_{n}" for n in ape.expert_names]
        self._train_sums = torch.zeros(len(self._train_keys), dtype=torch.float64)
        self._val_sums: Optional[torch.Tensor] = None
        self._val_k = 0
        self.router_snapshots = RouterSnapshots()
        self._selection: Dict[str, float] = {}

    # ------------------------------------------------------------------ pickling (ddp_spawn)
    def __getstate__(self) -> Dict[str, Any]:
        # torch.Generator does not survive multiprocessing's pickler (its state tensor is sent
        # through shared memory and fails to rebuild here): ship the state as bytes instead.
        state = super().__getstate__()
        core = copy.copy(state["core"])
        core.router_trainer = copy.copy(core.router_trainer)
        state["_generator_state"] = bytes(core.router_trainer.generator.get_state().numpy().tobytes())
        core.router_trainer.generator = None
        state["core"] = core
        return state

    def __setstate__(self, state: Dict[str, Any]) -> None:
        blob = state.pop("_generator_state", None)
        super().__setstate__(state)
        # torch's multiprocessing pickler puts tensors in shared memory, and Lightning un-shares
        # only parameters and buffers: the running sums must be this process's own
        self._train_sums = self._train_sums.clone()
        if blob is not None:
            gen = torch.Generator()
            gen.set_state(torch.frombuffer(bytearray(blob), dtype=torch.uint8).clone())
            self.core.router_trainer.generator = gen

    # ------------------------------------------------------------------ setup
    def forward(self, batch: Batch) -> APEOutput:
        return self.ape(batch)

    def setup(self, stage: str) -> None:
        if stage == "fit" and self.steps_done == 0:
            # a fresh run: each rank draws its own buffer randomness (restoring overrides this)
            self.core.router_trainer.reseed(self.global_rank)

    def on_fit_start(self) -> None:
        # a fresh run (not a resume): data priors from the whole training set, identical on every rank
        if self.steps_done > 0 or self._trainer is None:
            return
        data = getattr(self.trainer, "datamodule", None)
        dataset = getattr(data, "train_dataset", None)
        if dataset is None or not len(self.ape.deep_experts):
            return
        from torch.utils.data import DataLoader

        from apekit.data.collate import collate

        for expert in self.ape.deep_experts:
            expert.fit_data_priors(DataLoader(dataset, batch_size=256, shuffle=False, collate_fn=collate))

    def configure_optimizers(self):
        cfg = self.config
        out, self._roles = [], []
        deep = [p for p in self.ape.deep_experts.parameters() if p.requires_grad]
        if deep:
            out.append(("deep", adamw(deep, lr=cfg.lr, weight_decay=cfg.weight_decay)))
        router = [p for p in self.ape.router.parameters() if p.requires_grad]
        if self.ape.router.trainable and router:
            out.append(("router", adamw(router, lr=cfg.effective_router_lr, weight_decay=cfg.weight_decay)))
        if not out:
            raise ValueError("nothing to train: the ensemble has no deep expert and no trainable router")
        self._roles = [r for r, _ in out]
        return [{"optimizer": o,
                 "lr_scheduler": {"scheduler": torch.optim.lr_scheduler.StepLR(o, cfg.lr_step_epochs, cfg.lr_gamma),
                                  "interval": "epoch"}}
                for _, o in out]

    def _optimizers_by_role(self) -> Dict[str, Any]:
        opts = self.optimizers()
        opts = list(opts) if isinstance(opts, (list, tuple)) else [opts]
        return dict(zip(self._roles, opts))

    def _schedulers(self) -> list:
        s = self.lr_schedulers()
        if s is None:
            return []
        return list(s) if isinstance(s, (list, tuple)) else [s]

    def current_lrs(self) -> Dict[str, float]:
        """Learning rate of each optimiser (``lr``, ``router_lr``) right now."""
        names = {"deep": "lr", "router": "router_lr"}
        return {names[r]: float(getattr(o, "optimizer", o).param_groups[0]["lr"])
                for r, o in self._optimizers_by_role().items()}

    # ------------------------------------------------------------------ training
    def on_train_epoch_start(self) -> None:
        self._train_sums.zero_()

    def training_step(self, batch: Batch, batch_idx: int) -> None:
        self.in_training_step = True  # stays True if the step raises: its state is then unsafe to save
        torch.manual_seed(mix_seed(self.config.seed, SEED_STEP, self.steps_done, self.global_rank))
        self.buffer.device = self.device
        opts = self._optimizers_by_role()
        step = partial(OptimizerStep, grad_clip=self.config.grad_clip, before_step=self._average_gradients)
        self.core.deep_optimizer = step(opts["deep"]) if "deep" in opts else None
        self.core.router_trainer.optimizer = step(opts["router"]) if "router" in opts else None
        logs = self.core.step(batch)
        bad = {k: v for k, v in logs.items() if not math.isfinite(v)}
        if bad:
            raise FloatingPointError(f"non-finite training loss at step {self.steps_done} (rank {self.global_rank}): "
                                     f"{bad}; {self.__class__.__name__} stops so that the last checkpoint stays valid")
        B = int(batch["batch_size"])
        self.steps_done += 1
        self.last_step_logs = logs
        s = self._train_sums
        if "deep/loss" in logs:
            s[0] += logs["deep/loss"]
        if "router/loss" in logs:
            s[1] += logs["router/loss"]
            s[3] += 1
        s[2] += 1
        s[4] += B
        E = len(self.ape.expert_names)
        for i, name in enumerate(self.ape.expert_names):
            s[5 + i] += logs.get(f"rank/best_{name}", 0.0) * B
            s[5 + E + i] += logs.get(f"rank/predicted_{name}", float("nan")) * B
        shown = {f"train/{k.replace('/', '_')}": v for k, v in logs.items() if k in ("deep/loss", "router/loss")}
        if shown:
            self.log_dict(shown, on_step=True, on_epoch=False, batch_size=B, prog_bar=True)
        self.in_training_step = False
        return None

    def on_train_epoch_end(self) -> None:
        totals = self._reduce_sum(self._train_sums)
        t = dict(zip(self._train_keys, totals.tolist()))
        world = self._trainer.world_size if self._trainer is not None else 1
        entry = {"epoch": int(self.current_epoch), "steps": int(t["steps"]) // max(world, 1),
                 "deep_loss": t["deep_loss"] / t["steps"] if t["steps"] else float("nan"),
                 "router_loss": t["router_loss"] / t["router_steps"] if t["router_steps"] else float("nan"),
                 "buffer_size": len(self.buffer), **self.current_lrs()}
        for name in self.ape.expert_names:
            entry[f"best_{name}"] = t[f"best_{name}"] / t["samples"] if t["samples"] else float("nan")
            entry[f"predicted_{name}"] = t[f"predicted_{name}"] / t["samples"] if t["samples"] else float("nan")
        for name, share in self.core.router_trainer.buffer_best_shares(self.ape.expert_names).items():
            entry[f"buffer_best_{name}"] = share
        entry.update(self._selection)
        self._selection = {}
        self.history.append(entry)
        logged = {f"epoch/{k}": float(v) for k, v in entry.items() if k != "epoch" and math.isfinite(float(v))}
        self.log_dict(logged, on_step=False, on_epoch=True, sync_dist=True)
        for sched in self._schedulers():
            sched.step()

    def _average_gradients(self, params: Sequence[torch.nn.Parameter]) -> None:
        trainer = self._trainer
        if trainer is not None and trainer.world_size > 1 and torch.distributed.is_initialized():
            average_gradients(params, trainer.world_size)

    def _reduce_sum(self, t: torch.Tensor) -> torch.Tensor:
        trainer = self._trainer
        if trainer is None or trainer.world_size <= 1:
            return t.clone()
        dev = self.device
        return trainer.strategy.reduce(t.to(dev), reduce_op="sum").to(t.device)

    # ------------------------------------------------------------------ validation
    def _val_keys(self) -> List[str]:
        keys = ["count", "minADE", "minFDE", "oracle_minADE", "oracle_minFDE", "routing_accuracy", "regret"]
        for n in self.ape.expert_names:
            keys += [f"{n}_minADE", f"{n}_minFDE", f"share_{n}"]
        return keys

    def on_validation_epoch_start(self) -> None:
        self._val_sums = torch.zeros(len(self._val_keys()), dtype=torch.float64, device=self.device)

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        out = self.ape(batch)
        m = sample_metrics(out, batch)
        self._val_k = int(out.candidates.probabilities.shape[-1])
        w = m["valid"].double()
        E = len(self.ape.expert_names)
        onehot = torch.nn.functional.one_hot(m["choice"], E).double()
        per_sample = [m["routed_ade"], m["routed_fde"], m["oracle_ade"], m["oracle_fde"], m["correct"],
                      m["routed_ade"] - m["oracle_ade"]]
        ok = w > 0  # a sample without a valid step has NaN metrics: it contributes nothing
        masked = lambda v: torch.where(ok, v.double(), torch.zeros_like(w))  # noqa: E731
        cols = [w] + [masked(v) for v in per_sample]
        for e in range(E):
            cols += [masked(m["ade"][:, e]), masked(m["fde"][:, e]), onehot[:, e] * w]
        self._val_sums += torch.stack(cols, dim=1).sum(dim=0)

    def on_validation_epoch_end(self) -> None:
        assert self._val_sums is not None
        totals = self._reduce_sum(self._val_sums).tolist()
        sums = dict(zip(self._val_keys(), totals))
        n, K = sums.pop("count"), self._val_k
        metrics: Dict[str, float] = {"val/num_samples": n}
        for key, v in sums.items():
            name = key
            if key.endswith("minADE") or key.endswith("minFDE"):
                name = f"{key}{K}"
            metrics[f"val/{name}"] = v / n if n else float("nan")
        self.validation_metrics = metrics
        if self._trainer is not None and not self.trainer.sanity_checking:
            if self.trainer.state.fn == "fit":
                self.val_history.append({"epoch": int(self.current_epoch), **metrics})
                self._select_router()
            self.log_dict({k: float(v) for k, v in metrics.items() if math.isfinite(v)}, on_step=False,
                          on_epoch=True, sync_dist=True)

    def _select_router(self) -> None:
        """``router_selection="val_regret"``: snapshot the router after this validation; after
        the last epoch's, restore the snapshot with the lowest validation regret beside the
        final deep experts (before the epoch's checkpoint is written, so ``last.ckpt`` holds
        it). The choice is logged in this epoch's ``history`` entry: ``router_selected_epoch``
        and ``router_regret_epoch<e>`` (m)."""
        if self.config.router_selection != "val_regret" or not self.ape.router.trainable:
            return
        self.router_snapshots.record(int(self.current_epoch), self.ape.router)
        max_epochs = self.trainer.max_epochs
        if max_epochs is None or int(self.current_epoch) + 1 < int(max_epochs):
            return
        loaders = self.trainer.val_dataloaders
        loaders = loaders if isinstance(loaders, (list, tuple)) else [loaders]
        batches = (b for loader in loaders for b in loader)
        with evaluation_mode(self.ape):
            regrets = self.router_snapshots.regrets(self.ape, batches, device=self.device, reduce_sum=self._reduce_sum,
                                                    rank_metric=self.config.rank_metric)
        best = self.router_snapshots.select(regrets)
        if best is None:
            return
        chosen = self.router_snapshots.snapshots[best]
        self.ape.router.load_state_dict(chosen.state_dict)
        self._selection = {"router_selected_epoch": chosen.epoch,
                           **{f"router_regret_epoch{s.epoch}": float(r)
                              for s, r in zip(self.router_snapshots.snapshots, regrets.tolist())}}

    def predict_step(self, batch: Batch, batch_idx: int) -> APEOutput:
        return self.ape(batch)

    # ------------------------------------------------------------------ checkpoints
    def _rank_state(self) -> Dict[str, Any]:
        return {**self.core.router_trainer.state_dict(),
                "train_sums": self._train_sums.clone()}

    def _gather_objects(self, obj: Any) -> List[Any]:
        trainer = self._trainer
        if trainer is None or trainer.world_size <= 1 or not torch.distributed.is_initialized():
            return [obj]
        out: List[Any] = [None] * trainer.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    def apekit_state(self) -> Dict[str, Any]:
        """The ``checkpoint["apekit"]`` payload (collective under DDP: call on every rank)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.to_dict(),
            "spec": ape_spec(self.ape),
            "steps_done": int(self.steps_done),
            "history": plain(self.history, "history"),
            "val_history": plain(self.val_history, "val_history"),
            "ranks": self._gather_objects(self._rank_state()),
            "router_snapshots": self.router_snapshots.state(),
        }

    def load_apekit_state(self, state: Dict[str, Any], *, source: str = "<checkpoint>") -> None:
        """Restore :meth:`apekit_state` (this rank's buffer/generator; with another world size,
        rank r takes saved rank ``r % saved_world_size``)."""
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{source} has no apekit training state ({CHECKPOINT_FORMAT})")
        ranks = state["ranks"]
        mine = ranks[self.global_rank % len(ranks)]
        self.core.router_trainer.load_state_dict(mine)
        sums = mine["train_sums"]
        if sums.shape == self._train_sums.shape:
            self._train_sums = sums.clone().to(torch.float64)
        self.steps_done = int(state["steps_done"])
        self.history = [dict(h) for h in state.get("history", [])]
        self.val_history = [dict(h) for h in state.get("val_history", [])]
        self.router_snapshots.load(state.get("router_snapshots"))

    def on_save_checkpoint(self, checkpoint: Dict[str, Any]) -> None:
        checkpoint["apekit"] = self.apekit_state()

    def on_load_checkpoint(self, checkpoint: Dict[str, Any]) -> None:
        if "apekit" in checkpoint:
            self.load_apekit_state(checkpoint["apekit"])


def load_ape_module(path: Union[str, os.PathLike], *, config: Optional[TrainingConfig] = None,
                    ape: Optional[APE] = None) -> APELightningModule:
    """An :class:`APELightningModule` from a checkpoint written during :func:`fit_ape`, read with
    ``weights_only=True``. The ensemble is rebuilt from the stored registry names and
    configurations unless ``ape`` is given; the training config is the stored one unless
    ``config`` is given. Buffer, generator, step counter and history are restored too."""
    from apekit.serialization import safe_load

    ckpt = safe_load(path)
    state = ckpt.get("apekit") if isinstance(ckpt, dict) else None
    if state is None or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not an apekit training checkpoint ({CHECKPOINT_FORMAT})")
    ape = ape if ape is not None else ape_from_spec(state["spec"], source=str(path))
    module = APELightningModule(ape, config or TrainingConfig.from_dict(state["config"]))
    try:
        module.load_state_dict(ckpt["state_dict"])
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not match the ensemble: {err}") from err
    module.load_apekit_state(state, source=str(path))
    return module


__all__ = ["APELightningModule", "load_ape_module", "sample_metrics", "average_gradients", "CHECKPOINT_FORMAT"]
