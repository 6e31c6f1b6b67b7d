"""apekit: the Adaptive Prediction Ensemble for out-of-distribution motion forecasting.

Look-ups over the plugin registry (loaded lazily, on first use)::

    import apekit
    apekit.list_experts()            # ['constacc', 'constturn', 'constvel', 'mtr', 'wayformer', ...]
    cv = apekit.create_expert("constvel", future_len=80)
"""

from apekit.interfaces import DeepExpert, Expert, Prediction, RuleExpert, SceneFeatures
from apekit.registry import (
    create_expert,
    create_router,
    is_expert,
    is_router,
    list_experts,
    list_routers,
    plugin_errors,
)

from apekit.wrap import wrap

__version__ = "0.1.0"

__all__ = [
    "DeepExpert", "Expert", "Prediction", "RuleExpert", "SceneFeatures",
    "create_expert", "create_router", "is_expert", "is_router", "list_experts", "list_routers",
    "plugin_errors", "wrap", "__version__",
]
