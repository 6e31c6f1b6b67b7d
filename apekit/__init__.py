"""apekit: the Adaptive Prediction Ensemble for out-of-distribution motion forecasting.

Look-ups over the plugin registry (loaded lazily, on first use)::

    import apekit
    apekit.list_experts()            # ['constacc', 'constturn', 'constvel', 'mtr', 'wayformer', ...]
    cv = apekit.create_expert("constvel", future_len=80)
    ape = apekit.wrap(my_model, encoder="encoder", probe_batch=batch)

The names below are imported on first access, so ``import apekit`` (and the data layer's worker
processes) stays light: torch is imported only when a torch-backed name is used.
"""

from importlib import import_module

__version__ = "0.1.0"

_LAZY = {
    "DeepExpert": "apekit.interfaces", "Expert": "apekit.interfaces", "Prediction": "apekit.interfaces",
    "RuleExpert": "apekit.interfaces", "SceneFeatures": "apekit.interfaces",
    "create_expert": "apekit.registry", "create_router": "apekit.registry", "is_expert": "apekit.registry",
    "is_router": "apekit.registry", "list_experts": "apekit.registry", "list_routers": "apekit.registry",
    "plugin_errors": "apekit.registry",
    "wrap": "apekit.wrapping",
    "APE": "apekit.routing.ensemble",
}

__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'apekit' has no attribute {name!r}")


def __dir__():
    return __all__
