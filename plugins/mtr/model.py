"""The MTR expert (Motion Transformer, Shi et al., NeurIPS 2022) in pure PyTorch, as UniTraj
configures it, running on CPU and CUDA alike (no custom ops).

``create_mtr(variant="small" | "paper", geometry=..., **overrides)`` builds it and
``MTRExpert(**model.config)`` rebuilds the same architecture (:func:`resolve_config`; a
``geometry`` sets ``num_input_attr_agent`` = 18 + past_len, ``num_input_attr_map`` = 29 and
``future_len``). Intention points ``[Q, 2]`` (metres) default to a fan until
:meth:`MTRExpert.fit_data_priors` (k-means) installs others. ``decode`` returns the
``num_motion_modes`` modes endpoint NMS keeps: trajectories ``[B, K, F, 2]``, probabilities
``[B, K]``. Details, the table of config keys against UniTraj's ``MTR.yaml`` and the
departures from UniTraj's MTR: ``docs/experts.md`` (MTR).
"""

from __future__ import annotations

import copy
import warnings
from typing import Any, Dict, Iterable, Mapping, Optional, Tuple, Union

import numpy as np
import torch

from apekit.data.layout import DEFAULT_DT_S
from apekit.data.map_encoding import is_compact, map_input_width
from apekit.data.map_points import gathered_map
from apekit.data.geometry import BatchGeometry, apply_geometry
from apekit.errors import InvalidValueError, MissingFieldError
from apekit.interfaces import DeepExpert, Prediction, SceneFeatures
from apekit.typing import Batch

from .decoder import MTRDecoder, nms_select
from .encoder import EncodedScene, MTREncoder
from .intention import default_intention_points, endpoints_from_batches, fit_intention_points
from .loss import mtr_loss

#: k-means needs this many training endpoints per intention point (else the fan is kept).
MIN_ENDPOINTS_PER_POINT = 5

__all__ = ["PRESETS", "MTRExpert", "create_mtr", "resolve_config"]

_COMMON: Dict[str, Any] = {
    "num_attn_neighbors": 16,
    "num_map_neighbors": 128,
    "num_intention_points": 64,
    "num_motion_modes": 6,
    "nms_dist_thresh": 2.5,
    "dropout": 0.1,
    "intention_points": None,
    "num_input_attr_agent": 39,
    "num_input_attr_map": 29,
    "agent_mlp_layers": 3,
    "activation_checkpointing": True,
}

#: The named configurations ``create_mtr`` starts from.
PRESETS: Dict[str, Dict[str, Any]] = {
    "small": {
        **_COMMON,
        "d_model": 64,
        "decoder_d_model": 64,
        "num_encoder_layers": 2,
        "num_decoder_layers": 2,
        "num_attn_heads": 4,
        "future_len": 60,
        "agent_mlp_channels": 64,
        "map_mlp_channels": 32,
        "map_mlp_layers": 3,
        "map_pre_mlp_layers": 1,
    },
    "paper": {
        **_COMMON,
        "d_model": 256,
        "decoder_d_model": 512,
        "num_encoder_layers": 6,
        "num_decoder_layers": 6,
        "num_attn_heads": 8,
        "future_len": 80,
        "agent_mlp_channels": 256,
        "map_mlp_channels": 64,
        "map_mlp_layers": 5,
        "map_pre_mlp_layers": 3,
    },
}

_INT_KEYS = (
    "d_model", "decoder_d_model", "num_encoder_layers", "num_decoder_layers", "num_attn_heads",
    "num_attn_neighbors", "num_map_neighbors", "num_intention_points", "num_motion_modes", "future_len",
    "num_input_attr_agent", "num_input_attr_map", "agent_mlp_channels", "agent_mlp_layers",
    "map_mlp_channels", "map_mlp_layers", "map_pre_mlp_layers",
)


def resolve_config(variant: str = "small", overrides: Mapping[str, Any] | None = None) -> Dict[str, Any]:
    """The full, validated, JSON-able configuration of ``variant`` with ``overrides`` applied.

    ``num_modes`` is accepted as an alias of ``num_motion_modes`` and both are in the result.
    ``geometry`` (a :class:`~apekit.data.geometry.BatchGeometry`, its dict or None) sets
    ``num_input_attr_agent``, ``num_input_attr_map`` and ``future_len`` (module docstring) and is
    stored as a dict of plain numbers.

    Raises:
        ValueError: unknown variant, unknown key (named), an inconsistent value, or a keyword
            that contradicts ``geometry``.
    """
    cfg, geometry = _merge_overrides(variant, overrides)
    _coerce_and_check(cfg)
    if cfg["intention_points"] is None:
        dt = DEFAULT_DT_S if geometry is None else geometry.dt_s
        points = default_intention_points(cfg["num_intention_points"], cfg["future_len"], dt)
    else:
        points = _check_points(cfg["intention_points"], cfg["num_intention_points"])
    cfg["intention_points"] = points.astype(np.float32).tolist()
    cfg["num_modes"] = cfg["num_motion_modes"]
    cfg["geometry"] = None if geometry is None else geometry.to_dict()
    cfg["variant"] = variant
    return cfg


def _merge_overrides(variant: str, overrides: Mapping[str, Any] | None
                     ) -> Tuple[Dict[str, Any], Optional[BatchGeometry]]:
    """A copy of the ``variant`` preset with ``overrides`` written over it (the geometry's sizes
    and the ``num_modes`` alias resolved first), and the coerced geometry (or None)."""
    if variant not in PRESETS:
        raise ValueError(f"unknown MTR variant {variant!r}; choose one of {sorted(PRESETS)}")
    overrides = dict(overrides or {})
    geometry = BatchGeometry.coerce(overrides.pop("geometry", None))
    if geometry is not None:
        overrides = apply_geometry(overrides, {
            "num_input_attr_agent": geometry.agent_feature_dim,
            "num_input_attr_map": geometry.map_feature_dim,
            "future_len": geometry.future_len,
        }, owner="MTR")
    cfg = copy.deepcopy(PRESETS[variant])
    if "num_modes" in overrides:
        alias = overrides.pop("num_modes")
        if "num_motion_modes" in overrides and int(overrides["num_motion_modes"]) != int(alias):
            raise ValueError(f"num_modes={alias} contradicts num_motion_modes={overrides['num_motion_modes']}")
        overrides.setdefault("num_motion_modes", alias)
    for key, value in overrides.items():
        if key not in cfg:
            raise ValueError(
                f"unknown MTR config key {key!r}; known keys: {sorted(cfg) + ['geometry', 'num_modes', 'variant']}")
        cfg[key] = value
    return cfg, geometry


def _coerce_and_check(cfg: Dict[str, Any]) -> None:
    """Coerce ``cfg``'s sizes, rates and flags to their types in place and check their ranges
    and the constraints between them (``ValueError`` naming the key)."""
    for key in _INT_KEYS:
        value = cfg[key]
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                or int(value) != value or int(value) < 1:
            raise ValueError(f"MTR config {key} must be a positive integer, got {value!r}")
        cfg[key] = int(value)
    cfg["nms_dist_thresh"] = float(cfg["nms_dist_thresh"])
    cfg["dropout"] = float(cfg["dropout"])
    cfg["activation_checkpointing"] = bool(cfg["activation_checkpointing"])
    if not 0.0 <= cfg["dropout"] < 1.0:
        raise ValueError(f"MTR config dropout must be in [0, 1), got {cfg['dropout']}")
    if cfg["nms_dist_thresh"] < 0.0:
        raise ValueError(f"MTR config nms_dist_thresh must be >= 0 metres, got {cfg['nms_dist_thresh']}")
    for key in ("d_model", "decoder_d_model"):
        if cfg[key] % cfg["num_attn_heads"] != 0 or cfg[key] % 4 != 0:
            raise ValueError(
                f"MTR config {key}={cfg[key]} must be divisible by 4 and by num_attn_heads={cfg['num_attn_heads']}"
            )
    if cfg["num_motion_modes"] > cfg["num_intention_points"]:
        raise ValueError(
            f"num_motion_modes={cfg['num_motion_modes']} exceeds num_intention_points={cfg['num_intention_points']}"
        )
    if cfg["agent_mlp_layers"] < 2:
        raise ValueError(f"agent_mlp_layers must be >= 2, got {cfg['agent_mlp_layers']}")
    if not cfg["map_pre_mlp_layers"] < cfg["map_mlp_layers"]:
        raise ValueError(
            f"map_pre_mlp_layers={cfg['map_pre_mlp_layers']} must be < map_mlp_layers={cfg['map_mlp_layers']}"
        )


def _check_points(points: Any, k: int) -> np.ndarray:
    arr = np.asarray(points.detach().cpu() if isinstance(points, torch.Tensor) else points, dtype=np.float32)
    if arr.shape != (k, 2):
        raise InvalidValueError(
            f"intention points must have shape [{k}, 2] (num_intention_points={k}), got {list(arr.shape)}",
            field="intention_points",
        )
    if not np.isfinite(arr).all():
        raise InvalidValueError("intention points hold a non-finite value", field="intention_points")
    return arr


class MTRExpert(DeepExpert):
    """MTR as an apekit deep expert (see ``docs/experts.md`` for the configuration).

    ``encode`` → :class:`SceneFeatures` with ``center`` [B, d_model] (the centre agent's token
    after the local-attention encoder and dense-future fusion), ``tokens`` [B, N + R, d_model]
    (agents then polylines), ``token_mask`` [B, N + R] and ``extras`` holding the
    :class:`~.encoder.EncodedScene` (``"scene"``) and ``"dense_future"`` [B, N, F, 4].

    ``decode`` → :class:`Prediction` with K = ``num_motion_modes`` NMS-selected modes and
    ``extras``: ``"layers"`` (per decoder layer ``{"gmm": [B, Q, F, 5], "logits": [B, Q]}``),
    ``"dense_future"``, ``"selected"`` [B, K] query indices.
    """

    name = "mtr"

    def __init__(self, variant: str = "small", *, geometry: Union[BatchGeometry, Mapping[str, Any], None] = None,
                 **overrides: Any) -> None:
        super().__init__()
        cfg = resolve_config(variant, {**overrides, "geometry": geometry})
        self.config = cfg
        self.future_len = cfg["future_len"]
        self.num_modes = cfg["num_motion_modes"]
        self.encoder = MTREncoder(
            num_input_attr_agent=cfg["num_input_attr_agent"],
            num_input_attr_map=cfg["num_input_attr_map"],
            d_model=cfg["d_model"],
            num_layers=cfg["num_encoder_layers"],
            num_heads=cfg["num_attn_heads"],
            num_neighbors=cfg["num_attn_neighbors"],
            future_len=cfg["future_len"],
            agent_mlp_channels=cfg["agent_mlp_channels"],
            agent_mlp_layers=cfg["agent_mlp_layers"],
            map_mlp_channels=cfg["map_mlp_channels"],
            map_mlp_layers=cfg["map_mlp_layers"],
            map_pre_mlp_layers=cfg["map_pre_mlp_layers"],
            dropout=cfg["dropout"],
            activation_checkpointing=cfg["activation_checkpointing"],
        )
        self.decoder = MTRDecoder(
            d_model=cfg["d_model"],
            decoder_d_model=cfg["decoder_d_model"],
            num_layers=cfg["num_decoder_layers"],
            num_heads=cfg["num_attn_heads"],
            num_map_neighbors=cfg["num_map_neighbors"],
            future_len=cfg["future_len"],
            dropout=cfg["dropout"],
        )
        self.register_buffer("intention_points", torch.tensor(cfg["intention_points"], dtype=torch.float32))
        self.register_load_state_dict_post_hook(_sync_intention_config)

    @property
    def geometry(self) -> Optional[BatchGeometry]:
        """The :class:`~apekit.data.geometry.BatchGeometry` it was built for (None if not given)."""
        return BatchGeometry.coerce(self.config.get("geometry"))

    # ------------------------------------------------------------------ intention points
    def fit_data_priors(self, batches: Iterable[Mapping[str, Any]], *, seed: int = 0,
                        min_endpoints_per_point: int = MIN_ENDPOINTS_PER_POINT) -> "MTRExpert":
        """Fit the intention points on training data, as MTR does: k-means
        (:func:`~.intention.fit_intention_points`: scikit-learn ``KMeans(n_clusters=
        num_intention_points, random_state=seed, n_init=10)``, centres sorted by x then y) over
        the centre agents' ground-truth endpoints in the centre frame
        (:func:`~.intention.endpoints_from_batches`: ``center_gt_trajs`` at the last future step,
        samples whose last step is invalid skipped) of every batch in ``batches`` (one pass).
        Deterministic for the same batches and ``seed``. Installs them with
        :meth:`set_intention_points` (buffer and ``config``) and returns ``self``.

        Too few endpoints for k-means to mean anything — fewer than ``min_endpoints_per_point``
        (default :data:`MIN_ENDPOINTS_PER_POINT` = 5) per intention point, e.g. 107 endpoints
        for 64 points on the 4 nuScenes Boston scenes: the centres would be the training
        endpoints themselves, clustered where those few scenes went. The intention points are
        then left as they are (the default fan until fitted) and a warning says so.

        Raises:
            InvalidValueError: no batch has a sample with a valid endpoint.
            MissingFieldError: a batch lacks ``center_gt_trajs`` / ``center_gt_trajs_mask``.
        """
        if isinstance(batches, Mapping):
            batches = [batches]
        endpoints = endpoints_from_batches(batches)
        if endpoints.shape[0] == 0:
            raise InvalidValueError(
                "MTR.fit_data_priors found no sample whose last future step is valid: no endpoint to "
                "fit intention points on", field="center_gt_trajs_mask")
        k = self.config["num_intention_points"]
        if endpoints.shape[0] < min_endpoints_per_point * k:
            warnings.warn(f"MTR.fit_data_priors: {endpoints.shape[0]} training endpoints for {k} intention points "
                          f"(fewer than {min_endpoints_per_point} per point): keeping the current intention points "
                          "instead of fitting k-means to so few", stacklevel=2)
            return self
        return self.set_intention_points(fit_intention_points(endpoints, k=k, seed=seed))

    def set_intention_points(self, points: Any) -> "MTRExpert":
        """Install intention points [num_intention_points, 2] (metres), e.g. from
        :func:`~.intention.fit_intention_points`; updates the buffer and ``config``."""
        arr = _check_points(points, self.config["num_intention_points"])
        with torch.no_grad():
            self.intention_points.copy_(torch.from_numpy(arr))
        self.config["intention_points"] = arr.tolist()
        return self

    # ------------------------------------------------------------------ expert API
    def encode(self, batch: Batch) -> SceneFeatures:
        d = self._check_batch(batch)
        scene = self.encoder(d)
        return SceneFeatures(
            center=scene.center,
            tokens=torch.cat([scene.agent_tokens, scene.map_tokens], dim=1),
            token_mask=torch.cat([scene.agent_valid, scene.map_valid], dim=1),
            extras={"scene": scene, "dense_future": scene.dense_future},
        )

    def decode(self, features: SceneFeatures, batch: Batch) -> Prediction:
        scene = features.extras.get("scene")
        if not isinstance(scene, EncodedScene):
            raise InvalidValueError(
                "features lack MTR's encoder outputs (extras['scene']); pass what MTRExpert.encode returned "
                "(SceneFeatures.detach() drops extras)",
                field="features.extras",
            )
        layers = self.decoder(scene, self.intention_points)
        last = layers[-1]
        gmm_all, logits_all = last["gmm"], last["logits"]
        selected = nms_select(
            gmm_all[:, :, -1, 0:2], logits_all.softmax(dim=-1), self.config["num_motion_modes"],
            self.config["nms_dist_thresh"],
        )  # [B, K]
        gmm = torch.take_along_dim(gmm_all, selected[:, :, None, None], dim=1)
        logits = torch.take_along_dim(logits_all, selected, dim=1)
        return Prediction(
            trajectories=gmm[..., 0:2],
            probabilities=logits.softmax(dim=-1),
            expert=self.name,
            gmm=gmm,
            logits=logits,
            extras={"layers": layers, "dense_future": scene.dense_future, "selected": selected},
        )

    def loss(self, batch: Batch, prediction: Prediction) -> Dict[str, torch.Tensor]:
        d = batch["input_dict"]
        for key in ("center_gt_trajs", "center_gt_trajs_mask", "obj_trajs_future_state", "obj_trajs_future_mask"):
            if key not in d:
                raise MissingFieldError("MTR loss needs ground truth", field=f"input_dict.{key}")
        F = self.config["future_len"]
        for key in ("center_gt_trajs", "obj_trajs_future_state"):
            if d[key].shape[-2] != F:
                raise InvalidValueError(
                    f"{key} has {d[key].shape[-2]} future steps but the model predicts future_len={F}",
                    field=f"input_dict.{key}",
                )
        if "layers" not in prediction.extras or "dense_future" not in prediction.extras:
            raise InvalidValueError("prediction lacks MTR's per-layer outputs", field="prediction.extras")
        return mtr_loss(prediction.extras["layers"], prediction.extras["dense_future"], d, self.intention_points)

    # ------------------------------------------------------------------ helpers
    _REQUIRED = (
        "obj_trajs", "obj_trajs_mask", "obj_trajs_last_pos", "map_polylines", "map_polylines_mask",
        "map_polylines_center", "track_index_to_predict",
    )

    def _check_batch(self, batch: Batch) -> Mapping[str, Any]:
        if not isinstance(batch, Mapping) or "input_dict" not in batch:
            raise MissingFieldError("not a UniTraj batch (no input_dict)", field="input_dict")
        d = gathered_map(batch["input_dict"])  # a point_index map: gathered here, on its device
        for key in self._REQUIRED:
            if key not in d:
                raise MissingFieldError("MTR needs this batch key", field=f"input_dict.{key}")
        obj, roads = d["obj_trajs"], d["map_polylines"]
        if obj.dim() != 4 or obj.shape[-1] != self.config["num_input_attr_agent"]:
            raise InvalidValueError(
                f"obj_trajs has shape {list(obj.shape)}; the model expects [B, N, T, "
                f"{self.config['num_input_attr_agent']}] (build it with geometry=BatchGeometry.from_batch(batch), "
                f"or num_input_attr_agent = 18 + past_len)",
                field="input_dict.obj_trajs",
            )
        # 9 columns for a type_index map (apekit.data.map_encoding), expanded to the model's 29
        width = map_input_width(d, self.config["num_input_attr_map"], field="input_dict.map_polylines")
        if roads.dim() != 4 or roads.shape[-1] != width:
            raise InvalidValueError(
                f"map_polylines has shape {list(roads.shape)}; the model expects [B, R, P, {width}]"
                + (" (a type_index map)" if is_compact(d) else ""),
                field="input_dict.map_polylines",
            )
        if obj.shape[1] < 1 or roads.shape[1] < 1:
            raise InvalidValueError("MTR needs at least one agent slot and one map polyline slot", field="input_dict")
        idx = d["track_index_to_predict"]
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= obj.shape[1]):
            raise InvalidValueError(
                f"track_index_to_predict out of range [0, {obj.shape[1]})", field="input_dict.track_index_to_predict"
            )
        return d


def _sync_intention_config(module: MTRExpert, incompatible_keys: Any) -> None:
    """After ``load_state_dict``, make ``config["intention_points"]`` match the loaded buffer."""
    module.config["intention_points"] = module.intention_points.detach().cpu().numpy().astype(np.float32).tolist()


def create_mtr(variant: str = "small", *, geometry: Union[BatchGeometry, Mapping[str, Any], None] = None,
               **overrides: Any) -> MTRExpert:
    """The MTR expert of preset ``variant`` ("small" trains on 2 CPU cores, "paper" is MTR's
    configuration with an 80-step horizon), with ``overrides`` applied (unknown keys raise
    ValueError); ``geometry=BatchGeometry`` sets the batch-dependent sizes (module docstring).
    ``create_mtr(**model.config)`` rebuilds the same architecture."""
    return MTRExpert(variant=variant, geometry=geometry, **overrides)
