"""A short deterministic slice of the fuzz campaign (``benchmarks/fuzz.py``), and its parts.

The slice draws 4 cases per format from a fixed seed, runs each in a limited child process as
a user's pipeline would (read, build with ``unitraj-mtr``, assemble batches, check finite) and
checks ``apekit data inspect --deep`` on each. It fails on any untyped error, MemoryError,
timeout, signal or non-finite batch, and on any CLI verdict other than ok.
"""

from __future__ import annotations

import json
import struct

import pytest

from apekit.data.readers.womd import protowire as pw
from apekit.data.readers.womd.tfrecord import iter_records
from apekit.testing.fuzz import BAD_OUTCOMES, FORMATS, Case, Runner
from apekit.testing.fuzz import mutate, structured
from apekit.testing.fuzz.campaign import outcome_table, run_campaign
from apekit.testing.fuzz.cases import Corpus, materialize
from apekit.testing.fuzz.strategies import draw_cases

SLICE_SEED = 20240
PER_FORMAT = 4


@pytest.fixture(scope="module")
def corpus(shared_data):
    return Corpus(shared_data)


def test_fuzz_slice(corpus):
    with Runner(timeout_s=20.0, memory_bytes=2 << 30, cli=True) as runner:
        records = run_campaign(PER_FORMAT * len(FORMATS), SLICE_SEED, corpus=corpus, runner=runner)
    assert len(records) == PER_FORMAT * len(FORMATS)
    bad = [r for r in records if r.result.outcome in BAD_OUTCOMES or r.result.cli != "ok"]
    detail = "\n".join(
        f"{r.result.outcome} {r.result.error_type} at {r.result.where} cli={r.result.cli!r}\n"
        f"  replay: python benchmarks/fuzz.py --replay '{r.case.to_json()}'\n  {r.result.message[:200]}"
        for r in bad
    )
    assert not bad, outcome_table(records) + "\n" + detail
    # Every format is exercised, and not only by files refused at the first byte.
    assert {r.case.format for r in records} == set(FORMATS)
    assert any(r.result.outcome == "ok" for r in records)


def test_draws_are_deterministic(corpus):
    for fmt in ("womd-proto", "scenarionet-dict"):
        a = [c.to_json() for c in draw_cases(fmt, corpus, 5, 7)]
        b = [c.to_json() for c in draw_cases(fmt, corpus, 5, 7)]
        assert a == b and len(a) == 5


def test_case_json_round_trip():
    case = Case("womd-proto", "x.tfrecord", (("pb", 3, 4, "varint", 2**70), ("flip", ("h", 5), 1)))
    again = Case.from_json(case.to_json())
    assert again == case and json.loads(case.to_json())["ops"][1] == ["flip", ["h", 5], 1]


def test_byte_ops():
    buf = bytes(range(10))
    assert mutate.apply_bytes_ops(buf, [("flip", 1, 0)]) == bytes([0, 0]) + buf[2:]
    assert mutate.apply_bytes_ops(buf, [("trunc", 4)]) == buf[:4]
    assert mutate.apply_bytes_ops(buf, [("insert", 2, "ffee")]) == buf[:2] + b"\xff\xee" + buf[2:]
    assert mutate.apply_bytes_ops(buf, [("zero", 8, 100)]) == buf[:8] + b"\x00\x00"
    assert mutate.apply_bytes_ops(buf, [("int", 0, 4, 2**32 - 1)]) == b"\xff" * 4 + buf[4:]
    hot = lambda: [(6, 2)]  # noqa: E731
    assert mutate.apply_bytes_ops(buf, [("int", ("h", 9), 0, 0xABCD)], hot) == buf[:6] + b"\xcd\xab" + buf[8:]
    assert mutate.apply_bytes_ops(buf, [("dup", 0, 2, 10)]) == buf + buf[:2]


def test_frame_is_a_valid_tfrecord(tmp_path):
    path = tmp_path / "a.tfrecord"
    path.write_bytes(mutate.frame([b"one", b"", b"three"]))
    assert list(iter_records(path)) == [b"one", b"", b"three"]
    assert mutate.split_frames(path.read_bytes()) == [(0, 3), (19, 0), (35, 5)]


def test_proto_edits_keep_enclosing_lengths_consistent():
    f = pw.encode_field
    inner = f(1, pw.VARINT, 5) + f(2, pw.FIXED64, struct.pack("<d", 1.5))
    msg = f(5, pw.LEN, b"id") + f(2, pw.LEN, f(3, pw.LEN, inner)) + f(6, pw.VARINT, 1)
    index = mutate.proto_index(msg)
    key = index.group_keys.index("2/3/1:0")
    out = mutate.proto_edit(msg, index, ("pb", key, 0, "varint", 2**40))
    outer = pw.parse_message(out)
    mid = pw.parse_message(outer[2][0])
    assert pw.parse_message(mid[3][0])[1] == [2**40] and outer[6] == [1]
    out = mutate.proto_edit(msg, index, ("pb", key, 0, "delete", 0))
    assert 1 not in pw.parse_message(pw.parse_message(pw.parse_message(out)[2][0])[3][0])
    raw = mutate.proto_edit(msg, index, ("pb", index.group_keys.index("2"), 0, "len_raw", 2**40))
    with pytest.raises(pw.WireError):
        pw.parse_message(raw)


def test_materialize_writes_copies_only(corpus, tmp_path, shared_data):
    before = {p: p.stat().st_mtime_ns for p in shared_data.rglob("*") if p.is_file()}
    for fmt in FORMATS:
        (case,) = draw_cases(fmt, corpus, 1, 3)
        work = tmp_path / fmt
        work.mkdir()
        path = materialize(case, corpus, work)
        assert path.startswith(str(work))
    after = {p: p.stat().st_mtime_ns for p in shared_data.rglob("*") if p.is_file()}
    assert before == after


def test_scenario_edit_paths_reach_the_dict(corpus):
    base = next(iter(corpus.scenarionet))
    d = corpus.scenario_dict(base)
    fam = structured.SCENARIO_PATHS.index(("T", "state", "position"))
    edited, protocol = structured.edit_scenario(d, [("poke", (fam, 0), 0, "1e39"), ("pickle", 2)])
    first = next(iter(edited["tracks"]))
    assert edited["tracks"][first]["state"]["position"].reshape(-1)[0] == 1e39 and protocol == 2
    assert d["tracks"][first]["state"]["position"].reshape(-1)[0] != 1e39  # the cached original is untouched
