"""Rule experts: constant velocity (the APE paper's rule expert), constant acceleration and
constant turn rate. Plugin names ``constvel``, ``constacc``, ``constturn``.

All three extrapolate the centre agent's *last valid observed* state
(:func:`apekit.data.layout.centre_state`, centre-agent frame, metres) in closed form over
``future_len`` steps of the batch's ``dt_s`` (the expert's, default 0.1 s, when the batch has
none), so the output ``[B, K, F, 2]`` begins at ``t + dt``. ``geometry`` sets ``future_len``
and ``dt_s``. Modes: ``hypotheses="replicate"`` (default; probability 1 on the first copy) or
``"speed_yaw"`` (:data:`SPEED_YAW_HYPOTHESES`). Details: ``docs/experts.md`` (Rule experts).
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Union

import torch

from apekit.data.layout import DEFAULT_DT_S, agent_columns_of, centre_state, dt_s
from apekit.data.geometry import BatchGeometry, apply_geometry
from apekit.hookspecs import hookimpl
from apekit.interfaces import Prediction, RuleExpert
from apekit.typing import Batch

#: (speed factor, added yaw rate rad/s, prior probability) of the ``speed_yaw`` hypotheses.
SPEED_YAW_HYPOTHESES = (
    (1.0, 0.0, 0.40),
    (1.0, 0.15, 0.15),
    (1.0, -0.15, 0.15),
    (0.7, 0.0, 0.12),
    (1.25, 0.0, 0.10),
    (0.0, 0.0, 0.08),
)


#: Valid steps back from the last valid one over which the yaw rate is measured.
YAW_RATE_WINDOW_STEPS = 5


def last_valid_state(batch: Batch, default_dt_s: float = DEFAULT_DT_S) -> Dict[str, torch.Tensor]:
    """The centre agent's last valid observed state (:func:`apekit.data.layout.centre_state`).

    Returns a dict of ``pos`` ``[B, 2]`` m, ``vel`` ``[B, 2]`` m/s, ``acc`` ``[B, 2]`` m/s²,
    ``heading`` ``[B]`` rad, ``gap`` ``[B]`` steps between that state and the current step,
    ``yaw_rate`` ``[B]`` rad/s (heading change from the first valid step of the last
    :data:`YAW_RATE_WINDOW_STEPS` to the last valid one) and ``dt`` ``[B]`` s (the batch's
    ``dt_s``, ``default_dt_s`` without it). An agent with no valid step gets zeros (``dt`` excepted).
    """
    st = centre_state(batch)
    obj = batch["input_dict"]["obj_trajs"]
    cols = agent_columns_of(obj)
    B, T = st.step_valid.shape
    dt = dt_s(batch, default=default_dt_s, dtype=obj.dtype, device=obj.device)
    steps = torch.arange(T, device=obj.device)
    last = st.step
    recent = (st.step_valid & (steps[None, :] >= (last - YAW_RATE_WINDOW_STEPS)[:, None])
              & (steps[None, :] <= last[:, None]))
    first_recent = torch.where(recent, steps, T).min(dim=1).values.clamp(max=T - 1)
    row0 = obj[torch.arange(B, device=obj.device), st.index, first_recent]  # [B, C]: one row per sample
    heading0 = torch.atan2(row0[:, cols.heading_sin], row0[:, cols.heading_cos])
    dsteps = (last - first_recent).clamp(min=0).to(obj.dtype)
    dh = torch.remainder(st.heading - heading0 + torch.pi, 2 * torch.pi) - torch.pi
    yaw_rate = torch.where(dsteps > 0, dh / (dsteps * dt).clamp(min=1e-6), torch.zeros_like(dh))
    return {
        "pos": st.position,
        "vel": st.velocity,
        "acc": st.acceleration,
        "heading": st.heading,
        "gap": st.gap.to(obj.dtype),
        "yaw_rate": yaw_rate.masked_fill(~st.valid, 0.0),
        "dt": dt,
    }


class _KinematicExpert(RuleExpert):
    """Shared mode handling of the kinematic rule experts."""

    name = ""

    def __init__(self, *, future_len: Optional[int] = None, num_modes: int = 1, dt_s: Optional[float] = None,
                 hypotheses: str = "replicate",
                 geometry: Union[BatchGeometry, Mapping[str, Any], None] = None) -> None:
        geometry = BatchGeometry.coerce(geometry)
        given = {k: v for k, v in (("future_len", future_len), ("dt_s", dt_s)) if v is not None}
        if geometry is not None:
            given = apply_geometry(given, {"future_len": geometry.future_len, "dt_s": geometry.dt_s},
                                   owner=type(self).__name__)
        super().__init__(future_len=given.get("future_len", 60), num_modes=num_modes,
                         dt_s=given.get("dt_s", DEFAULT_DT_S))
        self.geometry = geometry
        if self.future_len < 1 or self.num_modes < 1:
            raise ValueError("future_len and num_modes must be >= 1")
        if hypotheses not in ("replicate", "speed_yaw"):
            raise ValueError(f"hypotheses must be 'replicate' or 'speed_yaw', not {hypotheses!r}")
        if hypotheses == "speed_yaw" and self.num_modes > len(SPEED_YAW_HYPOTHESES):
            raise ValueError(f"speed_yaw supports at most {len(SPEED_YAW_HYPOTHESES)} modes")
        self.hypotheses = hypotheses

    def get_config(self) -> Dict[str, Any]:
        return {**super().get_config(), "hypotheses": self.hypotheses,
                "geometry": None if self.geometry is None else self.geometry.to_dict()}

    def _times(self, st: Dict[str, torch.Tensor]) -> torch.Tensor:
        """``[B, F]`` seconds from the last valid state to each future step."""
        k = torch.arange(1, self.future_len + 1, dtype=st["dt"].dtype, device=st["dt"].device)
        return torch.addcmul((st["gap"] * st["dt"])[:, None], k[None, :], st["dt"][:, None])

    def _rollout(self, st: Dict[str, torch.Tensor], t: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def predict(self, batch: Batch) -> Prediction:
        with torch.no_grad():
            st = last_valid_state(batch, default_dt_s=self.dt_s)
            t = self._times(st)
            B = t.shape[0]
            if self.hypotheses == "replicate":
                traj = self._rollout(st, t)[:, None].expand(B, self.num_modes, self.future_len, 2)
                probs = torch.zeros(B, self.num_modes, dtype=t.dtype, device=t.device)
                probs[:, 0] = 1.0
            else:
                hyp = torch.tensor(SPEED_YAW_HYPOTHESES[: self.num_modes], dtype=t.dtype, device=t.device)
                modes = []
                for speed_factor, yaw, _ in hyp.tolist():
                    st_m = dict(st, vel=st["vel"] * speed_factor, acc=st["acc"] * speed_factor,
                                yaw_rate=st["yaw_rate"] + yaw)
                    modes.append(_ctrv(st_m, t) if yaw != 0.0 else self._rollout(st_m, t))
                traj = torch.stack(modes, dim=1)
                probs = (hyp[:, 2] / hyp[:, 2].sum()).expand(B, self.num_modes).clone()
            return Prediction(trajectories=traj.contiguous().float(), probabilities=probs.float(), expert=self.name)


def _ctrv(st: Dict[str, torch.Tensor], t: torch.Tensor) -> torch.Tensor:
    speed = st["vel"].norm(dim=-1)[:, None]
    w = st["yaw_rate"][:, None]
    th0 = torch.atan2(st["vel"][:, 1], st["vel"][:, 0])[:, None]
    th0 = torch.where(speed > 0.1, th0, st["heading"][:, None])
    small = w.abs() < 1e-4
    w_safe = torch.where(small, torch.ones_like(w), w)
    x_turn = speed / w_safe * (torch.sin(th0 + w * t) - torch.sin(th0))
    y_turn = -speed / w_safe * (torch.cos(th0 + w * t) - torch.cos(th0))
    x_lin = speed * torch.cos(th0) * t
    y_lin = speed * torch.sin(th0) * t
    dx = torch.where(small, x_lin, x_turn)
    dy = torch.where(small, y_lin, y_turn)
    return st["pos"][:, None, :] + torch.stack([dx, dy], dim=-1)


class ConstantVelocity(_KinematicExpert):
    """``x(t) = x_0 + v_0 t``: velocity and heading held from the last valid observed state."""

    name = "constvel"

    def _rollout(self, st, t):
        # One fused pass: pos + t · v as a batched outer product ([B, F, 1] @ [B, 1, 2]).
        return torch.baddbmm(st["pos"][:, None, :], t[..., None], st["vel"][:, None, :])


class ConstantAcceleration(_KinematicExpert):
    """``x(t) = x_0 + v_0 t + ½ a_0 t²`` with the along-track speed clamped at zero."""

    name = "constacc"

    def _rollout(self, st, t):
        v, a = st["vel"], st["acc"]
        speed = v.norm(dim=-1, keepdim=True)
        direction = torch.where(speed > 1e-3, v / speed.clamp(min=1e-3), torch.zeros_like(v))
        a_long = (a * direction).sum(-1, keepdim=True)
        # Time until the speed reaches zero under a braking acceleration (inf otherwise).
        t_stop = torch.where(a_long < -1e-6, speed / (-a_long).clamp(min=1e-6), torch.full_like(speed, float("inf")))
        te = torch.minimum(t, t_stop)[..., None]  # [B, F, 1]
        return st["pos"][:, None, :] + v[:, None, :] * te + 0.5 * a[:, None, :] * te**2


class ConstantTurnRate(_KinematicExpert):
    """CTRV: speed and yaw rate held."""

    name = "constturn"

    def _rollout(self, st, t):
        return _ctrv(st, t)


@hookimpl
def apekit_register_experts(registry) -> None:
    registry.register_expert("constvel", ConstantVelocity, description="constant velocity (the paper's rule expert)")
    registry.register_expert("constacc", ConstantAcceleration, description="constant acceleration")
    registry.register_expert("constturn", ConstantTurnRate, description="constant turn rate and velocity (CTRV)")
