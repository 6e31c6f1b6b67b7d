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
