"""Hostile WOMD and AV2 inputs: regression tests for what the fuzz campaign found, and
property tests of the decoders on arbitrary bytes.

Every reproducer is generated here from a hand-made record or a copy of a shared file (no
binary file is committed). What each one used to do is in its test's docstring.
"""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from apekit.data.readers.av2 import load_av2_scenario
from apekit.data.readers.av2 import tracks as av2_tracks
from apekit.data.readers.av2 import vector_map
from apekit.data.readers.womd import decode_scenario, read_womd_file
from apekit.data.readers.womd import protowire as pw
from apekit.data.readers.womd.tfrecord import (
    iter_records,
    masked_crc32c,
    read_record_index,
    write_records,
)
from apekit.errors import CorruptFileError, DataError, InvalidValueError

SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
PARQUET = f"scenario_{SCENARIO_ID}.parquet"
MAP_JSON = f"log_map_archive_{SCENARIO_ID}.json"

_FAST = settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)


def _located(err: DataError, path, *parts: str) -> None:
    msg = str(err)
    assert err.file is not None and str(path) in msg, msg
    for p in parts:
        assert p in msg, msg


# ----------------------------------------------------------------------------- TFRecord


def _header(length: int) -> bytes:
    head = struct.pack("<Q", length)
    return head + struct.pack("<I", masked_crc32c(head))


@pytest.mark.parametrize("length", [2**40, 2**63, 2**64 - 1, 10_000])
def test_declared_length_past_end_of_file_is_corrupt(tmp_path, length):
    """A record length with a valid length CRC used to be read as declared: 2**40 raised
    MemoryError, 2**63 OverflowError. Now it is checked against the bytes left first."""
    path = tmp_path / "huge.tfrecord"
    path.write_bytes(_header(length) + b"\x00" * 64)
    readers = [
        lambda p: list(iter_records(p)),
        lambda p: list(iter_records(p, verify=False)),
        lambda p: read_record_index(p),
        lambda p: read_record_index(p, verify=True),
        lambda p: list(read_womd_file(p)),
    ]
    for read in readers:
        with pytest.raises(CorruptFileError) as err:
            read(path)
        _located(err.value, path, "record #0", "field data", "truncated record data", f"of {length} bytes")


def test_huge_length_of_a_later_record_names_that_record(tmp_path):
    path = tmp_path / "two.tfrecord"
    write_records(path, [b"first"])
    with open(path, "ab") as fh:
        fh.write(_header(2**62))
    it = iter_records(path)
    assert next(it) == b"first"
    with pytest.raises(CorruptFileError, match=r"record #1"):
        next(it)


def test_read_record_index_verify_checks_the_data_crc(tmp_path):
    """Issue 12: ``read_record_index(verify=True)`` must catch a flipped data byte."""
    path = tmp_path / "flip.tfrecord"
    write_records(path, [b"alpha" * 20, b"beta" * 30])
    raw = bytearray(path.read_bytes())
    second_data = 12 + 100 + 4 + 12
    raw[second_data + 7] ^= 0x04
    path.write_bytes(bytes(raw))
    assert read_record_index(path) == [(0, 100), (116, 120)]  # headers alone are fine
    with pytest.raises(CorruptFileError) as err:
        read_record_index(path, verify=True)
    _located(err.value, path, "record #1", "bad CRC of the record data", "field data_crc")


# ----------------------------------------------------------------------------- protobuf


def test_varint_past_64_bits_is_a_wire_error():
    """A 10-byte varint with a 10th byte above 1 decoded to an int >= 2**64, which overflowed
    ``np.array(..., int64)`` (tracks_to_predict) as an untyped OverflowError."""
    ok = b"\xff" * 9 + b"\x01"
    assert pw.read_varint(memoryview(ok), 0) == (2**64 - 1, 10)
    for bad in (b"\xff" * 9 + b"\x02", b"\x80" * 9 + b"\x7f"):
        with pytest.raises(pw.WireError, match="overflows 64 bits"):
            pw.read_varint(memoryview(bad), 0)
        with pytest.raises(pw.WireError, match="overflows 64 bits"):
            pw.decode_packed_varints(bad)
    assert pw.decode_packed_varints(ok + b"\x05").tolist() == [2**64 - 1, 5]


def _scenario_bytes(track_index_varint: bytes) -> bytes:
    f = pw.encode_field
    state = b"".join([f(2, pw.FIXED64, struct.pack("<d", 1.0)), f(11, pw.VARINT, 1)])
    track = f(1, pw.VARINT, 7) + f(2, pw.VARINT, 1) + f(3, pw.LEN, state)
    required = bytes([0x08]) + track_index_varint  # field 1, varint
    return b"".join([
        f(5, pw.LEN, b"abc"), f(1, pw.LEN, struct.pack("<d", 0.0)), f(2, pw.LEN, track),
        f(11, pw.LEN, required),
    ])


def test_overflowing_track_index_is_corrupt_file_error(tmp_path):
    """The fuzz reproducer: ``tracks_to_predict[0].track_index`` as a 2**70 varint."""
    path = tmp_path / "tp.tfrecord"
    write_records(path, [_scenario_bytes(b"\xff" * 9 + b"\x7f")])
    with pytest.raises(CorruptFileError) as err:
        list(read_womd_file(path))
    _located(err.value, path, "record #0/abc", "overflows 64 bits")
    # The same scenario with a sane index decodes.
    write_records(path, [_scenario_bytes(b"\x00")])
    (sc,) = list(read_womd_file(path))
    assert sc.tracks_to_predict.tolist() == [0]


@_FAST
@given(st.binary(max_size=200))
def test_parse_message_raises_only_wire_errors(data):
    try:
        pw.parse_message(data)
    except pw.WireError:
        pass


@_FAST
@given(st.binary(max_size=300))
def test_decode_scenario_raises_only_data_errors(data):
    try:
        decode_scenario(data, file="x.tfrecord")
    except DataError as err:
        assert "x.tfrecord" in str(err)


@_FAST
@given(st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), min_size=1, max_size=4),
       st.integers(0, 420))
def test_framing_mutations_raise_only_corrupt_file_errors(tmp_path_factory, edits, cut):
    path = tmp_path_factory.mktemp("tf") / "m.tfrecord"
    write_records(path, [_scenario_bytes(b"\x00"), b"second record" * 10])
    raw = bytearray(path.read_bytes())
    for pos, value in edits:
        raw[pos % len(raw)] = value
    path.write_bytes(bytes(raw[: max(cut, 1)]))
    for read in (lambda p: list(iter_records(p)), lambda p: read_record_index(p, verify=True),
                 lambda p: read_record_index(p), lambda p: list(read_womd_file(p))):
        try:
            read(path)
        except CorruptFileError as err:
            assert str(path) in str(err) and "record #" in str(err)
        except DataError:
            pass


# ----------------------------------------------------------------------------- AV2


@pytest.fixture()
def av2_copy(shared_data: Path, tmp_path: Path) -> Path:
    src = shared_data / "av2" / SCENARIO_ID
    out = tmp_path / SCENARIO_ID
    out.mkdir()
    for name in (PARQUET, MAP_JSON):
        shutil.copyfile(src / name, out / name)
    return out


def _first_lane(m: dict) -> str:
    return next(iter(m["lane_segments"]))


def _write_raw_json(path: Path, m: dict, token: str, raw: str) -> None:
    path.write_text(json.dumps(m).replace(f'"{token}"', raw))


@pytest.mark.parametrize("raw, error, what", [
    ("1" + "0" * 400, InvalidValueError, "bad map point"),          # int past float64: OverflowError
    ("-1" + "0" * 400, InvalidValueError, "bad map point"),
    ("1e999", InvalidValueError, "non-finite map point"),            # json reads inf
    ("Infinity", InvalidValueError, "non-finite map point"),
    ("NaN", InvalidValueError, "non-finite map point"),
    ("1" + "0" * 5000, CorruptFileError, "cannot decode map json"),  # past int-string limit: ValueError
])
def test_hostile_json_numbers_are_typed_and_located(av2_copy, raw, error, what):
    """JSON integers past 1e308 raised an untyped OverflowError from the float64 conversion."""
    path = av2_copy / MAP_JSON
    m = json.loads(path.read_text())
    k = _first_lane(m)
    m["lane_segments"][k]["left_lane_boundary"][1]["x"] = "__TOKEN__"
    _write_raw_json(path, m, "__TOKEN__", raw)
    with pytest.raises(error) as err:
        load_av2_scenario(av2_copy)
    _located(err.value, path, what)
    if error is InvalidValueError:
        assert err.value.field == f"lane_segments.{k}.left_lane_boundary"


def test_deeply_nested_json_is_corrupt_file_error(av2_copy):
    """100 000 nested brackets raised RecursionError out of ``json.loads``."""
    path = av2_copy / MAP_JSON
    path.write_text('{"lane_segments": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(CorruptFileError) as err:
        load_av2_scenario(av2_copy)
    _located(err.value, path, "nested too deeply", "field json")


@pytest.mark.parametrize("scale", [1e5, 1e15, 1e300])
def test_lane_longer_than_the_bound_is_refused_before_resampling(av2_copy, scale):
    """A boundary point at 1e15 m asked the centre-line resampler for ~1e15 points
    (MemoryError); at 1e300 the length overflowed to inf."""
    path = av2_copy / MAP_JSON
    m = json.loads(path.read_text())
    keys = list(m["lane_segments"])
    k = keys[3]
    m["lane_segments"][k]["right_lane_boundary"][-1]["y"] = scale
    path.write_text(json.dumps(m))
    with pytest.raises(InvalidValueError) as err:
        load_av2_scenario(av2_copy)
    _located(err.value, path, "lane boundary is", f"more than {vector_map.MAX_LANE_LENGTH_M:g} m")
    assert err.value.field == f"lane_segments.{k}.right_lane_boundary"


def test_polyline_lengths_do_not_spill_between_polylines():
    pts = np.array([[0, 0, 0], [3, 4, 0], [1e300, 0, 0], [-1e300, 0, 0], [0, 0, 0], [0, 0, 2]], float)
    lengths = vector_map._polyline_lengths(pts, np.array([0, 2, 4, 6]))
    assert lengths.tolist() == [5.0, np.inf, 2.0]


def _set_column(path: Path, name: str, values) -> None:
    table = pq.read_table(path)
    i = table.schema.get_field_index(name)
    pq.write_table(table.set_column(i, name, pa.array(values)), path)


@pytest.mark.parametrize("value", [10**12, 2**62, av2_tracks.MAX_NUM_TIMESTAMPS + 1, 0])
def test_num_timestamps_is_bounded_before_allocation(av2_copy, value):
    """``num_timestamps`` 1e12 allocated ``[A, 1e12]`` arrays (MemoryError)."""
    path = av2_copy / PARQUET
    n = pq.read_table(path).num_rows
    _set_column(path, "num_timestamps", np.full(n, value, np.int64))
    with pytest.raises(InvalidValueError) as err:
        load_av2_scenario(av2_copy)
    _located(err.value, path, f"num_timestamps is {value}")
    assert err.value.field == "num_timestamps"


@pytest.mark.parametrize("end", [np.inf, 1e300, 3.15986559459579e17 + 1e9 * 1e6])
def test_scenario_duration_is_bounded(av2_copy, end):
    path = av2_copy / PARQUET
    n = pq.read_table(path).num_rows
    _set_column(path, "end_timestamp", np.full(n, end))
    with pytest.raises(InvalidValueError) as err:
        load_av2_scenario(av2_copy)
    _located(err.value, path)
    assert err.value.field == "end_timestamp"


def test_track_steps_are_bounded(av2_copy, monkeypatch):
    monkeypatch.setattr(av2_tracks, "MAX_TRACK_STEPS", 1000)
    with pytest.raises(InvalidValueError) as err:
        load_av2_scenario(av2_copy)
    _located(err.value, av2_copy / PARQUET, "track-steps")


def test_invalid_utf8_in_a_string_column_is_corrupt_file_error(av2_copy):
    """A flipped byte in a parquet string page gave an untyped ``ArrowException: Wrapping ...
    failed`` from ``to_numpy``: decoding does not validate UTF-8."""
    path = av2_copy / PARQUET
    table = pq.read_table(path)
    ids = [s.encode() for s in table.column("track_id").to_pylist()]
    ids[5] = b"\xff\xfe" + ids[5][2:]
    offsets = np.concatenate([[0], np.cumsum([len(s) for s in ids])]).astype(np.int32)
    bad = pa.Array.from_buffers(pa.string(), len(ids), [None, pa.py_buffer(offsets.tobytes()),
                                                         pa.py_buffer(b"".join(ids))])
    i = table.schema.get_field_index("track_id")
    pq.write_table(table.set_column(i, "track_id", bad), path)
    with pytest.raises(CorruptFileError) as err:
        load_av2_scenario(av2_copy)
    _located(err.value, path, "UTF8")
    assert err.value.field == "track_id"


def test_truncated_second_record_reports_the_bytes_left_after_its_header(tmp_path):
    """One whole record (5 bytes of data), then a header declaring 1,000 bytes with 40 left:
    the message counts the bytes after that header (the file size less the offset and the
    12-byte header), naming record #1."""
    data = b"hello"
    whole = _header(len(data)) + data + struct.pack("<I", masked_crc32c(data))
    path = tmp_path / "cut.tfrecord"
    path.write_bytes(whole + _header(1000) + b"\x00" * 40)
    with pytest.raises(CorruptFileError) as err:
        list(iter_records(path))
    _located(err.value, path, "record #1", "field data", "truncated record data: 40 of 1000 bytes",
             f"at byte {len(whole)}")
