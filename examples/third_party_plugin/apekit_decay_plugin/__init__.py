"""A third-party apekit plugin: ``decayvel``, constant heading with exponentially decaying speed.

``x(t) = x_0 + v_0 τ (1 − e^{−t/τ})`` (τ = ``time_constant_s``): a rule expert that brakes
smoothly, written against apekit's public API only.
"""

from __future__ import annotations

import torch

from apekit.hookspecs import hookimpl
from apekit.interfaces import Prediction, RuleExpert


class DecayingVelocity(RuleExpert):
    """Velocity direction held, speed decaying with time constant ``time_constant_s``."""

    name = "decayvel"

    def __init__(self, *, future_len: int = 60, num_modes: int = 1, dt_s: float = 0.1,
                 time_constant_s: float = 4.0) -> None:
        super().__init__(future_len=future_len, num_modes=num_modes, dt_s=dt_s)
        if time_constant_s <= 0:
            raise ValueError("time_constant_s must be > 0")
        self.time_constant_s = float(time_constant_s)

    def get_config(self):
        return {**super().get_config(), "time_constant_s": self.time_constant_s}

    def predict(self, batch) -> Prediction:
        d = batch["input_dict"]
        obj, T = d["obj_trajs"], d["obj_trajs"].shape[2]
        B = obj.shape[0]
        centre = obj[torch.arange(B), d["track_index_to_predict"].long(), -1]  # [B, C]
        pos, vel = centre[:, 0:2], centre[:, 14 + T : 16 + T]
        t = torch.arange(1, self.future_len + 1, dtype=obj.dtype) * self.dt_s
        tau = self.time_constant_s
        travelled = tau * (1.0 - torch.exp(-t / tau))  # [F] seconds-equivalent
        traj = pos[:, None] + vel[:, None] * travelled[None, :, None]
        traj = traj[:, None].expand(B, self.num_modes, self.future_len, 2).contiguous()
        probs = torch.full((B, self.num_modes), 1.0 / self.num_modes)
        return Prediction(trajectories=traj.float(), probabilities=probs, expert=self.name)


@hookimpl
def apekit_register_experts(registry) -> None:
    registry.register_expert("decayvel", DecayingVelocity, description="decaying velocity (example plugin)")
