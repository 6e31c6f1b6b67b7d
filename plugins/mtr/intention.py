"""Intention points: the endpoints MTR's queries start from.

MTR clusters the training set's ground-truth endpoints of the centre agents with k-means
(64 clusters) and gives each decoder query one cluster centre. :func:`endpoints_from_batches`
collects those endpoints from UniTraj batches, :func:`fit_intention_points` clusters them, and
:func:`default_intention_points` is the deterministic fan a model uses before it is fitted.
All points are x, y in metres in the centre-agent frame (agent at the origin facing +x).
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

import numpy as np

from apekit.data.layout import DEFAULT_DT_S, FUTURE
from apekit.errors import InvalidValueError, MissingFieldError
from apekit.typing import NDArrayFloat32

__all__ = ["default_intention_points", "fit_intention_points", "endpoints_from_batches"]

#: Largest speed of the default fan, m/s.
DEFAULT_MAX_SPEED_MPS = 25.0
#: Bearing half-width of the default fan, degrees either side of +x.
DEFAULT_HALF_FAN_DEG = 60.0
#: Golden angle (radians): the direction step of the padding spiral in :func:`fit_intention_points`.
_GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def default_intention_points(k: int = 64, future_len: int = 60, dt_s: float = DEFAULT_DT_S) -> NDArrayFloat32:
    """A deterministic fan of ``k`` endpoints [k, 2] for a horizon of ``future_len · dt_s`` s.

    Point 0 is the origin (standing still). The other ``k − 1`` lie on ``n_r`` rings of
    ``n_h`` bearings evenly spaced over ±:data:`DEFAULT_HALF_FAN_DEG` (``n_r = round(0.9·√(k−1))``,
    ``n_h = ⌈(k−1)/n_r⌉``; 7 × 9 for k = 64), ring i at distance
    ``DEFAULT_MAX_SPEED_MPS · (i/n_r)^1.5 · horizon`` (denser at low speeds), filled ring by ring
    from the inside, bearings from right to left.
    """
    if k < 1:
        raise InvalidValueError(f"need at least one intention point, got k={k}", field="num_intention_points")
    horizon_s = future_len * dt_s
    points = [np.zeros((1, 2))]
    if k > 1:
        n_r = max(1, int(round(0.9 * math.sqrt(k - 1))))
        n_h = int(math.ceil((k - 1) / n_r))
        radii = DEFAULT_MAX_SPEED_MPS * horizon_s * (np.arange(1, n_r + 1) / n_r) ** 1.5  # [n_r]
        bearings = np.deg2rad(np.linspace(-DEFAULT_HALF_FAN_DEG, DEFAULT_HALF_FAN_DEG, n_h)) if n_h > 1 else np.zeros(1)
        r, b = np.meshgrid(radii, bearings, indexing="ij")  # ring-major
        ring = np.stack([r * np.cos(b), r * np.sin(b)], axis=-1).reshape(-1, 2)
        points.append(ring[: k - 1])
    return np.concatenate(points, axis=0).astype(np.float32)


def fit_intention_points(endpoints: Any, k: int = 64, seed: int = 0) -> NDArrayFloat32:
    """k-means centres [k, 2] of ``endpoints`` [M, 2] (metres).

    Uses scikit-learn's ``KMeans(n_clusters=k, random_state=seed, n_init=10)``; the centres are
    returned sorted by x, then y, so the result does not depend on cluster numbering.

    Fewer than ``k`` distinct endpoints (u < k): every distinct endpoint is a centre, and the
    remaining ``k − u`` are copies of them taken in turn (sorted by x, then y), copy j shifted by
    ``1 m · (j // u + 1)`` in direction ``j · golden angle`` — distinct, deterministic points.

    Raises:
        InvalidValueError: ``endpoints`` is not [M, 2], is empty or holds a non-finite value.
    """
    pts = np.asarray(endpoints, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InvalidValueError(f"endpoints must have shape [M, 2], got {list(pts.shape)}", field="endpoints")
    if pts.shape[0] == 0:
        raise InvalidValueError("no endpoints to fit intention points on", field="endpoints")
    if not np.isfinite(pts).all():
        raise InvalidValueError("endpoints hold a non-finite value", field="endpoints")
    if k < 1:
        raise InvalidValueError(f"need at least one intention point, got k={k}", field="k")
    unique = np.unique(pts, axis=0)  # sorted by x, then y
    u = unique.shape[0]
    if u >= k:
        from sklearn.cluster import KMeans

        centres = KMeans(n_clusters=k, random_state=seed, n_init=10).fit(pts).cluster_centers_
    else:
        j = np.arange(k - u)
        radius = (j // u + 1).astype(np.float64)
        angle = j * _GOLDEN_ANGLE
        pad = unique[j % u] + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
        centres = np.concatenate([unique, pad], axis=0)
    order = np.lexsort((centres[:, 1], centres[:, 0]))
    return centres[order].astype(np.float32)


def endpoints_from_batches(batches: Iterable[Mapping[str, Any]]) -> NDArrayFloat32:
    """Ground-truth endpoints [M, 2] of the centre agents in ``batches``.

    Each item is a UniTraj batch ``{"batch_size", "input_dict"}`` (or an ``input_dict`` itself);
    a sample contributes ``center_gt_trajs[i, F − 1, :2]`` when ``center_gt_trajs_mask[i, F − 1]``
    is set (samples whose last step is missing are skipped, as in MTR's clustering).

    Raises:
        MissingFieldError: a batch lacks ``center_gt_trajs`` or ``center_gt_trajs_mask``.
    """
    out = []
    for n, batch in enumerate(batches):
        d = batch["input_dict"] if "input_dict" in batch else batch
        for key in ("center_gt_trajs", "center_gt_trajs_mask"):
            if key not in d:
                raise MissingFieldError("batch has no centre-agent ground truth", record=f"batch {n}", field=key)
        gt = np.asarray(_to_numpy(d["center_gt_trajs"]), dtype=np.float32)
        valid = np.asarray(_to_numpy(d["center_gt_trajs_mask"])).astype(bool)
        if gt.ndim != 3 or valid.shape != gt.shape[:2]:
            raise InvalidValueError(
                f"center_gt_trajs {list(gt.shape)} and its mask {list(valid.shape)} do not match",
                record=f"batch {n}",
                field="center_gt_trajs",
            )
        out.append(gt[valid[:, -1], -1, FUTURE.xy])
    if not out:
        return np.zeros((0, 2), np.float32)
    return np.concatenate(out, axis=0)


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return np.asarray(x)
