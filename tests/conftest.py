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


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Directory of the real nuScenes / Waymo / AV2 files (``../shared/data`` or
    ``$APEKIT_SHARED_DATA``). Missing data fails the test under CI (``CI`` set) and
    skips it, loudly, elsewhere."""
    found = _find_shared_data()
    if found is None:
        msg = "real scenario data not found: set APEKIT_SHARED_DATA or place it at ../shared/data"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return found
