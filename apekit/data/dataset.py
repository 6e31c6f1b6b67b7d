"""A torch ``Dataset`` over built samples.

``SampleDataset[i]`` is one sample (the batch dict's entries without the batch dimension);
``DataLoader`` fetches whole batches through ``__getitems__``, which assembles them vectorised
(:func:`apekit.data.collate.assemble_batch`); pass :func:`apekit.data.collate.collate` as
``collate_fn`` (or use :meth:`SampleDataset.loader`).
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Sequence, Union

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from apekit.data.collate import assemble_batch, collate
from apekit.data.config import BuilderConfig
from apekit.data.store import SampleStore


class SampleDataset(Dataset):
    """Samples of a :class:`SampleStore` (optionally a subset given by ``indices``)."""

    def __init__(self, store: SampleStore, indices: Optional[Sequence[int]] = None) -> None:
        self.store = store
        self.config = BuilderConfig(**{**store.config, "object_types": tuple(store.config["object_types"])})
        self.indices = np.arange(len(store)) if indices is None else np.asarray(indices, np.int64)

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def __getitem__(self, i: int) -> Dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        cfg = self.config
        if cfg.map_encoding == "point_index":  # a batch's point table is not per sample
            cfg = cfg.replace(map_encoding="type_index")
        d = assemble_batch(self.store, self.indices[[i]], cfg)["input_dict"]
        return {k: v[0] for k, v in d.items()}

    def __getitems__(self, ids: Sequence[int]) -> Dict[str, Any]:
        return assemble_batch(self.store, self.indices[np.asarray(ids, np.int64)], self.config)

    def batch(self, ids: Sequence[int]) -> Dict[str, Any]:
        """The collated batch of these dataset positions."""
        return self.__getitems__(ids)

    def subset(self, positions: Sequence[int]) -> "SampleDataset":
        return SampleDataset(self.store, self.indices[np.asarray(positions, np.int64)])

    def loader(self, batch_size: int = 32, *, shuffle: bool = False, seed: int = 0,
               num_workers: int = 0, drop_last: bool = False) -> DataLoader:
        """A ``DataLoader`` that assembles each batch in one vectorised call."""
        gen = torch.Generator().manual_seed(seed)
        return DataLoader(self, batch_size=batch_size, shuffle=shuffle, generator=gen,
                          num_workers=num_workers, collate_fn=collate, drop_last=drop_last)


def load_dataset(path: Union[str, Sequence[str]], config: Union[BuilderConfig, str] = "unitraj-mtr",
                 **kwargs: Any) -> SampleDataset:
    """Build (or open the cache of) the samples of ``path`` and wrap them in a dataset.

    Keyword arguments go to :func:`apekit.data.cache_build.load_or_build` (``cache_dir``,
    ``rebuild``, ``workers``, ``on_error``, ``report``, ``progress``).
    """
    from apekit.data.cache_build import load_or_build

    return SampleDataset(load_or_build(path, config, **kwargs))
