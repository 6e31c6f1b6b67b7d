"""Data layer: readers, sample builder, cache and batches (layout and conventions: ``docs/data.md``).

Nothing here imports ``apekit.metrics``.
"""
