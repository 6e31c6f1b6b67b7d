"""``fit_ape`` / ``validate_ape``: APE training and evaluation on a Lightning ``Trainer``.

Data: any map-style dataset yielding collated batches (or items :func:`apekit.data.collate.collate`
stacks), loaded by :class:`~apekit.training.sampler.ResumableDataLoader` over
:class:`~apekit.training.sampler.EpochSeededSampler`, sharded by rank under DDP. The trainer is
deterministic, checkpoints only through
:class:`~apekit.training.checkpoint_callback.APECheckpoint` (``out_dir/last.ckpt``, which
``resume=True`` continues from) and logs to ``out_dir/logs``. Distributed: ``strategy="ddp"``
(re-runs the script per rank: not from pytest or a notebook) or ``"ddp_spawn"`` (pickles the
module, datasets and callbacks). Details: ``docs/training.md`` (``fit_ape`` / ``validate_ape``).
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Union

import pytorch_lightning as pl
import torch
from torch.utils.data import Dataset

from apekit.data.collate import collate
from apekit.routing.config import TrainingConfig
from apekit.routing.ensemble import APE
from apekit.serialization import safe_load
from apekit.training.checkpoint_callback import LAST, APECheckpoint
from apekit.training.lightning_module import APELightningModule
from apekit.training.sampler import ResumableDataLoader, make_sampler

_DDP_START = {"ddp": "popen", "ddp_spawn": "spawn", "ddp_fork": "fork", "ddp_notebook": "fork"}


class APEDataModule(pl.LightningDataModule):
    """Train / validation loaders built per process (rank-aware, resumable, seeded).

    Args:
        train_dataset, val_dataset: map-style datasets (see the module docstring).
        batch_size: training batch size per process.
        val_batch_size: evaluation batch size (default: ``batch_size``).
        seed: the sampler's seed (the order of epoch e depends only on ``(seed, e)``).
        shuffle: shuffle the training set.
        num_workers: ``DataLoader`` workers (0: load in the training process).
    """

    def __init__(self, train_dataset: Optional[Dataset], val_dataset: Optional[Dataset] = None, *, batch_size: int,
                 val_batch_size: Optional[int] = None, seed: int = 0, shuffle: bool = True,
                 num_workers: int = 0) -> None:
        super().__init__()
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.train_dataset = train_dataset
        self.val_dataset = val_dataset
        self.batch_size = int(batch_size)
        self.val_batch_size = int(val_batch_size or batch_size)
        self.seed = int(seed)
        self.shuffle = bool(shuffle)
        self.num_workers = int(num_workers)

    def _loader(self, dataset: Dataset, batch_size: int, *, shuffle: bool, even: bool) -> ResumableDataLoader:
        trainer = self.trainer
        world, rank = (trainer.world_size, trainer.global_rank) if trainer is not None else (1, 0)
        sampler = make_sampler(len(dataset), self.seed, shuffle, num_replicas=world, rank=rank, even=even)
        return ResumableDataLoader(dataset, sampler=sampler, batch_size=batch_size, collate_fn=collate,
                                   num_workers=self.num_workers, persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> ResumableDataLoader:
        if self.train_dataset is None:
            raise ValueError("no training dataset")
        return self._loader(self.train_dataset, self.batch_size, shuffle=self.shuffle, even=True)

    def val_dataloader(self):
        if self.val_dataset is None:
            return []
        return self._loader(self.val_dataset, self.val_batch_size, shuffle=False, even=False)


def resolve_accelerator(accelerator: str) -> str:
    """``"auto"`` → ``"gpu"`` where CUDA is available, else ``"cpu"``; any other name as given
    (Lightning's own names: ``"cpu"``, ``"gpu"``, ``"cuda"``, ...)."""
    if accelerator == "auto":
        return "gpu" if torch.cuda.is_available() else "cpu"
    return accelerator


def resolve_strategy(strategy: Any, *, accelerator: str, devices: Any, num_nodes: int) -> Any:
    """Lightning strategy for apekit: DDP names become a ``DDPStrategy`` with the right start
    method (gloo on CPU); ``"auto"`` with several devices or nodes becomes ``"ddp"``."""
    from pytorch_lightning.strategies import DDPStrategy

    if not isinstance(strategy, str):
        return strategy
    many = (isinstance(devices, int) and devices > 1) or isinstance(devices, (list, tuple)) and len(devices) > 1
    name = "ddp" if strategy == "auto" and (many or num_nodes > 1) else strategy
    if name in _DDP_START:
        backend = "gloo" if accelerator == "cpu" else None
        # broadcast_buffers=False: DDP would broadcast module buffers in every forward, a
        # collective that hangs when validation shards have different numbers of batches;
        # apekit's experts keep no running statistics (LayerNorm), so there is nothing to sync.
        return DDPStrategy(start_method=_DDP_START[name], process_group_backend=backend, **{_no_forward_buffer_sync(): False})
    return name


def _no_forward_buffer_sync() -> str:
    """The DDP keyword that turns off the per-forward buffer broadcast (torch >= 2.13 renamed it)."""
    from torch.nn.parallel import DistributedDataParallel

    params = inspect.signature(DistributedDataParallel.__init__).parameters
    return "forward_sync_buffers" if "forward_sync_buffers" in params else "broadcast_buffers"


def _is_spawn(strategy: Any) -> bool:
    return getattr(strategy, "_start_method", "popen") in ("spawn", "fork", "forkserver")


def build_trainer(*, out_dir: Union[str, Path], max_epochs: Optional[int] = None, devices: Any = 1,
                  num_nodes: int = 1, strategy: Any = "auto", accelerator: str = "auto",
                  callbacks: Sequence[pl.Callback] = (), logger: Union[bool, Any] = True,
                  enable_progress_bar: bool = False, save_epoch_files: bool = True,
                  log_every_n_steps: int = 10, check_val_every_n_epoch: int = 1, has_val: bool = True,
                  trainer_kwargs: Optional[Dict[str, Any]] = None) -> pl.Trainer:
    """The Trainer :func:`fit_ape` uses (an :class:`APECheckpoint` in ``out_dir`` included)."""
    out_dir = Path(out_dir)
    if logger is True:
        from pytorch_lightning.loggers import CSVLogger

        logger = CSVLogger(save_dir=str(out_dir), name="logs")
    cbs = [c for c in callbacks if not isinstance(c, APECheckpoint)]
    ckpt = next((c for c in callbacks if isinstance(c, APECheckpoint)), None) or APECheckpoint(
        out_dir, save_epoch_files=save_epoch_files)
    accelerator = resolve_accelerator(accelerator)
    kwargs = dict(
        accelerator=accelerator, devices=devices, num_nodes=num_nodes,
        strategy=resolve_strategy(strategy, accelerator=accelerator, devices=devices, num_nodes=num_nodes),
        max_epochs=max_epochs, deterministic=True, use_distributed_sampler=False, num_sanity_val_steps=0,
        enable_checkpointing=True, callbacks=[*cbs, ckpt], logger=logger, enable_progress_bar=enable_progress_bar,
        enable_model_summary=False, default_root_dir=str(out_dir), log_every_n_steps=log_every_n_steps,
        check_val_every_n_epoch=check_val_every_n_epoch,
    )
    if not has_val:
        kwargs["limit_val_batches"] = 0
    kwargs.update(trainer_kwargs or {})
    return pl.Trainer(**kwargs)


def _reload(module: APELightningModule, path: Path) -> None:
    ckpt = safe_load(path)
    module.load_state_dict(ckpt["state_dict"])
    module.load_apekit_state(ckpt["apekit"], source=str(path))


def fit_ape(ape: Union[APE, APELightningModule], train_dataset: Dataset, val_dataset: Optional[Dataset] = None, *,
            config: Optional[TrainingConfig] = None, max_epochs: int, batch_size: int,
            out_dir: Union[str, Path], devices: Any = 1, num_nodes: int = 1, strategy: Any = "auto",
            accelerator: str = "auto", resume: bool = True, val_batch_size: Optional[int] = None,
            num_workers: int = 0, shuffle: bool = True, enable_progress_bar: bool = False,
            logger: Union[bool, Any] = True, callbacks: Sequence[pl.Callback] = (), save_epoch_files: bool = True,
            log_every_n_steps: int = 10, check_val_every_n_epoch: int = 1,
            trainer_kwargs: Optional[Dict[str, Any]] = None) -> APELightningModule:
    """Train an APE with Algorithm 1 for ``max_epochs`` epochs (in total, resumed epochs included).

    Args:
        ape: the ensemble, or an :class:`APELightningModule` to continue training.
        train_dataset, val_dataset: map-style datasets (validation after every
            ``check_val_every_n_epoch`` epochs; metrics in ``module.val_history``).
        config: training hyper-parameters (ignored when ``ape`` is already a module).
        max_epochs: total epochs.
        batch_size: per-process batch size.
        out_dir: where ``last.ckpt``, ``epoch=NNN.ckpt`` and ``logs/`` go.
        devices, num_nodes, strategy, accelerator: as for ``pl.Trainer`` (see the module
            docstring for DDP); ``accelerator="auto"`` (default) trains on a GPU where CUDA is
            available, else on the CPU (:func:`resolve_accelerator`).
        resume: continue from ``out_dir/last.ckpt`` if it exists.
        trainer_kwargs: extra ``pl.Trainer`` arguments (override the defaults).

    Returns:
        The trained module (on every process under ``"ddp"``; under spawn start methods, the
        caller's module reloaded from ``last.ckpt``).
    """
    if isinstance(ape, APELightningModule):
        module = ape
    else:
        module = APELightningModule(ape, config or TrainingConfig())
    out_dir = Path(out_dir)
    data = APEDataModule(train_dataset, val_dataset, batch_size=batch_size, val_batch_size=val_batch_size,
                         seed=module.config.seed, shuffle=shuffle, num_workers=num_workers)
    trainer = build_trainer(out_dir=out_dir, max_epochs=max_epochs, devices=devices, num_nodes=num_nodes,
                            strategy=strategy, accelerator=accelerator, callbacks=callbacks, logger=logger,
                            enable_progress_bar=enable_progress_bar, save_epoch_files=save_epoch_files,
                            log_every_n_steps=log_every_n_steps, check_val_every_n_epoch=check_val_every_n_epoch,
                            has_val=val_dataset is not None, trainer_kwargs=trainer_kwargs)
    last = out_dir / LAST
    ckpt_path = str(last) if resume and last.is_file() else None
    deterministic_before = torch.are_deterministic_algorithms_enabled()
    try:
        trainer.fit(module, datamodule=data, ckpt_path=ckpt_path, weights_only=True)
    finally:
        torch.use_deterministic_algorithms(deterministic_before)
    if _is_spawn(trainer.strategy) and last.is_file():
        _reload(module, last)
    return module


def validate_ape(module: APELightningModule, dataset: Dataset, *, batch_size: int, devices: Any = 1,
                 num_nodes: int = 1, strategy: Any = "auto", accelerator: str = "auto", num_workers: int = 0,
                 out_dir: Union[str, Path, None] = None, trainer_kwargs: Optional[Dict[str, Any]] = None
                 ) -> Dict[str, float]:
    """Evaluate ``module`` on ``dataset`` (sharded over processes without padding; sums and
    counts reduced over ranks) and return ``module.validation_metrics``: ``val/minADE{K}``,
    ``val/minFDE{K}`` (routed), ``val/oracle_...``, ``val/routing_accuracy``, per expert
    ``val/<name>_minADE{K}``, ``val/<name>_minFDE{K}``, ``val/share_<name>``, ``val/num_samples``."""
    data = APEDataModule(None, dataset, batch_size=batch_size, num_workers=num_workers)
    accelerator = resolve_accelerator(accelerator)
    kwargs = dict(accelerator=accelerator, devices=devices, num_nodes=num_nodes,
                  strategy=resolve_strategy(strategy, accelerator=accelerator, devices=devices, num_nodes=num_nodes),
                  deterministic=True, use_distributed_sampler=False, logger=False, enable_checkpointing=False,
                  enable_progress_bar=False, enable_model_summary=False,
                  default_root_dir=None if out_dir is None else str(out_dir))
    kwargs.update(trainer_kwargs or {})
    trainer = pl.Trainer(**kwargs)
    if _is_spawn(trainer.strategy):
        raise ValueError("validate_ape needs a strategy whose processes share the caller's module "
                         "(single process or strategy='ddp'); spawn start methods lose the metrics")
    deterministic_before = torch.are_deterministic_algorithms_enabled()
    try:
        trainer.validate(module, datamodule=data, verbose=False)
    finally:
        torch.use_deterministic_algorithms(deterministic_before)
    return dict(module.validation_metrics)


__all__ = ["fit_ape", "validate_ape", "build_trainer", "resolve_strategy", "APEDataModule"]
