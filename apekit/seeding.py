"""Deterministic seeds derived from integers (training steps, ranks, epochs, buffer draws)."""

from __future__ import annotations

_MIX = 0x9E3779B97F4A7C15  # 2**64 / golden ratio: spreads consecutive seeds apart
_MASK = (1 << 63) - 1

#: Purposes mixed into :func:`mix_seed` so that different streams never share a seed.
SEED_BUFFER, SEED_STEP = 1, 2


def mix_seed(*parts: int) -> int:
    """A non-negative 63-bit seed from integers (order matters), e.g. ``mix_seed(seed, epoch)``."""
    h = 0x2545F4914F6CDD1D
    for p in parts:
        h = ((h ^ (int(p) & _MASK)) * _MIX + 0x632BE59BD9B4E019) & _MASK
        h ^= h >> 29
    return h
