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

from typing import Any, Dict, Mapping, NamedTuple, Optional, Union

import torch

from apekit.data.layout import DEFAULT_DT_S, agent_columns_of, dt_s
from apekit.data.layout import input_dict_of as _input_dict
from apekit.data.layout import input_field as _input
from apekit.data.geometry import BatchGeometry, apply_geometry
from apekit.errors import InvalidValueError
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


class _CentreRows(NamedTuple):
    """What :func:`_centre_rows` gathers (the fields of :func:`apekit.data.layout.centre_state`
    the rule experts read, in the same conventions)."""

    obj: torch.Tensor  # [B, N, T, C] the batch's obj_trajs
    agent: torch.Tensor  # [B] int64 row of the centre agent in obj_trajs viewed as [B*N, T, C]
    step_valid: torch.Tensor  # [B, T] bool
    step: torch.Tensor  # [B] int64 last valid step (0 where none)
    valid: torch.Tensor  # [B] bool
    row: torch.Tensor  # [B, C] obj_trajs at (agent, step), not zeroed
    valid_now: bool  # every centre agent is valid at the current step (step = T-1, gap 0)


def _gather_rows(obj: torch.Tensor, agent: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """``obj[b, idx_b, step_b]`` ``[len(step), C]`` as one row gather (``index_select`` on the
    ``[B*N*T, C]`` view; advanced indexing when ``obj`` has no such view)."""
    B, N, T, C = obj.shape
    if obj.is_contiguous():
        return obj.view(B * N * T, C).index_select(0, agent * T + step)
    return obj.reshape(B * N, T, C)[agent, step]


def _centre_rows(batch: Batch) -> _CentreRows:
    """The centre agent's last valid history row, gathered in one pass.

    Same result as :func:`apekit.data.layout.centre_state` (``at="last_valid"``; tested against
    it), without its ``[B, T]`` and ``[B, C]`` advanced-indexing copies: the mask row and the
    feature row are each one ``index_select`` on a flat view, and when every centre agent is
    valid at the current step (the usual case) the last-valid-step search is skipped.
    """
    d = _input_dict(batch)
    obj = _input(d, "obj_trajs")
    agent_columns_of(obj)  # raises on a malformed last dimension
    if obj.dim() != 4:
        raise InvalidValueError(f"expected obj_trajs [B, N, T, 18+T], got {list(obj.shape)}", field="obj_trajs")
    B, N, T, _ = obj.shape
    device = obj.device
    idx = _input(d, "track_index_to_predict").long().to(device)
    if idx.shape != (B,):
        raise InvalidValueError(f"expected [B={B}] centre indices, got {list(idx.shape)}",
                                field="track_index_to_predict")
    mask = _input(d, "obj_trajs_mask").to(device)
    if B == 1:  # batch 1 (latency): python indices and views of the batch, no gather kernels
        i = int(idx[0])
        if not -N <= i < N:
            raise IndexError(f"track_index_to_predict out of range for {N} agents: {idx.tolist()}")
        if i < 0:
            i, idx = i + N, idx + N
        step_valid = mask.reshape(N, T)[i:i + 1].bool()
        if bool(step_valid[0, T - 1]):
            row = obj.reshape(N * T, obj.shape[3])[(i + 1) * T - 1:(i + 1) * T]
            return _CentreRows(obj, idx, step_valid, torch.full((1,), T - 1, dtype=torch.long, device=device),
                               torch.ones(1, dtype=torch.bool, device=device), row, True)
        agent, valid_now = idx, False
    else:
        if B:
            lo, hi = (int(v) for v in torch.aminmax(idx))
            if lo < -N or hi >= N:  # as advanced indexing would (a flat index would read another sample)
                raise IndexError(f"track_index_to_predict out of range for {N} agents: {idx.tolist()}")
            if lo < 0:
                idx = torch.where(idx < 0, idx + N, idx)
        agent = torch.arange(B, device=device) * N + idx
        step_valid = mask.reshape(B * N, T).index_select(0, agent).bool()  # [B, T]
        valid_now = bool(step_valid[:, T - 1].all())
    if valid_now:
        step = torch.full((B,), T - 1, dtype=torch.long, device=device)
        valid = torch.ones(B, dtype=torch.bool, device=device)
    else:
        steps = torch.arange(T, device=device)
        last = torch.where(step_valid, steps, -1).max(dim=1).values
        valid = last >= 0
        step = last.clamp(min=0)
    return _CentreRows(obj, agent, step_valid, step, valid, _gather_rows(obj, agent, step), valid_now)


def last_valid_state(batch: Batch, default_dt_s: float = DEFAULT_DT_S) -> Dict[str, torch.Tensor]:
    """The centre agent's last valid observed state (:func:`apekit.data.layout.centre_state`).

    Returns a dict of ``pos`` ``[B, 2]`` m, ``vel`` ``[B, 2]`` m/s, ``acc`` ``[B, 2]`` m/s²,
    ``heading`` ``[B]`` rad, ``gap`` ``[B]`` steps between that state and the current step,
    ``yaw_rate`` ``[B]`` rad/s (heading change from the first valid step of the last
    :data:`YAW_RATE_WINDOW_STEPS` to the last valid one) and ``dt`` ``[B]`` s (the batch's
    ``dt_s``, ``default_dt_s`` without it). An agent with no valid step gets zeros (``dt`` excepted).
    """
    c = _centre_rows(batch)
    obj, row, zero = c.obj, c.row, ~c.valid
    cols = agent_columns_of(obj)
    B, T = c.step_valid.shape
    dt = dt_s(batch, default=default_dt_s, dtype=obj.dtype, device=obj.device)
    steps = torch.arange(T, device=obj.device)
    last = c.step
    recent = (c.step_valid & (steps[None, :] >= (last - YAW_RATE_WINDOW_STEPS)[:, None])
              & (steps[None, :] <= last[:, None]))
    first_recent = torch.where(recent, steps, T).min(dim=1).values.clamp(max=T - 1)
    row0 = _gather_rows(obj, c.agent, first_recent)  # [B, C]: one row per sample
    heading = torch.atan2(row[:, cols.heading_sin], row[:, cols.heading_cos]).masked_fill(zero, 0.0)
    heading0 = torch.atan2(row0[:, cols.heading_sin], row0[:, cols.heading_cos])
    dsteps = (last - first_recent).clamp(min=0).to(obj.dtype)
    dh = torch.remainder(heading - heading0 + torch.pi, 2 * torch.pi) - torch.pi
    yaw_rate = torch.where(dsteps > 0, dh / (dsteps * dt).clamp(min=1e-6), torch.zeros_like(dh))
    return {
        "pos": row[:, cols.xy].masked_fill(zero[:, None], 0.0),
        "vel": row[:, cols.velocity].masked_fill(zero[:, None], 0.0),
        "acc": row[:, cols.acceleration].masked_fill(zero[:, None], 0.0),
        "heading": heading,
        "gap": (T - 1 - c.step).masked_fill(zero, 0).to(obj.dtype),
        "yaw_rate": yaw_rate.masked_fill(zero, 0.0),
        "dt": dt,
    }


def _constant_velocity_into(out: torch.Tensor, pos: torch.Tensor, vel: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Write ``pos + t · vel`` into ``out`` ``[B, K, F, 2]`` (every mode) and return it.

    ``pos``, ``vel`` ``[B, 2]``; ``t`` ``[B, F]`` or ``[1, F]`` (shared by the batch). One
    broadcast multiply into ``out`` and one in-place add: the same two roundings as
    ``torch.baddbmm(pos, t, vel)`` (bit-identical to the previous rollout), no ``[B, F, 2]``
    temporary, each output element written by the multiply and updated once. On large outputs
    it runs per coordinate (``out[..., c]``, an inner loop over F rather than over 2: ~2x faster
    at B = 200 000); on small ones as two whole-tensor ops (fewer dispatches at batch 1).
    """
    B, K, F, _ = out.shape
    t = t.view(t.shape[0], 1, F)
    if out.numel() <= _SMALL_OUTPUT:
        tt, vv = t[..., None], vel[:, None, None, :]  # broadcast to [B, 1, F, 2]
        if K > 1:
            tt, vv = tt.expand(B, K, F, 2), vv.expand(B, K, F, 2)
        torch.mul(tt, vv, out=out)
        return out.add_(pos[:, None, None, :])
    t = t.expand(B, K, F)
    for c in range(2):
        o = out[..., c]
        torch.mul(t, vel[:, c, None, None].expand(B, K, F), out=o)
        o.add_(pos[:, c, None, None])
    return out


#: Output size (elements) up to which :func:`_constant_velocity_into` uses two whole-tensor ops.
_SMALL_OUTPUT = 1 << 15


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

    def _cached(self, kind: str, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """Per-call constants, built once per dtype and device: ``"steps"`` ``[1, F]`` = 1..F and
        ``"probs"`` ``[1, K]`` = the replicate probabilities (1 on the first mode). Callers
        never write to them (``probs`` is cloned into each prediction)."""
        cache = self.__dict__.setdefault("_constants", {})
        key = (kind, dtype, device, self.future_len, self.num_modes)
        value = cache.get(key)
        if value is None:
            if kind == "steps":
                value = torch.arange(1, self.future_len + 1, dtype=dtype, device=device)[None, :]
            else:
                value = torch.zeros(1, self.num_modes, dtype=dtype, device=device)
                value[:, 0] = 1.0
            cache[key] = value
        return value

    def _times(self, st: Dict[str, torch.Tensor]) -> torch.Tensor:
        """``[B, F]`` seconds from the last valid state to each future step."""
        k = self._cached("steps", st["dt"].dtype, st["dt"].device)
        return torch.addcmul((st["gap"] * st["dt"])[:, None], k, st["dt"][:, None])

    def _rollout(self, st: Dict[str, torch.Tensor], t: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _rollout_into(self, out: torch.Tensor, st: Dict[str, torch.Tensor], t: torch.Tensor) -> None:
        """Write the ``[B, F, 2]`` rollout into every mode of ``out`` ``[B, K, F, 2]``."""
        out.copy_(self._rollout(st, t)[:, None])

    def _replicate(self, batch: Batch) -> torch.Tensor:
        """``[B, K, F, 2]`` of the ``replicate`` hypotheses (one rollout in every mode)."""
        st = last_valid_state(batch, default_dt_s=self.dt_s)
        t = self._times(st)
        out = torch.empty(t.shape[0], self.num_modes, self.future_len, 2, dtype=t.dtype, device=t.device)
        self._rollout_into(out, st, t)
        return out

    def predict(self, batch: Batch) -> Prediction:
        with torch.no_grad():
            if self.hypotheses == "replicate":
                traj = self._replicate(batch)
                probs = self._cached("probs", traj.dtype, traj.device).expand(traj.shape[0], -1).clone()
            else:
                st = last_valid_state(batch, default_dt_s=self.dt_s)
                t = self._times(st)
                B = t.shape[0]
                hyp = torch.tensor(SPEED_YAW_HYPOTHESES[: self.num_modes], dtype=t.dtype, device=t.device)
                traj = torch.empty(B, self.num_modes, self.future_len, 2, dtype=t.dtype, device=t.device)
                for m, (speed_factor, yaw, _) in enumerate(hyp.tolist()):
                    st_m = dict(st, vel=st["vel"] * speed_factor, acc=st["acc"] * speed_factor,
                                yaw_rate=st["yaw_rate"] + yaw)
                    if yaw != 0.0:
                        traj[:, m] = _ctrv(st_m, t)
                    else:
                        self._rollout_into(traj[:, m:m + 1], st_m, t)
                probs = (hyp[:, 2] / hyp[:, 2].sum()).expand(B, self.num_modes).clone()
            return Prediction(trajectories=traj.float(), probabilities=probs.float(), expert=self.name)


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

    def _rollout_into(self, out, st, t):
        # written straight into every mode of ``out``: no [B, F, 2] rollout to copy from
        _constant_velocity_into(out, st["pos"], st["vel"], t)

    def _replicate(self, batch):
        # Only position, velocity and the gap are read: one row gather, no heading, yaw-rate or
        # acceleration work. When every sample has the same step length and gap (the usual batch:
        # all centre agents valid now) the times are one shared [1, F] row, not a [B, F] tensor.
        c = _centre_rows(batch)
        obj = c.obj
        cols = agent_columns_of(obj)
        T = obj.shape[2]
        B = obj.shape[0]
        pos, vel = c.row[:, cols.xy], c.row[:, cols.velocity]
        dt = dt_s(batch, default=self.dt_s, dtype=obj.dtype, device=obj.device)
        shared_dt = B <= 1 or dt.stride(0) == 0 or bool((dt == dt[0]).all())
        if c.valid_now:
            gap = torch.zeros(1 if shared_dt else B, dtype=obj.dtype, device=obj.device)
            shared_gap = True
        else:
            zero = ~c.valid
            pos, vel = pos.masked_fill(zero[:, None], 0.0), vel.masked_fill(zero[:, None], 0.0)
            gap = (T - 1 - c.step).masked_fill(zero, 0).to(obj.dtype)
            shared_gap = bool((gap == gap[0]).all())
        if shared_dt and shared_gap:
            gap, dt = gap[:1], dt[:1]  # every row of t is the same: one [1, F] row
        t = self._times({"gap": gap, "dt": dt})  # [B, F] or [1, F]
        out = torch.empty(B, self.num_modes, self.future_len, 2, dtype=obj.dtype, device=obj.device)
        return _constant_velocity_into(out, pos, vel, t)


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
