"""Wayformer (Nayakanti et al., ICRA 2023) as a deep expert, in plain PyTorch.

Pipeline (batch B, N agents, T past steps, R polylines of P points, width D): per-modality
input MLPs (agent tokens ``[B, N, T, D]``, map tokens ``[B, R*P, D]``), factorised time/agent
attention, latent-query (Perceiver) fusion and a decoder whose first ``num_modes`` queries feed
a GMM head (``[F, 5]`` per mode, means offset from constant-velocity anchors) and a logit head.
``SceneFeatures.center`` ``[B, D]`` is the mean of the latent array. Loss: UniTraj's
``nll_loss_gmm_direct``. ``geometry`` sets the batch-dependent sizes (:func:`resolve_config`).
Details, the table of config keys against UniTraj's ``wayformer.yaml`` and the departures from
UniTraj: ``docs/experts.md`` (Wayformer).
"""

from __future__ import annotations

import copy
from typing import Any, Dict, Final, Mapping, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import nn

from apekit.data.geometry import BatchGeometry, apply_geometry
from apekit.data.map_encoding import MAP_TYPE_KEY, expand_map_polylines, is_compact, map_input_width
from apekit.data.map_points import gathered_batch
from apekit.data.layout import (
    AGENT_STATIC_DIM,
    FUTURE,
    agent_columns_of,
    agent_feature_dim,
    centre_state,
    dt_s,
)
from apekit.errors import InvalidValueError, MissingFieldError
from apekit.interfaces import DeepExpert, Prediction, SceneFeatures
from apekit.typing import Batch

from .layers import MLP, CrossAttentionBlock, SelfAttentionBlock, TimeAgentBlock, compact_valid, concat_linear

LOG_STD_MIN: Final = -1.609  # log(0.2 m)
LOG_STD_MAX: Final = 5.0
#: Range of the per-mode speed factors of the constant-velocity anchors (slowest, fastest).
MODE_SPEED_FACTORS: Final = (0.3, 1.3)
RHO_LIMIT: Final = 0.5
NUM_AGENT_STATIC_FEATURES: Final = AGENT_STATIC_DIM  # obj_trajs columns besides the T time-step one-hot

_COMMON: Final[Dict[str, Any]] = {
    "num_modes": 6,
    "max_num_agents": 32,
    "max_num_roads": 384,
    "max_points_per_lane": 30,
    "past_len": 21,
    "future_len": 60,
    "num_map_feature": 29,
    "dropout": 0.1,
}

#: Named configurations. ``unitraj`` reproduces UniTraj's Wayformer (15.2 M parameters:
#: hidden 256, 1 latent cross-attention + 2 self-attention blocks over 192 latents, 8 decoder
#: layers over 64 queries, FFN 1024, 4 heads, one linear input layer, no factorised stage).
VARIANTS: Final[Dict[str, Dict[str, Any]]] = {
    "small": {
        **_COMMON,
        "hidden_size": 64,
        "num_encoder_layers": 2,
        "num_decoder_layers": 2,
        "tx_num_heads": 4,
        "tx_hidden_size": 256,
        "num_queries_enc": 32,
        "num_queries_dec": 6,
        "input_mlp_layers": 1,
        "factorized_time_agent": True,
        "num_factorized_layers": 1,
    },
    "paper": {
        **_COMMON,
        "hidden_size": 256,
        "num_encoder_layers": 6,
        "num_decoder_layers": 8,
        "tx_num_heads": 4,
        "tx_hidden_size": 1024,
        "num_queries_enc": 192,
        "num_queries_dec": 6,
        "input_mlp_layers": 3,
        "factorized_time_agent": True,
        "num_factorized_layers": 1,
    },
    "unitraj": {
        **_COMMON,
        "hidden_size": 256,
        "num_encoder_layers": 2,
        "num_decoder_layers": 8,
        "tx_num_heads": 4,
        "tx_hidden_size": 1024,
        "num_queries_enc": 192,
        "num_queries_dec": 64,
        "input_mlp_layers": 1,
        "factorized_time_agent": False,
        "num_factorized_layers": 1,
    },
}

_INT_KEYS: Final = (
    "hidden_size", "num_encoder_layers", "num_decoder_layers", "tx_num_heads", "tx_hidden_size",
    "num_queries_enc", "num_queries_dec", "num_modes", "max_num_agents", "max_num_roads",
    "max_points_per_lane", "past_len", "future_len", "num_map_feature", "input_mlp_layers",
    "num_factorized_layers",
)
_ZERO_OK: Final = ("num_encoder_layers",)


def resolve_config(variant: str = "small", **overrides: Any) -> Dict[str, Any]:
    """The full, validated configuration of a variant with ``overrides`` applied.

    ``d_model`` is accepted as an alias of ``hidden_size`` (both end up in the result).
    ``geometry`` (a :class:`~apekit.data.geometry.BatchGeometry`, its dict or None) sets the
    batch-dependent sizes (``docs/experts.md``) and is stored as a dict of plain numbers.

    Raises:
        ValueError: unknown variant, unknown key, a non-integer or non-positive size,
            ``num_queries_dec < num_modes``, ``hidden_size`` not divisible by ``tx_num_heads``,
            ``dropout`` outside ``[0, 1)``, ``d_model`` ≠ ``hidden_size``, or a keyword that
            contradicts ``geometry``.
    """
    cfg, geometry = _merge_overrides(variant, overrides)
    _check_values(cfg)
    cfg["variant"] = variant
    cfg["d_model"] = cfg["hidden_size"]
    cfg["geometry"] = None if geometry is None else geometry.to_dict()
    return cfg


def _merge_overrides(variant: str, overrides: Dict[str, Any]
                     ) -> Tuple[Dict[str, Any], Optional[BatchGeometry]]:
    """A copy of the ``variant`` preset with ``overrides`` written over it (the geometry's sizes
    and the ``d_model`` alias resolved first), and the coerced geometry (or None)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown Wayformer variant {variant!r}; choose one of {sorted(VARIANTS)}")
    cfg = copy.deepcopy(VARIANTS[variant])
    overrides = dict(overrides)
    geometry = BatchGeometry.coerce(overrides.pop("geometry", None))
    if geometry is not None:
        overrides = apply_geometry(overrides, {
            "past_len": geometry.past_len,
            "max_num_agents": geometry.max_num_agents,
            "max_num_roads": geometry.max_num_roads,
            "max_points_per_lane": geometry.num_points_per_polyline,
            "num_map_feature": geometry.map_feature_dim,
            "future_len": geometry.future_len,
        }, owner="Wayformer")
    if "d_model" in overrides:
        d_model = overrides.pop("d_model")
        if "hidden_size" in overrides and overrides["hidden_size"] != d_model:
            raise ValueError(
                f"d_model={d_model!r} and hidden_size={overrides['hidden_size']!r} disagree "
                "(d_model is an alias of hidden_size)"
            )
        overrides["hidden_size"] = d_model
    for key, value in overrides.items():
        if key not in cfg:
            raise ValueError(
                f"unknown Wayformer config key {key!r}; valid keys: {sorted(cfg) + ['d_model', 'geometry']}"
            )
        cfg[key] = value
    return cfg, geometry


def _check_values(cfg: Dict[str, Any]) -> None:
    """Check ``cfg``'s types, ranges and the constraints between keys (``ValueError`` naming
    the key); ``dropout`` is coerced to float in place."""
    for key in _INT_KEYS:
        value = cfg[key]
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"Wayformer config key {key!r} must be an int, got {value!r}")
        if value < (0 if key in _ZERO_OK else 1):
            raise ValueError(f"Wayformer config key {key!r} must be positive, got {value}")
    if not isinstance(cfg["factorized_time_agent"], bool):
        raise ValueError(f"factorized_time_agent must be a bool, got {cfg['factorized_time_agent']!r}")
    cfg["dropout"] = float(cfg["dropout"])
    if not 0.0 <= cfg["dropout"] < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {cfg['dropout']}")
    if cfg["hidden_size"] % cfg["tx_num_heads"]:
        raise ValueError(
            f"hidden_size={cfg['hidden_size']} is not divisible by tx_num_heads={cfg['tx_num_heads']}"
        )
    if cfg["num_queries_dec"] < cfg["num_modes"]:
        raise ValueError(
            f"num_queries_dec={cfg['num_queries_dec']} must be >= num_modes={cfg['num_modes']}"
        )


def _constant_velocity_anchor(batch: Batch, future_len: int, dtype: torch.dtype) -> torch.Tensor:
    """``[B, F, 2]`` constant-velocity rollout of the centre agent from its current step
    (:func:`apekit.data.layout.centre_state` ``at="current"``: position and velocity, zeros if
    invalid there; step length :func:`apekit.data.layout.dt_s`)."""
    for key in ("obj_trajs", "obj_trajs_mask", "track_index_to_predict"):
        _field(batch, key)
    now = centre_state(batch, at="current")
    obj = batch["input_dict"]["obj_trajs"]
    dt = dt_s(batch, dtype=obj.dtype, device=obj.device)
    steps = torch.arange(1, future_len + 1, device=obj.device, dtype=obj.dtype)
    return (now.position[:, None] + now.velocity[:, None] * (steps[None, :, None] * dt[:, None, None])).to(dtype)


def _field(batch: Batch, key: str) -> torch.Tensor:
    try:
        return batch["input_dict"][key]
    except KeyError:
        raise MissingFieldError("batch lacks a key the Wayformer expert needs", field=key) from None


class WayformerExpert(DeepExpert):
    """Wayformer scene encoder + mode-query decoder (see the module docstring).

    Construct with ``WayformerExpert(variant="small", **overrides)`` or rebuild from a stored
    configuration with ``WayformerExpert(**expert.config)``.
    """

    name = "wayformer"

    def __init__(self, variant: str = "small", *, geometry: Union[BatchGeometry, Mapping[str, Any], None] = None,
                 **overrides: Any) -> None:
        super().__init__()
        cfg = resolve_config(variant, geometry=geometry, **overrides)
        self.config: Dict[str, Any] = cfg
        d = cfg["hidden_size"]
        heads, ffn, drop = cfg["tx_num_heads"], cfg["tx_hidden_size"], cfg["dropout"]
        self.future_len = cfg["future_len"]
        self.num_modes = cfg["num_modes"]

        n_in = NUM_AGENT_STATIC_FEATURES
        self.center_proj = MLP(n_in, d, cfg["input_mlp_layers"])
        self.agent_proj = MLP(n_in, d, cfg["input_mlp_layers"])
        # the map MLP also reads a one-hot of the point's index along its polyline: its first
        # layer's weight columns are the point-index embedding table (cheaper than gathering
        # and adding a [B, L, D] embedding on ~10^4 tokens per sample)
        self.map_proj = MLP(
            cfg["num_map_feature"] + cfg["max_points_per_lane"],
            d,
            cfg["input_mlp_layers"],
            first_bias=False,
        )
        self.time_embedding = nn.Parameter(torch.randn(cfg["past_len"], d) * 0.02)
        self.agent_embedding = nn.Parameter(torch.randn(cfg["max_num_agents"], d) * 0.02)

        self.factorized = nn.ModuleList(
            [TimeAgentBlock(d, heads, ffn, drop) for _ in range(cfg["num_factorized_layers"])]
            if cfg["factorized_time_agent"]
            else []
        )
        self.latents = nn.Parameter(torch.randn(cfg["num_queries_enc"], d) * 0.02)
        self.latent_cross = CrossAttentionBlock(d, heads, ffn, drop)
        self.latent_self = nn.ModuleList(
            [SelfAttentionBlock(d, heads, ffn, drop) for _ in range(cfg["num_encoder_layers"])]
        )

        self.mode_queries = nn.Parameter(torch.randn(cfg["num_queries_dec"], d) * 0.1)
        self.center_query_proj = nn.Linear(d, d)
        self.dec_cross = nn.ModuleList(
            [CrossAttentionBlock(d, heads, ffn, drop) for _ in range(cfg["num_decoder_layers"])]
        )
        self.dec_self = nn.ModuleList(
            [SelfAttentionBlock(d, heads, ffn, drop) for _ in range(cfg["num_decoder_layers"])]
        )
        self.out_norm = nn.LayerNorm(d)
        self.traj_head = nn.Linear(d, self.future_len * 5)
        self.logit_head = nn.Linear(d, 1)

    @property
    def geometry(self) -> Optional[BatchGeometry]:
        """The :class:`~apekit.data.geometry.BatchGeometry` it was built for (None if not given)."""
        return BatchGeometry.coerce(self.config.get("geometry"))

    # ------------------------------------------------------------------ inputs
    def _check_sizes(self, trajs: torch.Tensor, roads: torch.Tensor, input_dict: Mapping[str, Any]) -> None:
        """Shapes against the config (a ``type_index`` map in ``input_dict``: 9 columns, expanded
        to the model's 29, :mod:`apekit.data.map_encoding`)."""
        compact = is_compact(input_dict)
        cfg = self.config
        if trajs.dim() != 4 or trajs.shape[-1] != agent_feature_dim(trajs.shape[2]):
            raise InvalidValueError(
                f"expected [B, N, T, 18+T], got {tuple(trajs.shape)}", field="obj_trajs"
            )
        width = map_input_width(input_dict, cfg["num_map_feature"])
        if roads.dim() != 4 or roads.shape[-1] != width:
            raise InvalidValueError(
                f"expected [B, R, P, {width}] ({'type_index map' if compact else 'num_map_feature'}), got "
                f"{tuple(roads.shape)}",
                field="map_polylines",
            )
        limits = (
            ("obj_trajs", "agents", trajs.shape[1], "max_num_agents"),
            ("obj_trajs", "past steps", trajs.shape[2], "past_len"),
            ("map_polylines", "polylines", roads.shape[1], "max_num_roads"),
            ("map_polylines", "points per polyline", roads.shape[2], "max_points_per_lane"),
        )
        for field, what, size, key in limits:
            if size > cfg[key]:
                raise InvalidValueError(
                    f"batch has {size} {what} but the model was built with {key}={cfg[key]}",
                    field=field,
                )

    def _agent_tokens(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Agent tokens ``[B, N, T, D]``, their mask ``[B, N, T]`` and centre index ``[B]``."""
        ref = self.time_embedding
        trajs = _field(batch, "obj_trajs").to(device=ref.device, dtype=ref.dtype)
        mask = _field(batch, "obj_trajs_mask").to(device=ref.device, dtype=torch.bool)
        center = _field(batch, "track_index_to_predict").to(device=ref.device, dtype=torch.long)
        b, n, t, _ = trajs.shape
        if center.shape != (b,) or bool(((center < 0) | (center >= n)).any()):
            raise InvalidValueError(
                f"expected [B={b}] indices in [0, {n}), got {center.tolist()}",
                field="track_index_to_predict",
            )
        before_time, after_time = agent_columns_of(trajs).static
        feats = torch.cat([trajs[..., before_time], trajs[..., after_time]], dim=-1)  # [B, N, T, 18]
        center_feats = torch.take_along_dim(feats, center.view(b, 1, 1, 1), dim=1)
        is_center = torch.arange(n, device=ref.device)[None, :] == center[:, None]  # [B, N]
        x = torch.where(
            is_center[:, :, None, None], self.center_proj(center_feats), self.agent_proj(feats)
        )
        x = x + self.time_embedding[-t:][None, None] + self.agent_embedding[:n][None, :, None]
        return x, mask, center

    def _map_inputs(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """Real map points first: the map MLP's inputs ``[B, L, C + P]`` (features, then a
        one-hot of the point's index along its polyline) and their mask ``[B, L]``, L ≤ R*P."""
        ref = self.time_embedding
        roads = _field(batch, "map_polylines").to(device=ref.device, dtype=ref.dtype)
        mask = _field(batch, "map_polylines_mask").to(device=ref.device, dtype=torch.bool)
        b, r, p, c = roads.shape
        index, valid = compact_valid(mask.reshape(b, r * p))
        length = index.shape[1]
        # one row gather from the flat [B*R*P, C] view, and the one-hot scattered straight into
        # a float buffer (no index broadcast to [B, L, C], no int64 one-hot and its conversion)
        rows = (index + torch.arange(b, device=index.device)[:, None] * (r * p)).reshape(-1)
        pts = roads.reshape(b * r * p, c).index_select(0, rows)
        if is_compact(batch["input_dict"]):
            # a type_index map: the 29 columns built for the real points only (the same values
            # as gathering them from the one-hot layout)
            codes = _field(batch, MAP_TYPE_KEY).to(device=ref.device).reshape(b * r * p).index_select(0, rows)
            pts = expand_map_polylines(pts, codes)
        point_onehot = pts.new_zeros(b * length, self.config["max_points_per_lane"])
        point_onehot.scatter_(1, (index % p).reshape(-1, 1), 1.0)
        return torch.cat([pts, point_onehot], dim=1).view(b, length, -1), valid

    # ------------------------------------------------------------------ expert API
    def encode(self, batch: Batch) -> SceneFeatures:
        """Scene encoder → ``SceneFeatures`` (``center`` ``[B, D]`` = mean of the latents)."""
        batch = gathered_batch(batch)  # a point_index map: gathered here, on the table's device
        self._check_sizes(_field(batch, "obj_trajs"), _field(batch, "map_polylines"), batch["input_dict"])
        agents, agent_mask, center = self._agent_tokens(batch)
        for block in self.factorized:
            agents = block(agents, agent_mask)
        b, n, t, d = agents.shape
        center_token = agents[torch.arange(b, device=agents.device), center, t - 1]
        # the map MLP's last layer writes the map tokens straight after the agent tokens
        map_x, map_mask = self._map_inputs(batch)
        *hidden, last = self.map_proj.net
        for layer in hidden:
            map_x = layer(map_x)
        tokens = concat_linear(agents.reshape(b, n * t, d), map_x, last.weight, last.bias)
        mask = torch.cat([agent_mask.reshape(b, n * t), map_mask], dim=1)
        latents = self.latent_cross(self.latents[None], tokens, mask)
        for block in self.latent_self:
            latents = block(latents)
        return SceneFeatures(
            center=latents.mean(dim=1),
            tokens=latents,
            token_mask=torch.ones(latents.shape[:2], dtype=torch.bool, device=latents.device),
            extras={"center_agent_token": center_token},
        )

    def decode(self, features: SceneFeatures, batch: Batch) -> Prediction:
        """Mode queries over the latents → GMM ``[B, K, F, 5]`` and logits ``[B, K]``."""
        latents = features.tokens
        if latents is None:
            raise ValueError("Wayformer decode needs SceneFeatures.tokens (the latent array)")
        center_token = features.extras.get("center_agent_token")
        if center_token is None:
            raise ValueError("Wayformer decode needs SceneFeatures.extras['center_agent_token']")
        x = self.mode_queries[None] + self.center_query_proj(center_token)[:, None]
        for cross, self_attn in zip(self.dec_cross, self.dec_self):  # num_decoder_layers >= 1
            x = self_attn(cross(x, latents))
        q = self.out_norm(x[:, : self.num_modes])  # [B, K, D]
        b, k, _ = q.shape
        raw = self.traj_head(q).view(b, k, self.future_len, 5)
        gmm = torch.cat(
            [
                self._mode_anchors(batch, raw.dtype).to(raw.device) + raw[..., 0:2],
                raw[..., 2:4].clamp(LOG_STD_MIN, LOG_STD_MAX),
                RHO_LIMIT * torch.tanh(raw[..., 4:5]),
            ],
            dim=-1,
        )
        logits = self.logit_head(q).squeeze(-1)
        return Prediction(
            trajectories=gmm[..., 0:2],
            probabilities=torch.softmax(logits, dim=-1),
            expert=self.name,
            gmm=gmm,
            logits=logits,
            extras={"mode_embeddings": q},
        )

    def _mode_anchors(self, batch: Batch, dtype: torch.dtype) -> torch.Tensor:
        """``[B, K, F, 2]``: the centre agent's constant-velocity rollout with its displacement
        scaled per mode by factors spread over :data:`MODE_SPEED_FACTORS`, so the K modes start
        apart along the direction of travel instead of all on one line."""
        cv = _constant_velocity_anchor(batch, self.future_len, dtype)  # [B, F, 2]
        k = self.num_modes
        if k == 1:
            factors = torch.ones(1, device=cv.device, dtype=dtype)
        else:
            factors = torch.linspace(MODE_SPEED_FACTORS[0], MODE_SPEED_FACTORS[1], k, device=cv.device, dtype=dtype)
        step = cv[:, 1:2] - cv[:, :1] if cv.shape[1] > 1 else torch.zeros_like(cv[:, :1])
        origin = cv[:, :1] - step  # the position at t = 0
        return origin[:, None] + (cv - origin)[:, None] * factors[None, :, None, None]

    def loss(self, batch: Batch, prediction: Prediction) -> Dict[str, torch.Tensor]:
        """GMM NLL of the closest mode + cross-entropy towards it (see ``docs/experts.md``)."""
        return gmm_min_ade_loss(
            prediction,
            _field(batch, "center_gt_trajs"),
            _field(batch, "center_gt_trajs_mask"),
        )


def gmm_min_ade_loss(
    prediction: Prediction, gt_trajs: torch.Tensor, gt_mask: torch.Tensor
) -> Dict[str, torch.Tensor]:
    """UniTraj's Wayformer loss.

    Args:
        prediction: with ``gmm`` ``[B, K, F, 5]`` and ``logits`` ``[B, K]``.
        gt_trajs: ``[B, F, >=2]`` ground truth (x, y first), metres, centre-agent frame.
        gt_mask: ``[B, F]`` bool or float, 1 where a future step is valid.

    Returns:
        scalars ``loss`` = ``loss_nll`` + ``loss_cls``.
    """
    gmm, logits = prediction.gmm, prediction.logits
    if gmm is None or logits is None:
        raise ValueError("the Wayformer loss needs Prediction.gmm and Prediction.logits")
    b, k, f, _ = gmm.shape
    gt = gt_trajs[..., FUTURE.xy].to(device=gmm.device, dtype=gmm.dtype)
    if gt.shape[:2] != (b, f):
        raise InvalidValueError(
            f"expected [B={b}, F={f}, 4] (F = future_len), got {tuple(gt_trajs.shape)}",
            field="center_gt_trajs",
        )
    valid = gt_mask.to(device=gmm.device, dtype=gmm.dtype)
    gt = torch.where(valid[..., None] > 0, gt, torch.zeros_like(gt))  # ignore junk at invalid steps
    with torch.no_grad():
        dist = torch.linalg.vector_norm(gmm[..., :2] - gt[:, None], dim=-1)  # [B, K, F]
        positive = (dist * valid[:, None]).sum(dim=-1).argmin(dim=-1)  # [B]
    sel = torch.take_along_dim(gmm, positive.view(b, 1, 1, 1), dim=1).squeeze(1)  # [B, F, 5]
    dx, dy = gt[..., 0] - sel[..., 0], gt[..., 1] - sel[..., 1]
    log_sx, log_sy, rho = sel[..., 2], sel[..., 3], sel[..., 4]
    one_m_rho2 = 1.0 - rho**2
    sx, sy = torch.exp(log_sx), torch.exp(log_sy)
    nll = log_sx + log_sy + 0.5 * torch.log(one_m_rho2) + 0.5 / one_m_rho2 * (
        (dx / sx) ** 2 + (dy / sy) ** 2 - 2.0 * rho * dx * dy / (sx * sy)
    )
    nll = (nll * valid).sum(dim=-1)  # [B]
    ce = F.cross_entropy(logits, positive, reduction="none")  # [B]
    has_gt = (valid.sum(dim=-1) > 0).to(gmm.dtype)
    denom = has_gt.sum().clamp(min=1.0)
    loss_nll = (nll * has_gt).sum() / denom
    loss_cls = (ce * has_gt).sum() / denom
    return {"loss": loss_nll + loss_cls, "loss_nll": loss_nll, "loss_cls": loss_cls}


def create_wayformer(variant: str = "small", *, geometry: Union[BatchGeometry, Mapping[str, Any], None] = None,
                     **overrides: Any) -> WayformerExpert:
    """Factory: the ``small`` (CPU-trainable), ``paper`` or ``unitraj`` Wayformer.

    ``geometry=BatchGeometry`` sets the batch-dependent sizes (``docs/experts.md``). Unknown
    override keys raise ``ValueError`` naming the key. ``create_wayformer(**config)`` with a
    stored ``expert.config`` rebuilds the same architecture.
    """
    return WayformerExpert(variant, geometry=geometry, **overrides)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = [
    "VARIANTS",
    "WayformerExpert",
    "create_wayformer",
    "gmm_min_ade_loss",
    "resolve_config",
    "count_parameters",
]
