"""The footprint buffer: every training batch's candidates and their ranks, replayed by the
router's updates (the APE paper's "all footprints" buffer, separate from the training set).

Each entry is one sample: scene features ``[D]`` (detached), the E candidates (``[E, K, F, 2]``
trajectories, ``[E, K]`` probabilities) and their ranking error ``[E]`` (metres; minADE_K
under the default ``TrainingConfig.rank_metric``). Policies:
``"reservoir"`` (default, a uniform sample of all footprints) or ``"fifo"``. Stored in CPU
memory; randomness from the ``torch.Generator`` passed in (restorable via :meth:`state_dict`).
Details: ``docs/routing.md`` (The footprint buffer).
"""

from __future__ import annotations

from typing import Any, Dict, Union

import torch


class FootprintBuffer:
    """Bounded replay buffer of (features, candidates, ranking error) per sample.

    Attributes:
        device: where :meth:`sample` puts the replayed minibatch (default CPU; the training
            loop sets it to the router's device).
    """

    def __init__(self, capacity: int = 10000, policy: str = "reservoir",
                 device: Union[str, torch.device] = "cpu") -> None:
        if capacity < 1:
            raise ValueError("FootprintBuffer capacity must be >= 1")
        if policy not in ("reservoir", "fifo"):
            raise ValueError(f"FootprintBuffer policy must be 'reservoir' or 'fifo', not {policy!r}")
        self.capacity = int(capacity)
        self.policy = policy
        self.seen = 0  # samples ever added
        self.device = torch.device(device)
        self._data: Dict[str, torch.Tensor] = {}

    def __len__(self) -> int:
        return min(self.seen, self.capacity)

    def _allocate(self, example: Dict[str, torch.Tensor]) -> None:
        self._data = {k: torch.zeros((self.capacity,) + tuple(v.shape[1:]), dtype=v.dtype, device="cpu")
                      for k, v in example.items()}

    def add(self, generator: torch.Generator, **fields: torch.Tensor) -> None:
        """Add a batch: every field has a leading batch dimension (``features``,
        ``trajectories``, ``probabilities``, ``rank_error``)."""
        fields = {k: v.detach().to("cpu") for k, v in fields.items()}
        n = next(iter(fields.values())).shape[0]
        if not self._data:
            self._allocate(fields)
        elif set(fields) != set(self._data):
            raise ValueError(f"buffer fields {sorted(self._data)} differ from {sorted(fields)}")
        positions = self.seen + torch.arange(n, device="cpu")  # the buffer lives in CPU memory
        if self.policy == "fifo":
            slots = positions % self.capacity
            keep = torch.ones(n, dtype=torch.bool, device="cpu")
        else:
            fill = positions < self.capacity
            # Algorithm R: sample j ~ U[0, position]; keep if j < capacity.
            j = (torch.rand(n, generator=generator, device="cpu") * (positions + 1).double()).long()
            slots = torch.where(fill, positions, j)
            keep = fill | (j < self.capacity)
        slots, src = slots[keep], torch.nonzero(keep).flatten()
        for k, v in fields.items():
            self._data[k][slots] = v[src].to(self._data[k].dtype)
        self.seen += n

    def sample(self, batch_size: int, generator: torch.Generator) -> Dict[str, torch.Tensor]:
        """A uniform random minibatch (with replacement when the buffer holds fewer)."""
        size = len(self)
        if size == 0:
            raise ValueError("the footprint buffer is empty")
        idx = torch.randint(0, size, (batch_size,), generator=generator, device="cpu")
        return {k: v[idx].to(self.device) for k, v in self._data.items()}

    def field(self, name: str):
        """The filled rows of one stored field (``[len(self), ...]``), None before the first add."""
        if name not in self._data:
            return None
        return self._data[name][: len(self)]

    def state_dict(self) -> Dict[str, object]:
        size = len(self)
        return {"capacity": self.capacity, "policy": self.policy, "seen": self.seen,
                "data": {k: v[:size].clone() for k, v in self._data.items()}}

    def load_state_dict(self, state: Dict[str, object]) -> None:
        self.capacity, self.policy, self.seen = int(state["capacity"]), str(state["policy"]), int(state["seen"])
        data = state["data"]
        self._data = {}
        if data:
            self._allocate({k: v for k, v in data.items()})
            for k, v in data.items():
                self._data[k][: v.shape[0]] = v

    def __setstate__(self, state: Dict[str, Any]) -> None:
        # unpickled in a spawned process: own copies (torch's pickler would share the memory)
        self.__dict__.update(state)
        self._data = {k: v.clone() for k, v in self._data.items()}
