"""Shared fixtures. ``shared_data`` is the one way tests find the real scenario files."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _find_shared_data() -> Path | None:
    env = os.environ.get("APEKIT_SHARED_DATA")
    candidates = [Path(env)] if env else []
    candidates.append(REPO_ROOT.parent / "shared" / "data")
    for c in candidates:
        if (c / "scenarionet").is_dir() and (c / "womd").is_dir() and (c / "av2").is_dir():
            return c
    return None


MISSING_DATA = (
    "the real scenario files were not found: the tests read them from ../shared/data beside the "
    "repository (scenarionet/, womd/, av2/) or from $APEKIT_SHARED_DATA; place them there, or run "
    "`APEKIT_WITHOUT_SHARED_DATA=1 pytest` to skip, explicitly, the tests that need them"
)


def pytest_configure(config) -> None:
    """Without the real data the run stops at once with one message (never a silent skip),
    unless ``APEKIT_WITHOUT_SHARED_DATA=1`` asks to skip the tests that need it."""
    if _find_shared_data() is None and not os.environ.get("APEKIT_WITHOUT_SHARED_DATA"):
        raise pytest.UsageError(MISSING_DATA)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Directory of the real nuScenes / Waymo / AV2 files (``../shared/data`` or
    ``$APEKIT_SHARED_DATA``). Missing, the run has already stopped (:func:`pytest_configure`),
    or ``APEKIT_WITHOUT_SHARED_DATA=1`` was set and the test is skipped saying so."""
    found = _find_shared_data()
    if found is None:
        pytest.skip("APEKIT_WITHOUT_SHARED_DATA=1: skipping a test that reads ../shared/data")
    return found


def _scenarionet_dict(scenario_id: str, num_tracks: int, num_steps: int) -> dict:
    """A valid ScenarioNet scenario dict: ``num_tracks`` vehicles driving along +x at 15 m/s in
    parallel lanes 3.5 m apart, one straight lane, 10 Hz, current step 10."""
    import numpy as np

    t = np.arange(num_steps)
    tracks = {}
    for k in range(num_tracks):
        x = 1.5 * t + 6.0 * k
        tracks[f"veh{k}"] = {"type": "VEHICLE", "state": {
            "position": np.stack([x, np.full(num_steps, 3.5 * k), np.zeros(num_steps)], axis=1),
            "heading": np.zeros(num_steps), "velocity": np.tile([15.0, 0.0], (num_steps, 1)),
            "valid": np.ones(num_steps, bool), "length": np.full((num_steps, 1), 4.5),
            "width": np.full((num_steps, 1), 2.0), "height": np.full((num_steps, 1), 1.5)}}
    return {
        "id": scenario_id, "length": num_steps,
        "metadata": {"scenario_id": scenario_id, "dataset": "unit-test", "ts": t * 0.1, "sdc_id": "veh0",
                     "current_time_index": 10},
        "tracks": tracks,
        "map_features": {"lane0": {"type": "LANE_SURFACE_STREET",
                                   "polyline": np.array([[-20.0, 0.0, 0.0], [120.0, 0.0, 0.0]])}},
        "dynamic_map_states": {},
    }


@pytest.fixture()
def write_scenarionet():
    """``write(path, scenario_id="unit", num_tracks=2, num_steps=40) -> path``: writes a small
    valid ScenarioNet scenario pickle (generated, nothing binary committed)."""
    import pickle

    def write(path: Path, scenario_id: str = "unit", num_tracks: int = 2, num_steps: int = 40) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps(_scenarionet_dict(scenario_id, num_tracks, num_steps), protocol=4))
        return path

    return write
