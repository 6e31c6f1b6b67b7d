"""Toy models for the ``apekit.wrap`` tests, importable in a fresh process (``sys.path`` + this dir).

``ToyUniTraj`` follows UniTraj's model convention: ``forward(batch) -> (output, loss)`` with
``output["predicted_trajectory"]`` ``[B, K, F, 5]`` (μx, μy in metres, log σx, log σy, ρ),
``output["predicted_probability"]`` ``[B, K]`` and a per-sample ``output["scene_emb"]``
``[B, WIDTH]`` (as UniTraj's Wayformer returns).
"""

from __future__ import annotations

import torch
from torch import nn

from apekit.testing import random_batch

PAST, FUTURE, MODES, WIDTH = 11, 12, 3, 32


class ToyUniTraj(nn.Module):
    """Centre agent's history → an encoder ``[B, WIDTH]`` → K Gaussian-mixture trajectories."""

    def __init__(self, past_len: int = PAST, future_len: int = FUTURE, modes: int = MODES, width: int = WIDTH):
        super().__init__()
        self.F, self.K = future_len, modes
        self.encoder = nn.Sequential(nn.Flatten(), nn.Linear(past_len * (18 + past_len), width), nn.ReLU())
        self.head = nn.Linear(width, modes * (future_len * 5 + 1))

    def forward(self, batch):
        d = batch["input_dict"]
        centre = d["obj_trajs"][torch.arange(d["obj_trajs"].shape[0]), d["track_index_to_predict"]]
        emb = self.encoder(centre)
        out = self.head(emb).view(-1, self.K, self.F * 5 + 1)
        traj = out[..., 1:].reshape(-1, self.K, self.F, 5)
        output = {"predicted_trajectory": traj, "predicted_probability": out[..., 0].softmax(-1), "scene_emb": emb}
        return output, unitraj_style_loss(output, batch)


def unitraj_style_loss(output, batch) -> torch.Tensor:
    """Best-of-K L2 (metres) + mode classification, like UniTraj models' losses."""
    gt = batch["input_dict"]["center_gt_trajs"][..., :2]
    err = (output["predicted_trajectory"][..., :2] - gt[:, None]).norm(dim=-1).mean(-1)
    best = err.argmin(1)
    nll = nn.functional.nll_loss(output["predicted_probability"].clamp_min(1e-6).log(), best)
    return err.gather(1, best[:, None]).mean() + nll


def toy_batch(seed: int = 0, batch_size: int = 6):
    """A random UniTraj batch matching :class:`ToyUniTraj`'s defaults."""
    return random_batch(batch_size, past_len=PAST, future_len=FUTURE, seed=seed)
