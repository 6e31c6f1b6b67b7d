"""The hooks apekit declares; plugins implement them (pluggy, project name ``apekit``).

A plugin is a module (or object) found through the ``apekit`` entry-point group — built-in and
third-party plugins alike — with functions decorated by :data:`hookimpl`::

    from apekit.hookspecs import hookimpl

    @hookimpl
    def apekit_register_experts(registry):
        registry.register_expert("my_expert", create_my_expert, description="...")

Hooks are called with keyword arguments only.
"""

from __future__ import annotations

import pluggy

PROJECT_NAME = "apekit"
hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


class ApekitHookSpecs:
    """Hook specifications (empty bodies; pluggy collects the implementations)."""

    @hookspec
    def apekit_register_experts(self, registry) -> None:
        """Register expert factories with ``registry.register_expert(name, factory, ...)``.

        ``factory(**config) -> Expert``: every keyword the expert accepts; unknown keywords
        must raise ``ValueError`` / ``TypeError``.
        """

    @hookspec
    def apekit_register_routers(self, registry) -> None:
        """Register router factories with ``registry.register_router(name, factory, ...)``.

        ``factory(**config) -> Router``.
        """
