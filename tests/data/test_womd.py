"""Tests of the TensorFlow-free WOMD reader: TFRecord framing + CRC32-C, the protobuf wire
decoder, and the Scenario conversion (real shared file and hand-made records).

Expected values for the shared file come from its README (id, steps, current index, tracks,
map features, tracks to predict) and from a separate scratch decode written without apekit's
decoder (a recursive tag walker with ``struct``): map feature counts per oneof kind and type
enum, 19636 map points, per-type track counts, 4596 valid states, the SDC's and track 1580's
state at step 10, and the 12 signal-controlled lanes.
"""

from __future__ import annotations

import os
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from apekit.data.readers.womd import protowire as pw
from apekit.data.readers.womd import WOMDSource, is_tfrecord_name, read_womd_file
from apekit.data.schema import MapFeatureType, ObjectType
from apekit.data.readers.womd import tfrecord
from apekit.data.readers.womd.tfrecord import (
    crc32c,
    iter_records,
    masked_crc32c,
    read_record_index,
    write_records,
)
from apekit.errors import (
    CorruptFileError,
    InvalidValueError,
    MissingFieldError,
    UnknownMapFeatureError,
)

WOMD_FILE = "womd/motion_data_one_scenario.tfrecord"


@pytest.fixture(scope="module")
def womd_path(shared_data: Path) -> Path:
    return shared_data / WOMD_FILE


@pytest.fixture(scope="module")
def scenario(womd_path: Path):
    (sc,) = list(read_womd_file(womd_path))
    return sc


# ----------------------------------------------------------------------------- CRC32-C


def _crc32c_bitwise(data: bytes) -> int:
    """Reference CRC32-C, one bit at a time (slow; small inputs only)."""
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
    return crc ^ 0xFFFFFFFF


@pytest.mark.parametrize(
    "data, expected",
    [
        (b"", 0x00000000),
        (b"123456789", 0xE3069283),
        # RFC 3720 (iSCSI) appendix B.4 vectors.
        (bytes(32), 0x8A9136AA),
        (b"\xff" * 32, 0x62A8AB43),
        (bytes(range(32)), 0x46DD794E),
        (bytes(range(31, -1, -1)), 0x113FDB5C),
    ],
)
def test_crc32c_known_vectors(data, expected):
    assert crc32c(data) == expected


@pytest.mark.parametrize("n", [1, 63, 64, 65, 255, 256, 257, 511, 4096, 5001, 20000])
def test_crc32c_matches_bitwise_reference(n):
    data = np.random.default_rng(n).integers(0, 256, n, dtype=np.uint8).tobytes()
    assert crc32c(data) == _crc32c_bitwise(data)
    k = n // 3
    assert crc32c(data[k:], crc32c(data[:k])) == crc32c(data)  # continuation


def test_crc32c_multi_block(monkeypatch):
    data = np.random.default_rng(7).integers(0, 256, 300_003, dtype=np.uint8).tobytes()
    whole = crc32c(data)
    monkeypatch.setattr(tfrecord, "_BLOCK", 1 << 12)  # force ~74 blocks
    assert crc32c(data) == whole
    monkeypatch.setattr(tfrecord, "_BLOCK", 1 << 22)
    small = data[:9000]
    assert crc32c(small) == _crc32c_bitwise(small)


def test_crc32c_speed():
    """Vectorised, not a byte loop: 1 MiB well under the 50 ms target (measured ~3 ms)."""
    data = os.urandom(1 << 20)
    crc32c(data)
    best = min(_timed(lambda: crc32c(data)) for _ in range(3))
    assert best < 0.05, f"crc32c took {best * 1e3:.1f} ms per MiB"


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def test_masked_crc_matches_real_file_header(womd_path):
    head = womd_path.read_bytes()[:12]
    assert masked_crc32c(head[:8]) == struct.unpack("<I", head[8:12])[0]


# ----------------------------------------------------------------------------- framing


def test_write_then_iter_round_trip(tmp_path):
    records = [b"", b"a", os.urandom(1000), bytes(70_000), b"\x00\xff" * 7]
    path = tmp_path / "x.tfrecord"
    assert write_records(path, records) == len(records)
    assert list(iter_records(path)) == records
    assert list(iter_records(path, verify=False)) == records
    index = read_record_index(path)
    assert [n for _, n in index] == [len(r) for r in records]
    offsets = np.cumsum([0] + [16 + len(r) for r in records[:-1]])
    assert [o for o, _ in index] == offsets.tolist()
    assert read_record_index(path, verify=True) == index
    assert os.path.getsize(path) == sum(16 + len(r) for r in records)


def test_read_real_file_framing(womd_path):
    assert read_record_index(womd_path) == [(0, 952947)]
    (rec,) = list(iter_records(womd_path))
    assert len(rec) == 952947


def _expect_corrupt(path, what, record="#0", reader=None):
    reader = reader or (lambda p: list(iter_records(p)))
    with pytest.raises(CorruptFileError) as info:
        reader(path)
    msg = str(info.value)
    assert str(path) in msg and f"record {record}" in msg and what in msg, msg
    return info.value


@pytest.mark.parametrize(
    "cut, what",
    [
        (5, "truncated record header"),
        (12 + 1000, "truncated record data"),
        (12 + 952947 + 2, "truncated record: data CRC"),
    ],
)
def test_truncated_file(womd_path, tmp_path, cut, what):
    bad = tmp_path / "cut.tfrecord"
    bad.write_bytes(womd_path.read_bytes()[:cut])
    _expect_corrupt(bad, what)
    # The scenario reader raises the same, and the index reader detects it too.
    _expect_corrupt(bad, what, reader=lambda p: list(read_womd_file(p)))
    with pytest.raises(CorruptFileError):
        read_record_index(bad)


def test_flipped_data_byte_is_bad_data_crc(womd_path, tmp_path):
    raw = bytearray(womd_path.read_bytes())
    raw[12 + 500_000] ^= 0x10
    bad = tmp_path / "flip.tfrecord"
    bad.write_bytes(bytes(raw))
    _expect_corrupt(bad, "bad CRC of the record data")
    # Without verification the bytes come back as they are.
    (rec,) = list(iter_records(bad, verify=False))
    assert rec[500_000] == raw[12 + 500_000]


def test_flipped_length_crc_byte(womd_path, tmp_path):
    raw = bytearray(womd_path.read_bytes())
    raw[9] ^= 0x01
    bad = tmp_path / "lencrc.tfrecord"
    bad.write_bytes(bytes(raw))
    _expect_corrupt(bad, "bad CRC of the record length")
    _expect_corrupt(bad, "bad CRC of the record length", reader=lambda p: read_record_index(p, True))


def test_error_names_the_failing_record_index(tmp_path):
    path = tmp_path / "four.tfrecord"
    write_records(path, [b"zero", b"one", b"two", b"three"])
    raw = bytearray(path.read_bytes())
    raw[-6] ^= 0xFF  # inside record #3's data
    path.write_bytes(bytes(raw))
    it = iter_records(path)
    assert [next(it) for _ in range(3)] == [b"zero", b"one", b"two"]
    with pytest.raises(CorruptFileError, match=r"record #3"):
        next(it)


def test_missing_file_is_corrupt_file_error(tmp_path):
    with pytest.raises(CorruptFileError, match="cannot open"):
        list(iter_records(tmp_path / "absent.tfrecord"))


# ----------------------------------------------------------------------------- protowire


def test_varints_and_signed_values():
    for v in [0, 1, 127, 128, 300, 2**31 - 1, 2**63 + 5]:
        assert pw.read_varint(memoryview(pw.encode_varint(v)), 0) == (v, len(pw.encode_varint(v)))
    neg = pw.encode_field(1, pw.VARINT, -5)  # int32 -5: 10-byte two's complement
    assert len(neg) == 11
    (value,) = pw.parse_message(neg)[1]
    assert pw.to_int32(value) == -5 and pw.to_int64(value) == -5


def test_packed_and_unpacked_repeated_scalars():
    values = [0, 1, 127, 128, 16384, 2**40, 2**64 - 3]
    packed = b"".join(pw.encode_varint(v) for v in values)
    msg = pw.parse_message(
        pw.encode_field(4, pw.LEN, packed)
        + pw.encode_field(4, pw.VARINT, 9)
        + pw.encode_field(1, pw.LEN, struct.pack("<3d", 0.5, 1.5, 2.5))
        + pw.encode_field(1, pw.FIXED64, struct.pack("<d", 3.5))
        + pw.encode_field(2, pw.FIXED32, struct.pack("<f", 0.25))
    )
    got = pw.repeated_varints(msg[4], dtype=np.uint64)
    assert got.tolist() == values + [9]
    assert pw.repeated_varints(msg[4])[-2] == -3  # int64 view
    assert pw.repeated_doubles(msg[1]).tolist() == [0.5, 1.5, 2.5, 3.5]
    assert pw.repeated_floats(msg[2]).tolist() == [0.25]


@pytest.mark.parametrize(
    "buf, what",
    [
        (b"\x08", "truncated varint"),
        (b"\x08\xff\xff", "truncated varint"),
        (b"\x12\x05abc", "runs past the end"),
        (b"\x09\x00\x00", "truncated fixed64"),
        (b"\x0b", "unsupported wire type 3"),
        (b"\x00\x01", "field number 0"),
        (b"\x08" + b"\xff" * 11 + b"\x01", "longer than 10 bytes"),
    ],
)
def test_malformed_wire_bytes(buf, what):
    with pytest.raises(pw.WireError, match=what):
        pw.parse_message(buf)


def test_fixed_layout_splits_matching_and_other_messages():
    layout = pw.FixedLayout([("a", 1, "double"), ("b", 2, "float"), ("ok", 3, "bool")])
    full = pw.encode_field(1, pw.FIXED64, struct.pack("<d", 2.0)) + pw.encode_field(
        2, pw.FIXED32, struct.pack("<f", 3.0)
    ) + pw.encode_field(3, pw.VARINT, 1)
    swapped = full[9:14] + full[:9] + full[14:]  # same length, other order → slow path
    msgs = [memoryview(full), memoryview(swapped), memoryview(full[:9]), memoryview(full)]
    records, matched, others = layout.decode(msgs)
    assert layout.size == len(full) == 16
    assert matched.tolist() == [0, 3] and others.tolist() == [1, 2]
    assert records["a"].tolist() == [2.0, 2.0] and records["ok"].tolist() == [1, 1]


# ----------------------------------------------------------------------------- hand-made records


def _d(n, x):
    return pw.encode_field(n, pw.FIXED64, struct.pack("<d", x))


def _f(n, x):
    return pw.encode_field(n, pw.FIXED32, struct.pack("<f", x))


def _v(n, x):
    return pw.encode_field(n, pw.VARINT, x)


def _m(n, payload):
    return pw.encode_field(n, pw.LEN, payload)


def _state(x, y, valid=True, *, reverse=False, omit=()):
    fields = [
        (2, _d(2, x)), (3, _d(3, y)), (4, _d(4, 1.5)), (5, _f(5, 4.5)), (6, _f(6, 2.0)),
        (7, _f(7, 1.25)), (8, _f(8, 0.5)), (9, _f(9, 3.0)), (10, _f(10, -1.0)),
        (11, _v(11, int(valid))),
    ]
    fields = [b for n, b in fields if n not in omit]
    return b"".join(reversed(fields) if reverse else fields)


def _point(x, y, z=0.0, *, omit_z=False):
    return _d(1, x) + _d(2, y) + (b"" if omit_z else _d(3, z))


def _scenario_bytes(*, features=None, packed_times=False, tracks=None, num_steps=3, sid="hand-01"):
    times = [0.1 * i + 5.0 for i in range(num_steps)]
    out = _m(5, sid.encode())
    if packed_times:
        out += _m(1, struct.pack(f"<{num_steps}d", *times))
    else:
        out += b"".join(_d(1, t) for t in times)
    if tracks is None:
        tracks = [
            _v(1, 7) + _v(2, 1) + b"".join(_m(3, _state(i, -i)) for i in range(num_steps)),
            _v(1, 8) + _v(2, 2) + b"".join(
                _m(3, _state(10 + i, 20, valid=i != 1, reverse=True, omit={7})) for i in range(num_steps)
            ),
        ]
    out += b"".join(_m(2, t) for t in tracks)
    if features is None:
        features = [
            _v(1, 100) + _m(3, _v(2, 2) + b"".join(_m(8, _point(i, 0, 1)) for i in range(4))),
            _v(1, 101) + _m(4, _v(1, 7) + _m(2, _point(0, 1)) + _m(2, _point(0, 2, omit_z=True))),
            _v(1, 102) + _m(5, _m(2, _point(5, 5))),
            _v(1, 103) + _m(7, _v(1, 100) + _m(2, _point(9, 9, 2))),
            _v(1, 104) + _m(8, b"".join(_m(1, _point(*p)) for p in [(0, 0), (1, 0), (1, 1)])),
            _v(1, 105) + _m(10, b"".join(_m(1, _point(*p)) for p in [(0, 0), (2, 0), (2, 2), (0, 0)])),
        ]
    out += b"".join(_m(8, f) for f in features)
    lane_state = lambda t: _v(1, 100) + _v(2, 4 + t % 2) + _m(3, _point(3, 0))  # noqa: E731
    dms = [_m(1, lane_state(t)) + (_m(1, _v(1, 200) + _v(2, 6)) if t >= 1 else b"") for t in range(num_steps)]
    out += b"".join(_m(7, d) for d in dms)
    out += _v(6, 0) + _v(10, 1) + _m(11, _v(1, 1) + _v(2, 1))
    return out


@pytest.mark.parametrize("packed_times", [False, True])
def test_hand_made_scenario_decodes(tmp_path, packed_times):
    path = tmp_path / "hand.tfrecord-00000-of-00001"
    write_records(path, [_scenario_bytes(packed_times=packed_times)])
    (sc,) = list(read_womd_file(path))
    assert sc.scenario_id == "hand-01" and sc.dataset_name == "waymo" and sc.source == str(path)
    np.testing.assert_allclose(sc.timestamps_s, [0.0, 0.1, 0.2], atol=1e-12)
    assert sc.current_index == 1 and sc.sdc_index == 0 and sc.tracks_to_predict.tolist() == [1]
    tr = sc.tracks
    assert tr.track_id == ("7", "8")
    assert tr.object_type.tolist() == [ObjectType.VEHICLE, ObjectType.PEDESTRIAN]
    assert tr.valid.tolist() == [[True] * 3, [True, False, True]]
    # Track 7 went through the fixed-layout path, track 8 (reversed, no height) through the
    # field-by-field path: the same values must come out.
    np.testing.assert_allclose(tr.position_m[0], [[0, 0, 1.5], [1, -1, 1.5], [2, -2, 1.5]])
    np.testing.assert_allclose(tr.position_m[1], [[10, 20, 1.5], [0, 0, 0], [12, 20, 1.5]])
    np.testing.assert_allclose(tr.size_m[0, 0], [4.5, 2.0, 1.25])
    np.testing.assert_allclose(tr.size_m[1, 0], [4.5, 2.0, 0.0])
    np.testing.assert_allclose(tr.velocity_mps[:, 2], [[3.0, -1.0], [3.0, -1.0]])
    np.testing.assert_allclose(tr.heading_rad[:, 0], [0.5, 0.5])
    assert not tr.heading_rad[1, 1] and not tr.size_m[1, 1].any()  # invalid step zeroed
    mf = sc.map_features
    assert mf.feature_id == ("100", "101", "102", "103", "104", "105")
    assert mf.feature_type.tolist() == [
        MapFeatureType.LANE_SURFACE_STREET,
        MapFeatureType.ROAD_LINE_SOLID_DOUBLE_YELLOW,
        MapFeatureType.ROAD_EDGE_UNKNOWN,
        MapFeatureType.STOP_SIGN,
        MapFeatureType.CROSSWALK,
        MapFeatureType.DRIVEWAY,
    ]
    assert np.diff(mf.offsets).tolist() == [4, 2, 1, 1, 4, 4]  # crosswalk closed, driveway already
    np.testing.assert_allclose(mf.polyline(1), [[0, 1, 0], [0, 2, 0]])
    np.testing.assert_allclose(mf.polyline(3), [[9, 9, 2]])
    np.testing.assert_allclose(mf.polyline(4)[[0, -1]], [[0, 0, 0], [0, 0, 0]])
    dyn = sc.dynamic_map_states
    assert dyn.lane_id == ("100", "200")
    assert dyn.state.tolist() == [[4, 5, 4], [0, 6, 6]]
    np.testing.assert_allclose(dyn.stop_point_m, [[3, 0, 0], [0, 0, 0]])


def test_unknown_map_feature(tmp_path):
    feats = [
        _v(1, 100) + _m(3, _m(8, _point(0, 0))),
        _v(1, 777) + _m(6, _m(1, _point(0, 0))),  # field 6 is not a feature_data alternative
    ]
    path = tmp_path / "unknown.tfrecord"
    write_records(path, [_scenario_bytes(features=feats)])
    with pytest.raises(UnknownMapFeatureError) as info:
        list(read_womd_file(path))
    msg = str(info.value)
    assert str(path) in msg and "record #0" in msg and "777" in msg and "fields [6]" in msg, msg


@pytest.mark.parametrize(
    "feature, what",
    [
        (_v(1, 55), "no feature data"),
        (_v(1, 55) + _m(3, _v(2, 9)), "unknown lane type 9"),
        (_v(1, 55) + _m(4, _v(1, 12)), "unknown road_line type 12"),
        (_v(1, 55) + _m(5, _v(1, 3)), "unknown road_edge type 3"),
    ],
)
def test_unknown_feature_kinds_and_types(tmp_path, feature, what):
    path = tmp_path / "kinds.tfrecord"
    write_records(path, [_scenario_bytes(features=[feature])])
    with pytest.raises(UnknownMapFeatureError, match=what) as info:
        list(read_womd_file(path))
    assert "55" in str(info.value) and "record #0/hand-01" in str(info.value)


def test_stop_sign_without_position(tmp_path):
    path = tmp_path / "stop.tfrecord"
    write_records(path, [_scenario_bytes(features=[_v(1, 3) + _m(7, _v(1, 100))])])
    with pytest.raises(MissingFieldError, match="stop sign 3 has no position"):
        list(read_womd_file(path))


@pytest.mark.parametrize(
    "payload",
    [
        b"\xde\xad\xbe\xef" * 8,  # wire type 6
        b"\x12\xff\x01abc",  # tracks field longer than the record
        _m(5, b"hand") + b"\x10",  # truncated varint after a valid scenario_id
        _m(5, b"\xff\xfe"),  # scenario_id not UTF-8
    ],
)
def test_garbage_protobuf_with_valid_crc(tmp_path, payload):
    path = tmp_path / "garbage.tfrecord"
    write_records(path, [_scenario_bytes(), payload])
    it = read_womd_file(path)
    assert next(it).scenario_id == "hand-01"  # record #0 is fine
    with pytest.raises(CorruptFileError, match="malformed protobuf") as info:
        next(it)
    assert str(path) in str(info.value) and "record #1" in str(info.value)


def test_garbage_inside_a_track_names_the_track(tmp_path):
    tracks = [_v(1, 7) + _v(2, 1) + b"".join(_m(3, _state(i, 0)) for i in range(2)) + b"\x1a\x40"]
    path = tmp_path / "track.tfrecord"
    write_records(path, [_scenario_bytes(tracks=tracks, num_steps=2)])
    with pytest.raises(CorruptFileError, match=r"field tracks\[0\]"):
        list(read_womd_file(path))


def test_states_count_must_match_timestamps(tmp_path):
    tracks = [_v(1, 7) + _v(2, 1) + _m(3, _state(0, 0))]
    path = tmp_path / "steps.tfrecord"
    write_records(path, [_scenario_bytes(tracks=tracks)])
    with pytest.raises(InvalidValueError, match="track 7 has 1 states but the scenario has 3"):
        list(read_womd_file(path))


def test_empty_record_has_no_scenario_id(tmp_path):
    path = tmp_path / "empty.tfrecord"
    write_records(path, [b""])
    with pytest.raises(MissingFieldError, match="scenario_id"):
        list(read_womd_file(path))


# ----------------------------------------------------------------------------- the real file


def test_real_scenario_header(scenario, womd_path):
    sc = scenario
    assert sc.scenario_id == "637f20cafde22ff8"
    assert sc.dataset_name == "waymo" and sc.source == str(womd_path)
    assert sc.num_steps == 91 and sc.current_index == 10
    assert sc.timestamps_s[0] == 0.0 and abs(sc.dt_s - 0.1) < 1e-3
    assert sc.tracks.num_tracks == 83 and sc.map_features.num_features == 301
    assert sc.tracks_to_predict.tolist() == [72, 43, 42]
    assert sc.sdc_index == 82


def test_real_tracks(scenario):
    tr = scenario.tracks
    assert tr.track_id[0] == "1580" and tr.track_id[82] == "2406"
    kinds, counts = np.unique(tr.object_type, return_counts=True)
    assert dict(zip(kinds.tolist(), counts.tolist())) == {1: 70, 2: 10, 3: 3}
    assert int(tr.valid.sum()) == 4596
    sdc = scenario.sdc_index
    assert tr.valid[sdc, 10]
    np.testing.assert_array_equal(
        tr.position_m[sdc, 10], [-7785.916487577568, -6683.40586769982, -184.02590608393797]
    )
    assert tr.heading_rad[sdc, 10] == pytest.approx(-1.5457614660263062, abs=0)
    assert tr.position_m[0, 10, :2].tolist() == [-7792.00341796875, -6685.171875]
    assert tr.size_m[0, 10, 0] == np.float32(4.776679039001465)
    for name in ("position_m", "heading_rad", "velocity_mps", "size_m"):
        assert not getattr(tr, name)[~tr.valid].any(), name


def test_real_map_features(scenario):
    mf = scenario.map_features
    assert mf.counts_by_type() == {
        "LANE_SURFACE_STREET": 198,
        "LANE_BIKE_LANE": 1,
        "ROAD_LINE_BROKEN_SINGLE_WHITE": 24,
        "ROAD_LINE_SOLID_SINGLE_WHITE": 18,
        "ROAD_LINE_SOLID_SINGLE_YELLOW": 17,
        "ROAD_EDGE_BOUNDARY": 15,
        "ROAD_EDGE_MEDIAN": 13,
        "STOP_SIGN": 8,
        "CROSSWALK": 4,
        "SPEED_BUMP": 3,
    }
    # 19636 MapPoints on the wire + one closing point per crosswalk / speed bump polygon.
    assert mf.points_m.shape == (19636 + 4 + 3, 3)
    lengths = np.diff(mf.offsets)
    assert (lengths[mf.feature_type == MapFeatureType.STOP_SIGN] == 1).all()
    polygons = np.isin(mf.feature_type, [MapFeatureType.CROSSWALK, MapFeatureType.SPEED_BUMP])
    for m in np.flatnonzero(polygons):
        poly = mf.polyline(m)
        np.testing.assert_array_equal(poly[0], poly[-1])
    assert np.isfinite(mf.points_m).all()


def test_real_dynamic_map_states(scenario):
    dyn = scenario.dynamic_map_states
    assert dyn.lane_id == ("431", "432", "443", "445", "446", "447", "448", "449", "450", "455", "456", "457")
    assert dyn.state.shape == (12, 91)
    codes, counts = np.unique(dyn.state[dyn.lane_id.index("443")], return_counts=True)
    assert dict(zip(codes.tolist(), counts.tolist())) == {0: 10, 4: 81}
    assert (dyn.stop_point_m != 0).all()


def test_real_file_decodes_fast(womd_path):
    """Whole file (CRC + decode) well under the 0.5 s target (measured ~65 ms)."""
    list(read_womd_file(womd_path))
    best = min(_timed(lambda: list(read_womd_file(womd_path))) for _ in range(3))
    assert best < 0.5, f"decoding took {best:.3f} s"


# ----------------------------------------------------------------------------- the source


@pytest.mark.parametrize(
    "name, ok",
    [
        ("a.tfrecord", True),
        ("training.tfrecord-00000-of-01000", True),
        ("x.tfrecords", True),
        ("a.tfrecord.gz", False),
        ("sd_waymo.pkl", False),
        ("tfrecord", False),
    ],
)
def test_tfrecord_names(name, ok):
    assert is_tfrecord_name(name) is ok


def test_source_reads_files_and_directories(womd_path, tmp_path, shared_data):
    assert WOMDSource.name == "womd"
    assert WOMDSource.can_read(str(womd_path))
    assert WOMDSource.can_read(str(womd_path.parent))
    assert not WOMDSource.can_read(str(shared_data / "av2"))
    assert not WOMDSource.can_read(str(tmp_path / "missing.tfrecord"))
    assert not WOMDSource.can_read("synthetic:urban")
    write_records(tmp_path / "b.tfrecord-00001-of-00002", [_scenario_bytes(sid="b")])
    two = [_scenario_bytes(sid="a1"), _scenario_bytes(sid="a2")]
    write_records(tmp_path / "a.tfrecord-00000-of-00002", two)
    (tmp_path / "notes.txt").write_text("not a record file")
    items = WOMDSource.list_items(str(tmp_path))
    assert [Path(i).name for i in items] == ["a.tfrecord-00000-of-00002", "b.tfrecord-00001-of-00002"]
    assert [s.scenario_id for i in items for s in WOMDSource.read_item(i)] == ["a1", "a2", "b"]
    assert WOMDSource.list_items(str(womd_path)) == [str(womd_path)]


def test_source_is_registered():
    from apekit.data import sources

    assert sources._SOURCES.get("womd") is WOMDSource
