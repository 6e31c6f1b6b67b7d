"""APE training on PyTorch Lightning: Algorithm 1 (:class:`APELightningModule`), atomic
checkpoints with exact resume (:class:`APECheckpoint`, :class:`ResumableDataLoader`), DDP, and
the :func:`fit_ape` / :func:`validate_ape` entry points.

Importing this package imports ``pytorch_lightning`` (``import apekit`` alone does not).
"""

from apekit.routing.config import TrainingConfig
from apekit.training.checkpoint_callback import APECheckpoint
from apekit.training.fit import APEDataModule, build_trainer, fit_ape, resolve_strategy, validate_ape
from apekit.training.lightning_module import APELightningModule, load_ape_module, sample_metrics
from apekit.training.sampler import (
    EpochSeededSampler,
    ResumableDataLoader,
    ShardedEpochSeededSampler,
    make_sampler,
)
from apekit.seeding import mix_seed

__all__ = [
    "APECheckpoint", "APEDataModule", "APELightningModule", "EpochSeededSampler", "ResumableDataLoader",
    "ShardedEpochSeededSampler", "TrainingConfig", "build_trainer", "fit_ape",
    "load_ape_module", "make_sampler", "mix_seed", "resolve_strategy", "sample_metrics", "validate_ape",
]
