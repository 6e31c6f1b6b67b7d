"""Helpers shared by the synthetic-domain tests: a cached generator and a scenario digest."""

from __future__ import annotations

import hashlib
from functools import lru_cache

import numpy as np

from apekit.data.schema import Scenario
from apekit.data.synthetic import generate


@lru_cache(maxsize=None)
def generated(preset: str, index: int, seed: int = 0):
    """``generate(preset, seed, index)``, cached across the tests of a session."""
    return generate(preset, seed, index)


def scenario_digest(sc: Scenario) -> str:
    """SHA-256 over every array and id of a scenario: equal digests = bit-identical scenarios."""
    h = hashlib.sha256()
    tr, mf = sc.tracks, sc.map_features
    for arr in (tr.position_m, tr.heading_rad, tr.velocity_mps, tr.size_m, tr.valid,
                tr.object_type, mf.points_m, mf.feature_type, mf.offsets,
                sc.dynamic_map_states.state, sc.tracks_to_predict):
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(repr((tr.track_id, mf.feature_id, sc.sdc_index, sc.scenario_id)).encode())
    return h.hexdigest()
