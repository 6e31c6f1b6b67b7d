"""Wrap a forecaster that apekit knows nothing about, and train its router alongside it.

The model below is the user's own: an MLP encoder over the centre agent's history and a
multi-modal head, returning UniTraj's output convention. ``apekit.wrap`` hooks its encoder;
the training loop is the user's, plus one call to ``ape.update_router``.

Run: python examples/wrap_custom_model.py [--steps 30]
"""

from __future__ import annotations

import argparse

import torch
from torch import nn

import apekit
from apekit.testing import random_batch


class TinyForecaster(nn.Module):
    """Centre agent's history → K trajectories of F steps (UniTraj output keys)."""

    def __init__(self, past_len=11, future_len=30, modes=6, width=64):
        super().__init__()
        self.F, self.K = future_len, modes
        self.encoder = nn.Sequential(nn.Flatten(), nn.Linear(past_len * (18 + past_len), width), nn.ReLU())
        self.head = nn.Linear(width, modes * (future_len * 2 + 1))

    def forward(self, batch):
        d = batch["input_dict"]
        centre = d["obj_trajs"][torch.arange(d["obj_trajs"].shape[0]), d["track_index_to_predict"]]
        out = self.head(self.encoder(centre)).view(-1, self.K, self.F * 2 + 1)
        return {"predicted_trajectory": out[..., 1:].reshape(-1, self.K, self.F, 2),
                "predicted_probability": out[..., 0].softmax(-1)}


def my_loss(out, batch):  # the user's own loss: best-of-K L2 + mode classification
    gt = batch["input_dict"]["center_gt_trajs"][..., :2]
    err = (out["predicted_trajectory"] - gt[:, None]).norm(dim=-1).mean(-1)
    best = err.argmin(1)
    return err.gather(1, best[:, None]).mean() + nn.functional.nll_loss(out["predicted_probability"].clamp_min(1e-6).log(), best)


def main(steps: int = 30) -> float:
    torch.manual_seed(0)
    model = TinyForecaster()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    # --- the apekit part: 6 lines ---------------------------------------------------------
    ape = apekit.wrap(model, encoder="encoder", embedding_dim=64, future_len=30)  # router head on the encoder
    for step in range(steps):
        batch = random_batch(16, past_len=11, future_len=30, seed=step)
        out = ape(batch)                                    # model output + routed prediction
        loss = my_loss(out.model_output, batch)
        opt.zero_grad(); loss.backward(); opt.step()        # the user's own update
        router_loss = ape.update_router(batch, out)         # Algorithm 1: router update
    # ----------------------------------------------------------------------------------------
    print(f"model loss {loss.item():.3f}, router loss {router_loss:.3f}, routed shares {ape(batch).choice.bincount(minlength=2).tolist()}")
    return router_loss


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=30)
    main(ap.parse_args().steps)
