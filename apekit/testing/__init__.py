"""Test helpers and conformance checks for apekit plugins."""

from apekit.testing.batches import random_batch

__all__ = ["random_batch"]
