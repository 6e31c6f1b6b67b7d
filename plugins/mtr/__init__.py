"""MTR (Motion Transformer) as an apekit deep expert, pure PyTorch on CPU and CUDA.

- :func:`create_mtr` / :class:`MTRExpert` (``model.py``): the expert and its presets.
- ``layers.py``: polyline encoder, kNN search, local attention, masked attention.
- ``encoder.py`` / ``decoder.py`` / ``loss.py``: scene encoder, motion decoder + NMS, loss.
- ``intention.py``: k-means intention points from training endpoints.
"""

from .intention import default_intention_points, endpoints_from_batches, fit_intention_points
from .model import PRESETS, MTRExpert, create_mtr, resolve_config

__all__ = [
    "PRESETS",
    "MTRExpert",
    "create_mtr",
    "resolve_config",
    "default_intention_points",
    "endpoints_from_batches",
    "fit_intention_points",
]
