"""Wayformer (Nayakanti et al., ICRA 2023) deep expert, pure PyTorch, CPU-friendly.

``create_wayformer(variant="small" | "paper" | "unitraj", **overrides)`` builds a
:class:`WayformerExpert`; see :mod:`.model` for the architecture, the loss and the mapping of
configuration keys to UniTraj's ``configs/method/wayformer.yaml``.
"""

from .model import VARIANTS, WayformerExpert, count_parameters, create_wayformer, gmm_min_ade_loss, resolve_config

__all__ = [
    "VARIANTS",
    "WayformerExpert",
    "count_parameters",
    "create_wayformer",
    "gmm_min_ade_loss",
    "resolve_config",
]
