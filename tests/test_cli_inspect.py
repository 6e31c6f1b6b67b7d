"""``apekit data inspect`` on refused inputs: exit 2, one stderr line naming the file, nothing
else; and ``--deep``, which builds and checks the batches training would see.

The bad inputs are generated here from copies of the shared files (nothing binary committed).
"""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from apekit import cli
from apekit.data.readers.womd.tfrecord import masked_crc32c
from apekit.errors import InvalidValueError

AV2_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def _inspect(capsys, *args):
    rc = cli.main(["data", "inspect", *map(str, args)])
    out, err = capsys.readouterr()
    return rc, out, err


def _assert_refused(rc, out, err, path):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, err)
    assert len(lines) == 1, err
    assert str(path) in lines[0] and lines[0].startswith("apekit: error: "), lines[0]
    assert "Traceback" not in err and "Warning" not in err
    assert out == ""


@pytest.fixture()
def av2_copy(shared_data, tmp_path) -> Path:
    src = shared_data / "av2" / AV2_ID
    out = tmp_path / AV2_ID
    shutil.copytree(src, out)
    for p in out.iterdir():
        p.chmod(0o644)
    return out


def _huge_length_tfrecord(tmp_path) -> Path:
    head = struct.pack("<Q", 2**40)
    path = tmp_path / "huge.tfrecord"
    path.write_bytes(head + struct.pack("<I", masked_crc32c(head)) + b"\x00" * 32)
    return path


def _deep_json(av2_copy) -> Path:
    p = next(av2_copy.glob("log_map_archive_*.json"))
    p.write_text('{"lane_segments": ' + "[" * 50_000 + "]" * 50_000 + "}")
    return av2_copy


def _huge_int_json(av2_copy) -> Path:
    p = next(av2_copy.glob("log_map_archive_*.json"))
    m = json.loads(p.read_text())
    k = next(iter(m["lane_segments"]))
    m["lane_segments"][k]["left_lane_boundary"][0]["y"] = "__T__"
    p.write_text(json.dumps(m).replace('"__T__"', "1" + "0" * 400))
    return av2_copy


def _bad_parquet_footer(av2_copy) -> Path:
    p = next(av2_copy.glob("scenario_*.parquet"))
    raw = bytearray(p.read_bytes())
    raw[4:40] = bytes(36)  # keep the magic; break the first page header (a multi-line pyarrow error)
    p.write_bytes(bytes(raw))
    return av2_copy


def _garbage_pickle(tmp_path) -> Path:
    path = tmp_path / "sd_garbage.pkl"
    path.write_bytes(b"\x80\x04\x95" + b"\xff" * 40)
    return path


@pytest.mark.parametrize("make", [_huge_length_tfrecord, _garbage_pickle])
def test_refused_files_one_line(capsys, tmp_path, make):
    path = make(tmp_path)
    for extra in ([], ["--deep"]):
        _assert_refused(*_inspect(capsys, path, *extra), path)


@pytest.mark.parametrize("make", [_deep_json, _huge_int_json, _bad_parquet_footer])
def test_refused_av2_dirs_one_line(capsys, av2_copy, make):
    path = make(av2_copy)
    for extra in ([], ["--deep"]):
        _assert_refused(*_inspect(capsys, path, *extra), path)


def test_warnings_before_an_error_are_not_printed(capsys, monkeypatch, tmp_path):
    def noisy(path, cfg, on_error):
        warnings.warn("overflow encountered in cast", RuntimeWarning)
        raise InvalidValueError("bad value", field="tracks.x")  # names no file: the CLI adds it

    monkeypatch.setattr(cli, "_inspect_rows", noisy)
    path = tmp_path / "x.pkl"
    path.write_bytes(b"")
    _assert_refused(*_inspect(capsys, path), path)


def test_untyped_errors_are_one_line_naming_the_input(capsys, monkeypatch, tmp_path):
    def broken(path, cfg, on_error):
        raise OverflowError("cannot convert float infinity to integer\nsecond line")

    monkeypatch.setattr(cli, "_inspect_rows", broken)
    path = tmp_path / "y.tfrecord"
    _assert_refused(*_inspect(capsys, path), path)


def test_deep_ok_on_a_real_file(capsys, shared_data):
    path = shared_data / "womd" / "motion_data_one_scenario.tfrecord"
    rc, out, err = _inspect(capsys, path, "--deep")
    assert rc == 0, err
    assert "deep check: 3 sample(s) assembled into 1 batch(es)" in out
    rc, out, err = _inspect(capsys, path, "--deep", "--json")
    assert rc == 0 and json.loads(out)["deep"] == {"samples": 3, "batches": 1, "finite": True}


def test_deep_refuses_a_batch_with_nan(capsys, monkeypatch, shared_data):
    """What ``--deep`` is for: the plain inspect says ok, the batch training would get holds
    NaN, and ``--deep`` refuses it naming the scenario's file, record and batch key."""
    from apekit.data.dataset import SampleDataset

    real_batch = SampleDataset.batch

    def poisoned(self, ids):
        batch = real_batch(self, ids)
        batch["input_dict"]["map_polylines"][0, 0, 0, 0] = float("nan")
        return batch

    monkeypatch.setattr(SampleDataset, "batch", poisoned)
    path = shared_data / "av2" / AV2_ID
    rc, _, err = _inspect(capsys, path)
    assert rc == 0, err
    rc, out, err = _inspect(capsys, path, "--deep")
    _assert_refused(rc, out, err, path)
    assert "non-finite" in err and "map_polylines" in err and f"record {AV2_ID}" in err


def test_terminal_output_of_a_refused_file(tmp_path):
    """As a user sees it: a real process, stderr as printed (warnings filter included)."""
    path = _huge_length_tfrecord(tmp_path)
    proc = subprocess.run([sys.executable, "-m", "apekit.cli", "data", "inspect", str(path), "--deep"],
                          capture_output=True, text=True)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and str(path) in lines[0], proc.stderr
    assert "truncated record data" in lines[0] and "record #0" in lines[0]


def test_error_about_a_file_outside_the_input_names_the_input(capsys, shared_data, tmp_path):
    """The fuzz case: a ``dataset_summary.pkl`` naming an absolute path; the error names that
    missing file, and the line also names the dataset directory the user passed."""
    import pickle

    ds = tmp_path / "dataset"
    ds.mkdir()
    (ds / "dataset_summary.pkl").write_bytes(pickle.dumps({"/nonexistent/sd_x.pkl": {}}))
    rc, out, err = _inspect(capsys, ds)
    _assert_refused(rc, out, err, ds)
