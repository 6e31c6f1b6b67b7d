"""Samplers and a data loader whose order is a pure function of (seed, epoch): exact resume.

- :class:`EpochSeededSampler`: a permutation of ``range(n)`` seeded with ``(seed, epoch)`` only.
- :class:`ShardedEpochSeededSampler`: every rank draws the same permutation and keeps positions
  ``rank, rank + W, ...``; ``even=True`` (training) pads to ``ceil(n / W)`` per rank,
  ``even=False`` (evaluation) partitions the data exactly.
- :class:`ResumableDataLoader`: a ``DataLoader`` with ``state_dict`` / ``load_state_dict``; a
  mid-epoch resume skips exactly the batches already handed out (without loading them).

Details: ``docs/training.md`` (Resumable loaders).
"""

from __future__ import annotations

from typing import Any, Dict, Iterator, Optional

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from apekit.seeding import mix_seed


class EpochSeededSampler(Sampler[int]):
    """Indices ``0..n-1`` in an order that depends only on ``(seed, epoch)``.

    Args:
        n: dataset size.
        seed: base seed.
        shuffle: False yields ``0..n-1`` in order (every epoch).
    """

    def __init__(self, n: int, seed: int = 0, shuffle: bool = True) -> None:
        if int(n) < 0:
            raise ValueError(f"sampler size must be >= 0, got {n}")
        self.n = int(n)
        self.seed = int(seed)
        self.shuffle = bool(shuffle)
        self.epoch = 0
        self._skip = 0  # indices to skip at the start of the next iteration (resume)

    # ---------------------------------------------------------------- order
    def permutation(self, epoch: Optional[int] = None) -> torch.Tensor:
        """``[n]`` int64: the full order of ``epoch`` (default: the current one)."""
        e = self.epoch if epoch is None else int(epoch)
        if not self.shuffle:
            return torch.arange(self.n)
        g = torch.Generator().manual_seed(mix_seed(self.seed, e))
        return torch.randperm(self.n, generator=g)

    def indices(self, epoch: Optional[int] = None) -> torch.Tensor:
        """The indices this sampler yields in ``epoch`` (this rank's shard for the sharded one)."""
        return self.permutation(epoch)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose order the next iteration yields (a pending skip for another
        epoch is dropped)."""
        if int(epoch) != self.epoch:
            self._skip = 0
        self.epoch = int(epoch)

    def skip_once(self, count: int, epoch: int) -> None:
        """Make the next iteration over ``epoch`` start at position ``count`` (resume)."""
        self.epoch = int(epoch)
        self._skip = max(0, int(count))

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[int]:
        idx = self.indices()
        start, self._skip = min(self._skip, int(idx.shape[0])), 0
        return iter(idx[start:].tolist())


class ShardedEpochSeededSampler(EpochSeededSampler):
    """:class:`EpochSeededSampler` sharded over ``num_replicas`` ranks (see the module docstring).

    Args:
        n, seed, shuffle: as for :class:`EpochSeededSampler`.
        num_replicas: world size W.
        rank: this process's rank in ``[0, W)``.
        even: pad so that every rank has ``ceil(n / W)`` samples (training); False: exact
            partition, shards differ in size by at most one (evaluation).
    """

    def __init__(self, n: int, seed: int = 0, shuffle: bool = True, *, num_replicas: int, rank: int,
                 even: bool = True) -> None:
        super().__init__(n, seed, shuffle)
        if int(num_replicas) < 1 or not 0 <= int(rank) < int(num_replicas):
            raise ValueError(f"need 0 <= rank < num_replicas, got rank={rank}, num_replicas={num_replicas}")
        self.num_replicas = int(num_replicas)
        self.rank = int(rank)
        self.even = bool(even)

    def indices(self, epoch: Optional[int] = None) -> torch.Tensor:
        perm = self.permutation(epoch)
        W = self.num_replicas
        if self.even and self.n > 0 and self.n % W:
            extra = W - self.n % W
            reps = -(-extra // self.n)
            perm = torch.cat([perm, perm.repeat(reps)[:extra]])
        return perm[self.rank :: W]

    def __len__(self) -> int:
        if self.even:
            return -(-self.n // self.num_replicas) if self.n else 0
        return len(range(self.rank, self.n, self.num_replicas))


def make_sampler(n: int, seed: int, shuffle: bool, *, num_replicas: int = 1, rank: int = 0,
                 even: bool = True) -> EpochSeededSampler:
    """The plain sampler for one process, the sharded one otherwise."""
    if num_replicas <= 1:
        return EpochSeededSampler(n, seed, shuffle)
    return ShardedEpochSeededSampler(n, seed, shuffle, num_replicas=num_replicas, rank=rank, even=even)


class ResumableDataLoader(DataLoader):
    """A ``DataLoader`` over an :class:`EpochSeededSampler` that can resume mid-epoch.

    ``state_dict()`` → ``{"epoch", "batches", "batch_size", "num_samples"}``: the epoch being
    iterated and how many batches of it were handed to the consumer (counted as they are
    yielded, so worker prefetching does not matter). ``load_state_dict`` makes the next
    iteration over that epoch skip those batches. Extra keyword arguments go to ``DataLoader``
    (``collate_fn``, ``num_workers``, ``drop_last``, ...).
    """

    def __init__(self, dataset: Dataset, *, sampler: EpochSeededSampler, batch_size: int, **kwargs: Any) -> None:
        if not isinstance(sampler, EpochSeededSampler):
            raise TypeError("ResumableDataLoader needs an EpochSeededSampler")
        if kwargs.get("shuffle"):
            raise ValueError("ResumableDataLoader: the sampler shuffles; do not pass shuffle=True")
        kwargs.pop("shuffle", None)
        super().__init__(dataset, batch_size=batch_size, sampler=sampler, **kwargs)
        self._served = 0
        self._resume: Optional[tuple] = None

    def __iter__(self):
        sampler: EpochSeededSampler = self.sampler  # type: ignore[assignment]
        skip = 0
        if self._resume is not None and self._resume[0] == sampler.epoch:
            skip = int(self._resume[1])
            sampler.skip_once(skip * int(self.batch_size), sampler.epoch)
        self._resume = None
        self._served = skip
        return self._count(super().__iter__())

    def _count(self, it):
        for batch in it:
            self._served += 1
            yield batch

    def state_dict(self) -> Dict[str, int]:
        return {"epoch": int(self.sampler.epoch), "batches": int(self._served),
                "batch_size": int(self.batch_size), "num_samples": int(len(self.sampler))}

    def load_state_dict(self, state: Dict[str, int]) -> None:
        if int(state.get("batch_size", self.batch_size)) != int(self.batch_size):
            raise ValueError(f"cannot resume mid-epoch with batch size {self.batch_size}: the checkpoint "
                             f"was written with batch size {state['batch_size']}")
        if "num_samples" in state and int(state["num_samples"]) != len(self.sampler):
            raise ValueError(f"cannot resume mid-epoch: the checkpoint's epoch had {state['num_samples']} "
                             f"samples on this rank, this loader has {len(self.sampler)}")
        self._resume = (int(state["epoch"]), int(state["batches"]))
        self.sampler.set_epoch(int(state["epoch"]))
