"""The one rule for ranking candidates by an error (lower is better), numpy or torch.

- An earlier candidate beats a later one only when its error is *strictly* lower: exact ties go to
  the LATER candidate, where APE puts its rule experts (deep experts first, rules after;
  ``../shared/specs/ape-method.md``).
- NaN (a sample with no valid ground-truth step, see :mod:`apekit.metrics.displacement`) ranks
  worse than any number: a row of NaN goes to the last candidate, and a pairwise comparison that
  involves NaN carries no preference (callers drop such pairs).

:func:`beats` is the pairwise comparison, :func:`best_index` the winner it implies. Both accept
numpy arrays and torch tensors and return the same kind.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _is_torch(x: Any) -> bool:
    return hasattr(x, "detach") and hasattr(x, "dim")


def _rank_key(errors: Any) -> Any:
    """``errors`` with NaN replaced by +inf (the float dtype is kept)."""
    if _is_torch(errors):
        import torch

        return torch.where(torch.isnan(errors), torch.full_like(errors, float("inf")), errors)
    e = np.asarray(errors)
    return np.where(np.isnan(e), np.inf, e)


def beats(earlier: Any, later: Any) -> Any:
    """Element-wise: True where the earlier candidate wins against the later one.

    ``earlier`` and ``later`` are errors of the same samples (broadcastable), the first from the
    candidate with the lower index. Strictly lower wins; a tie goes to the later candidate;
    NaN is worse than any number (NaN vs NaN: a tie).
    """
    return _rank_key(earlier) < _rank_key(later)


def best_index(errors: Any) -> Any:
    """``[...]`` index along the last axis of the lowest error; ties go to the later candidate.

    The winner under :func:`beats` (the candidate no other one beats): the last position of the
    minimum, NaN counted as +inf, so a row of NaN gives the last index. int64; numpy in, numpy
    out; torch in, torch out (same device).
    """
    key = _rank_key(errors)
    last = key.shape[-1] - 1
    if _is_torch(key):
        import torch

        return last - torch.flip(key, dims=[-1]).argmin(dim=-1)
    return (last - np.argmin(key[..., ::-1], axis=-1)).astype(np.int64)
