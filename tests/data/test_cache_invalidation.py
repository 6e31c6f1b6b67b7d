"""``load_or_build``'s cache: keyed by format version, builder config and the source files'
sizes and modification times; a hit builds nothing, a change of any of them rebuilds, and
``rebuild=True`` always builds. ``$APEKIT_CACHE`` sets the cache root.

The ScenarioNet source is a small scenario pickle generated in ``tmp_path`` (no shared data).
Builds are counted by wrapping ``apekit.data.cache_build.build_store``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

import apekit.data.cache_build as cache_build
from apekit.data.cache_build import load_or_build
from apekit.data.config import builder_config

CFG = builder_config("unitraj-mtr", past_len=11, future_len=20, max_num_agents=8, max_num_roads=16, window_stride=5)


@pytest.fixture()
def builds(monkeypatch):
    """The list of paths ``build_store`` was called with (it still builds)."""
    calls = []
    real = cache_build.build_store

    def counting(path, *args, **kwargs):
        calls.append(path)
        return real(path, *args, **kwargs)

    monkeypatch.setattr(cache_build, "build_store", counting)
    return calls


@pytest.fixture()
def cache(tmp_path, monkeypatch) -> Path:
    """``$APEKIT_CACHE`` pointed at a fresh directory (and ``$HOME`` away from the real one)."""
    root = tmp_path / "cache"
    monkeypatch.setenv("APEKIT_CACHE", str(root))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    return root


@pytest.fixture()
def source(tmp_path, write_scenarionet) -> Path:
    """A ScenarioNet directory with one scenario file of two vehicles."""
    write_scenarionet(tmp_path / "src" / "sd_unit_a.pkl", scenario_id="a", num_tracks=2)
    return tmp_path / "src"


def _entries(cache: Path):
    return sorted(p.name for p in (cache / "samples").iterdir())


def _load(source, **kw):
    return load_or_build(str(source), CFG, workers=1, progress=False, **kw)


def test_apekit_cache_sets_the_cache_root(cache, source, tmp_path, builds):
    """Without ``cache_dir`` the store is written under ``$APEKIT_CACHE/samples/<key>/`` (a
    manifest and arrays), nothing under ``~/.cache``; its manifest matches the returned store."""
    store = _load(source)
    assert len(builds) == 1
    (entry,) = _entries(cache)
    manifest = json.loads((cache / "samples" / entry / "manifest.json").read_text())
    assert manifest["num_samples"] == len(store) > 0
    assert manifest["scenario_ids"] == ["a"]
    assert not (tmp_path / "home" / ".cache").exists()


def test_second_load_hits_the_cache(cache, source, builds):
    """Loading the same source with the same config again builds nothing, leaves the cached
    files untouched and returns the same samples (memory-mapped from the cache)."""
    first = _load(source)
    (entry,) = _entries(cache)
    manifest = cache / "samples" / entry / "manifest.json"
    stamp = manifest.stat().st_mtime_ns
    second = _load(source)
    assert len(builds) == 1, "a second load rebuilt the store"
    assert manifest.stat().st_mtime_ns == stamp
    assert _entries(cache) == [entry]
    assert isinstance(second.arrays["track_states"], np.memmap)
    assert len(second) == len(first)
    np.testing.assert_array_equal(second.arrays["track_states"], first.arrays["track_states"])


def test_reading_the_source_does_not_invalidate(cache, source, builds):
    """Only size and modification time count: a changed access time alone is still a hit."""
    _load(source)
    f = source / "sd_unit_a.pkl"
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns + 5_000_000_000, st.st_mtime_ns))
    _load(source)
    assert len(builds) == 1


def test_changed_size_rebuilds_with_the_new_content(cache, source, write_scenarionet, builds):
    """The file rewritten with a third vehicle (new size, modification time set back to the old
    one) is a miss: the store is rebuilt and holds the new tracks, not the stale ones."""
    f = source / "sd_unit_a.pkl"
    old = _load(source)
    assert old.track_ids == [["veh0", "veh1"]]
    st = f.stat()
    write_scenarionet(f, scenario_id="a", num_tracks=3)
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert f.stat().st_size != st.st_size and f.stat().st_mtime_ns == st.st_mtime_ns
    new = _load(source)
    assert len(builds) == 2
    assert new.track_ids == [["veh0", "veh1", "veh2"]]
    assert len(new) > len(old)
    assert len(_entries(cache)) == 2


def test_changed_mtime_rebuilds(cache, source, builds):
    """The same bytes with another modification time (``os.utime``) are a miss too."""
    f = source / "sd_unit_a.pkl"
    first = _load(source)
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns - 60_000_000_000))
    again = _load(source)
    assert len(builds) == 2
    assert len(_entries(cache)) == 2
    assert len(again) == len(first)
    _load(source)  # and the new key is then a hit
    assert len(builds) == 2


def test_added_file_in_the_directory_rebuilds(cache, source, write_scenarionet, builds):
    """A scenario file added to the source directory is a miss; the rebuilt store has both scenes."""
    _load(source)
    write_scenarionet(source / "sd_unit_b.pkl", scenario_id="b", num_tracks=2)
    store = _load(source)
    assert len(builds) == 2
    assert sorted(store.scenario_ids) == ["a", "b"]


def test_changed_builder_config_rebuilds(cache, source, builds):
    """Another builder configuration (window stride) is a different cache entry."""
    _load(source)
    load_or_build(str(source), CFG.replace(window_stride=3), workers=1, progress=False)
    assert len(builds) == 2
    assert len(_entries(cache)) == 2


def test_rebuild_true_forces_a_build_in_place(cache, source, builds):
    """``rebuild=True`` builds although the entry exists, rewrites that same entry (no second
    one) and gives the same samples."""
    first = _load(source)
    (entry,) = _entries(cache)
    manifest = cache / "samples" / entry / "manifest.json"
    os.utime(manifest, ns=(0, 0))  # mark the old entry: a rewrite gives a new mtime
    again = _load(source, rebuild=True)
    assert len(builds) == 2
    assert _entries(cache) == [entry]
    assert manifest.stat().st_mtime_ns > 0
    np.testing.assert_array_equal(again.arrays["track_states"], first.arrays["track_states"])
