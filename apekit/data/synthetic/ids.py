"""Names and random streams of generated scenarios: the per-scenario generator, scenario ids
and the reader item string naming one scenario."""

from __future__ import annotations

import zlib

import numpy as np

DEFAULT_NUM_STEPS = 91
DEFAULT_CURRENT_INDEX = 10
DEFAULT_DT_S = 0.1


def scenario_rng(preset_name: str, seed: int, index: int) -> np.random.Generator:
    """The random generator of scenario ``index`` of ``preset_name`` under ``seed``.

    Derived with :class:`numpy.random.SeedSequence` from ``seed`` and a spawn key of
    ``(crc32(preset_name), index)``: stable across processes and numpy sessions.
    """
    key = (zlib.crc32(str(preset_name).encode("utf-8")), int(index))
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=key))


def scenario_id(preset_name: str, seed: int, index: int) -> str:
    """``urban-000042`` for seed 0, ``urban-s3-000042`` for seed 3."""
    if int(seed) == 0:
        return f"{preset_name}-{int(index):06d}"
    return f"{preset_name}-s{int(seed)}-{int(index):06d}"


def spec_string(preset_name: str, seed: int, index: int, num_steps: int,
                current_index: int = DEFAULT_CURRENT_INDEX) -> str:
    """The reader item naming one scenario: ``synthetic:urban?seed=0&index=17&steps=91``
    (``&current=<i>`` appended when the current index is not the default)."""
    out = f"synthetic:{preset_name}?seed={int(seed)}&index={int(index)}&steps={int(num_steps)}"
    if int(current_index) != DEFAULT_CURRENT_INDEX:
        out += f"&current={int(current_index)}"
    return out
