"""The registry of experts and routers, filled by plugins through entry points.

timm-style look-ups over a pluggy-loaded registry: :func:`create_expert` / :func:`list_experts`
/ :func:`is_expert`, :func:`create_router` / :func:`list_routers` / :func:`is_router`,
:func:`registry_entries` (what ``apekit list`` prints) and :func:`plugin_errors`. Plugins are
modules in the ``apekit`` entry-point group, loaded lazily at the first look-up; one that fails
is left out and recorded, and a duplicate name raises :class:`~apekit.errors.PluginError`.
``APEKIT_DISABLE_PLUGIN_AUTOLOAD=1`` loads only the built-ins; ``APEKIT_BLOCK_PLUGINS=a,b``
skips entry points by name. Details: ``docs/plugins.md``.
"""

from __future__ import annotations

import fnmatch
import os
import threading
import warnings
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Callable, Dict, List, Optional

import pluggy

from apekit.errors import PluginError, UnknownPluginError
from apekit.hookspecs import PROJECT_NAME, ApekitHookSpecs

ENTRY_POINT_GROUP = "apekit"
BUILTIN_DISTRIBUTION = "apekit"


@dataclass(frozen=True)
class RegistryEntry:
    """One registered expert or router."""

    kind: str  # "expert" or "router"
    name: str
    factory: Callable[..., Any]
    plugin: str
    distribution: str
    description: str = ""


class Registry:
    """What a plugin's hook receives: ``register_expert`` / ``register_router``."""

    def __init__(self) -> None:
        self._entries: Dict[tuple, RegistryEntry] = {}
        self._current_plugin = "<direct>"
        self._current_dist = "<unknown>"
        #: Messages of the plugins that failed while this registry was loaded.
        self.load_errors: List[str] = []

    def _register(self, kind: str, name: str, factory: Callable[..., Any], description: str) -> None:
        if not isinstance(name, str) or not name:
            raise PluginError(f"plugin {self._current_plugin!r} registered a {kind} with an invalid name {name!r}")
        if not callable(factory):
            raise PluginError(f"plugin {self._current_plugin!r}: factory of {kind} {name!r} is not callable")
        key = (kind, name)
        if key in self._entries:
            other = self._entries[key]
            raise PluginError(
                f"duplicate {kind} name {name!r}: registered by plugin {other.plugin!r} "
                f"({other.distribution}) and by plugin {self._current_plugin!r} ({self._current_dist})"
            )
        self._entries[key] = RegistryEntry(kind, name, factory, self._current_plugin, self._current_dist, description)

    def register_expert(self, name: str, factory: Callable[..., Any], *, description: str = "") -> None:
        """Register an expert factory under ``name``."""
        self._register("expert", name, factory, description)

    def register_router(self, name: str, factory: Callable[..., Any], *, description: str = "") -> None:
        """Register a router factory under ``name``."""
        self._register("router", name, factory, description)

    def entries(self, kind: Optional[str] = None) -> List[RegistryEntry]:
        return sorted((e for e in self._entries.values() if kind is None or e.kind == kind),
                      key=lambda e: (e.kind, e.name))

    def get(self, kind: str, name: str) -> RegistryEntry:
        try:
            return self._entries[(kind, name)]
        except KeyError:
            known = ", ".join(e.name for e in self.entries(kind)) or "none"
            raise UnknownPluginError(f"unknown {kind} {name!r}; registered {kind}s: {known}") from None


_lock = threading.Lock()
_registry: Optional[Registry] = None


def _entry_points() -> List[metadata.EntryPoint]:
    return list(metadata.entry_points(group=ENTRY_POINT_GROUP))


def _dist_name(ep: metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "<unknown distribution>"
    return f"{dist.metadata['Name']} {dist.version}"


def load_registry(*, entry_points: Optional[List[metadata.EntryPoint]] = None) -> Registry:
    """Load every plugin and return a fresh registry (also what tests use with fake entry points)."""
    pm = pluggy.PluginManager(PROJECT_NAME)
    pm.add_hookspecs(ApekitHookSpecs)
    registry = Registry()
    errors: List[str] = []
    eps = _entry_points() if entry_points is None else entry_points
    builtin_only = os.environ.get("APEKIT_DISABLE_PLUGIN_AUTOLOAD", "").strip() not in ("", "0")
    blocked = {b.strip() for b in os.environ.get("APEKIT_BLOCK_PLUGINS", "").split(",") if b.strip()}
    found_builtin = False
    for ep in sorted(eps, key=lambda e: e.name):
        dist = _dist_name(ep)
        is_builtin = dist.split(" ")[0] == BUILTIN_DISTRIBUTION
        found_builtin |= is_builtin
        if ep.name in blocked or (builtin_only and not is_builtin):
            continue
        try:
            plugin = ep.load()
        except Exception as err:  # noqa: BLE001 - a broken plugin must not break apekit
            errors.append(f"Error importing plugin {ep.name!r} ({dist}): {type(err).__name__}: {err}")
            continue
        try:
            pm.register(plugin, name=ep.name)
        except Exception as err:  # noqa: BLE001
            errors.append(f"Error registering plugin {ep.name!r} ({dist}): {type(err).__name__}: {err}")
            continue
        for hook in (pm.hook.apekit_register_experts, pm.hook.apekit_register_routers):
            for impl in hook.get_hookimpls():
                if impl.plugin is not plugin:
                    continue
                registry._current_plugin, registry._current_dist = ep.name, dist
                try:
                    impl.function(registry=registry)
                except PluginError:
                    raise
                except Exception as err:  # noqa: BLE001
                    errors.append(f"Error in plugin {ep.name!r} ({dist}) hook {hook.name}: {type(err).__name__}: {err}")
    if entry_points is None and not found_builtin:
        errors.append("apekit's built-in plugins were not found: install apekit (pip install -e .) "
                      "so its entry points are registered")
    for msg in errors:
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    registry.load_errors = errors
    return registry


def get_registry() -> Registry:
    """The process-wide registry, loaded on first use."""
    global _registry
    with _lock:
        if _registry is None:
            _registry = load_registry()
        return _registry


def reset_registry() -> None:
    """Forget the loaded registry (the next look-up reloads plugins)."""
    global _registry
    with _lock:
        _registry = None


def plugin_errors() -> List[str]:
    """Messages of the plugins that failed to load into the process-wide registry (a registry
    loaded with other entry points, e.g. by a test, keeps its own in ``load_errors``)."""
    return list(get_registry().load_errors)


def _list(kind: str, pattern: Optional[str]) -> List[str]:
    names = [e.name for e in get_registry().entries(kind)]
    return [n for n in names if pattern is None or fnmatch.fnmatch(n, pattern)]


def list_experts(pattern: Optional[str] = None) -> List[str]:
    """Registered expert names (optionally filtered by a glob pattern), sorted."""
    return _list("expert", pattern)


def list_routers(pattern: Optional[str] = None) -> List[str]:
    """Registered router names, sorted."""
    return _list("router", pattern)


def is_expert(name: str) -> bool:
    return name in list_experts()


def is_router(name: str) -> bool:
    return name in list_routers()


def create_expert(name: str, **config: Any):
    """Build the expert registered as ``name`` with keyword configuration."""
    return get_registry().get("expert", name).factory(**config)


def create_router(name: str, **config: Any):
    """Build the router registered as ``name`` with keyword configuration."""
    return get_registry().get("router", name).factory(**config)


def registry_entries() -> List[RegistryEntry]:
    """Every registered expert and router, with the plugin and distribution providing it."""
    return get_registry().entries()
