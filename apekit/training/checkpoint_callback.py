"""Atomic checkpoints at every epoch end and on interruption.

:class:`APECheckpoint` (a Lightning ``Checkpoint`` callback, run after the module's
``on_train_epoch_end``) writes ``last.ckpt`` and ``epoch=NNN.ckpt`` (a hard link) every epoch,
and ``last.ckpt`` on interruption: SIGINT / SIGTERM stop at the next step boundary, so a resumed
run continues exactly. Each save writes ``.<name>.tmp`` and ``os.replace``s it over the target,
so a crash leaves the previous checkpoint whole; under DDP the ranks agree on a stop request.
Details: ``docs/training.md`` (Checkpoints).
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import threading
from pathlib import Path
from typing import Any, Dict, Optional, Union

import pytorch_lightning as pl
import torch
from pytorch_lightning.callbacks import Checkpoint
from pytorch_lightning.utilities.exceptions import SIGTERMException

log = logging.getLogger(__name__)

LAST = "last.ckpt"


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class APECheckpoint(Checkpoint):
    """Writes ``last.ckpt`` / ``epoch=NNN.ckpt`` atomically (see the module docstring).

    Args:
        dirpath: output directory.
        save_epoch_files: also keep ``epoch=NNN.ckpt`` for every epoch.
        save_on_exception: write ``last.ckpt`` when fit stops with an exception between steps.
        handle_sigint: turn the first Ctrl+C into a stop at the next step boundary.

    Attributes:
        last_path: ``dirpath / "last.ckpt"``.
        saves: number of checkpoints written by this callback in this process.
    """

    def __init__(self, dirpath: Union[str, Path], *, save_epoch_files: bool = True, save_on_exception: bool = True,
                 handle_sigint: bool = True) -> None:
        self.dirpath = Path(dirpath)
        self.save_epoch_files = bool(save_epoch_files)
        self.save_on_exception = bool(save_on_exception)
        self.handle_sigint = bool(handle_sigint)
        self.saves = 0
        self._stop_requested = False
        self._deferred_sigterm = False
        self._stopping = False
        self._old_sigint: Any = None
        self._installed = False
        self._last_saved_step: Optional[int] = None

    @property
    def last_path(self) -> Path:
        return self.dirpath / LAST

    def epoch_path(self, epoch: int) -> Path:
        return self.dirpath / f"epoch={int(epoch):03d}.ckpt"

    # ------------------------------------------------------------------ saving
    def save(self, trainer: "pl.Trainer", path: Union[str, Path], *, also: Optional[Path] = None) -> Path:
        """Atomically write the trainer's checkpoint to ``path`` (and ``also``); every rank must call."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp")
        if trainer.is_global_zero:
            path.parent.mkdir(parents=True, exist_ok=True)
        try:
            trainer.save_checkpoint(tmp, weights_only=False)  # False: the full training state
        except BaseException:
            if trainer.is_global_zero and tmp.exists():
                tmp.unlink()
            raise
        if trainer.is_global_zero:
            _fsync_file(tmp)
            if also is not None:
                extra = also.with_name(f".{also.name}.tmp")
                if extra.exists():
                    extra.unlink()
                try:
                    os.link(tmp, extra)
                except OSError:
                    shutil.copyfile(tmp, extra)
                    _fsync_file(extra)
                os.replace(extra, also)
            os.replace(tmp, path)
            _fsync_dir(path.parent)
        trainer.strategy.barrier("apekit-checkpoint")
        self.saves += 1
        self._last_saved_step = int(trainer.global_step)
        return path

    # ------------------------------------------------------------------ hooks
    def on_train_start(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule") -> None:
        # installed here, after Lightning's signal connector recorded the handlers it restores
        if self.handle_sigint and not self._installed and threading.current_thread() is threading.main_thread():
            self._stop_requested = self._deferred_sigterm = False
            self._old_sigint = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._on_sigint)
            self._installed = True

    def on_train_end(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule") -> None:
        self._restore_sigint()

    def teardown(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule", stage: str) -> None:
        self._restore_sigint()

    def _restore_sigint(self) -> None:
        if self._installed and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self._old_sigint if self._old_sigint is not None else signal.default_int_handler)
            self._installed = False

    def _on_sigint(self, signum: int, frame: Any) -> None:
        if self._stop_requested:
            raise KeyboardInterrupt  # second Ctrl+C: stop now
        self._stop_requested = True
        log.warning("interrupt received: finishing the current step, then saving %s (Ctrl+C again to abort now)",
                    self.last_path)

    def _check_stop(self, trainer: "pl.Trainer", *, defer: bool = False) -> None:
        """Raise if a stop was requested on any rank (collective under DDP). ``defer``: only
        remember it (the last batch of an epoch: stop after the epoch-end save instead, since
        Lightning does not replay epoch-end hooks when resuming from the last batch)."""
        sigterm = bool(getattr(trainer, "received_sigterm", False))
        flag = int(self._stop_requested) | (int(sigterm) << 1)
        if trainer.world_size > 1 and torch.distributed.is_initialized():
            t = torch.tensor([flag & 1, flag >> 1], dtype=torch.int64, device=trainer.strategy.root_device)
            torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
            flag = int(t[0]) | (int(t[1]) << 1)
        if flag and defer:
            self._stop_requested = self._stop_requested or bool(flag & 1)
            self._deferred_sigterm = bool(flag >> 1)
            return
        flag |= int(self._deferred_sigterm) << 1
        if flag:
            self._stopping = True
            if flag & 1:
                raise KeyboardInterrupt("training interrupted; last.ckpt holds the state after the last full step")
            raise SIGTERMException()

    def on_train_batch_end(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule", outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        last = bool(trainer.fit_loop.epoch_loop.batch_progress.is_last_batch)
        self._check_stop(trainer, defer=last)

    def on_train_epoch_end(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule") -> None:
        if trainer.sanity_checking:
            return
        epoch = trainer.current_epoch
        self.save(trainer, self.last_path, also=self.epoch_path(epoch) if self.save_epoch_files else None)
        self._check_stop(trainer)

    def on_exception(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule", exception: BaseException) -> None:
        self._restore_sigint()
        if not self.save_on_exception or trainer.state.fn != "fit":
            return
        if getattr(pl_module, "in_training_step", False):
            log.warning("training stopped inside a step (%s); %s keeps the state of the last saved step",
                        type(exception).__name__, self.last_path)
            return
        if self._last_saved_step == int(trainer.global_step):
            return  # stopped right after a save of this very state
        if trainer.world_size > 1 and not self._stopping:
            log.warning("%s on one rank only: not saving (the other ranks cannot join the save)",
                        type(exception).__name__)
            return
        try:
            self.save(trainer, self.last_path)
            log.warning("training interrupted (%s): state saved to %s", type(exception).__name__, self.last_path)
        except Exception as err:  # noqa: BLE001 - never mask the original exception
            log.error("could not save %s after %s: %s", self.last_path, type(exception).__name__, err)

    def state_dict(self) -> Dict[str, Any]:
        return {"dirpath": str(self.dirpath)}

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        pass


__all__ = ["APECheckpoint", "LAST"]
