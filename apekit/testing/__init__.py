"""Test helpers and conformance checks for apekit plugins."""

from apekit.testing.batches import random_batch
from apekit.testing.checks import check_expert
from apekit.testing.router_checks import check_router

__all__ = ["random_batch", "check_expert", "check_router"]
