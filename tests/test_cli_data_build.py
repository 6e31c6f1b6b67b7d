"""``apekit data build``: on a small ScenarioNet source (generated in ``tmp_path``) it writes the
sample cache (under ``--cache-dir`` or ``$APEKIT_CACHE``) and reports what it built; a path that
does not exist exits with status 2 and one stderr line naming it, no traceback."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

from apekit import cli
from apekit.data.store import SampleStore

BUILDER_ARGS = ["--past-len", "11", "--future-len", "20", "--stride", "5", "--workers", "1"]


def _build(capsys, *args):
    rc = cli.main(["data", "build", *map(str, args)])
    out, err = capsys.readouterr()
    return rc, out, err


def _cache_entries(root: Path):
    return sorted((root / "samples").iterdir()) if (root / "samples").is_dir() else []


@pytest.fixture()
def source(tmp_path, write_scenarionet) -> Path:
    write_scenarionet(tmp_path / "src" / "sd_unit_a.pkl", scenario_id="a", num_tracks=2)
    write_scenarionet(tmp_path / "src" / "sd_unit_b.pkl", scenario_id="b", num_tracks=3)
    return tmp_path / "src"


def test_build_writes_the_cache_and_reports_it(capsys, tmp_path, source):
    """Exit 0; one cache entry under ``--cache-dir`` whose manifest records the builder options
    given and both scenes; stdout reports that entry's sample and scene counts."""
    cache = tmp_path / "cache"
    rc, out, err = _build(capsys, source, "--cache-dir", cache, *BUILDER_ARGS)
    assert rc == 0, err
    assert "Traceback" not in err
    (entry,) = _cache_entries(cache)
    manifest = json.loads((entry / "manifest.json").read_text())
    assert manifest["config"]["past_len"] == 11 and manifest["config"]["future_len"] == 20
    assert manifest["config"]["window_stride"] == 5
    assert sorted(manifest["scenario_ids"]) == ["a", "b"]
    store = SampleStore.load(entry)
    assert len(store) == manifest["num_samples"] > 0
    m = re.search(r"(\d+) samples from (\d+) scenes", out)
    assert m, out
    assert int(m.group(1)) == manifest["num_samples"] and int(m.group(2)) == 2
    assert f"cache: {entry}" in out.splitlines()  # where the samples went


def test_build_uses_apekit_cache_and_rebuild(capsys, tmp_path, source, monkeypatch):
    """Without ``--cache-dir`` the cache goes under ``$APEKIT_CACHE``; a second run reuses the
    entry (files untouched), ``--rebuild`` rewrites it."""
    cache = tmp_path / "env-cache"
    monkeypatch.setenv("APEKIT_CACHE", str(cache))
    rc, first, err = _build(capsys, source, *BUILDER_ARGS)
    assert rc == 0, err
    (entry,) = _cache_entries(cache)
    manifest = entry / "manifest.json"
    stamp = manifest.stat().st_mtime_ns
    rc, second, err = _build(capsys, source, *BUILDER_ARGS)
    assert rc == 0, err
    assert second == first
    assert manifest.stat().st_mtime_ns == stamp
    os.utime(manifest, ns=(0, 0))
    rc, third, err = _build(capsys, source, *BUILDER_ARGS, "--rebuild")
    assert rc == 0, err
    assert third == first
    assert _cache_entries(cache) == [entry]
    assert manifest.stat().st_mtime_ns > 0


def _assert_one_line_error(rc, out, err, path):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, out, err)
    assert len(lines) == 1, err
    assert lines[0].startswith("apekit: error: ") and str(path) in lines[0], lines[0]
    assert "Traceback" not in err
    assert out == ""


def test_missing_path_exits_2_with_one_line_naming_it(capsys, tmp_path):
    """A path that does not exist: status 2, one line naming it, and no cache written."""
    missing = tmp_path / "no" / "such_dir"
    cache = tmp_path / "cache"
    rc, out, err = _build(capsys, missing, "--cache-dir", cache, *BUILDER_ARGS)
    _assert_one_line_error(rc, out, err, missing)
    assert "does not exist" in err
    assert _cache_entries(cache) == []


def test_missing_path_among_several_is_named(capsys, tmp_path, source):
    """With several paths, the line names the missing one (not only the first path)."""
    missing = tmp_path / "gone.pkl"
    rc, out, err = _build(capsys, source, missing, "--cache-dir", tmp_path / "cache", *BUILDER_ARGS)
    _assert_one_line_error(rc, out, err, missing)
