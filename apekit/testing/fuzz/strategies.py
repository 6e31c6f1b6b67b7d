"""``hypothesis`` strategies drawing fuzz cases per format, and a seeded batch drawer.

:func:`case_strategy` gives the strategy of one format (a base file and 1-3 edits, see
:mod:`.mutate` and :mod:`.structured` for what each edit does); :func:`draw_cases` draws ``n``
cases deterministically from a seed (hypothesis's generation phase only, no database), which
is how ``benchmarks/fuzz.py`` and the test-suite slice get reproducible campaigns.
"""

from __future__ import annotations

from typing import List

from hypothesis import HealthCheck, Phase, Verbosity, given, seed, settings
from hypothesis import strategies as st

from apekit.testing.fuzz.cases import FORMATS, Case, Corpus
from apekit.testing.fuzz.structured import (
    AV2_COLUMNS,
    AV2_VALUES,
    INDEX_KEY_KINDS,
    JSON_VALUES,
    SCENARIO_PATHS,
    VALUES,
)

#: Values written into length and integer fields.
HUGE = (0, 1, 0x7F, 0x80, 0xFF, 2**15, 2**16 - 1, 2**31 - 1, 2**31, 2**32 - 1, 2**40, 2**62,
        2**63 - 1, 2**63, 2**64 - 1)
NUMERIC_KINDS = ("nan", "inf", "-inf", "1e39", "-1e39", "1e20", "1e308", "tiny", "zero", "minus_one",
                 "int_2_63", "int_1e30")

_any_int = st.integers(0, 2**31)
_pos = st.one_of(_any_int, st.tuples(st.just("h"), _any_int))
_hot = st.tuples(st.just("h"), _any_int)


#: Opcode bytes a pickle op may be replaced with (NONE, EMPTY_TUPLE, TUPLE1, BUILD, REDUCE,
#: STOP, NEWTRUE, BININT1, EMPTY_DICT, APPENDS, SETITEMS, POP, MARK).
PICKLE_OPCODES = tuple(b"N)\x85bR.\x88K}eu0(")


def pickle_op() -> st.SearchStrategy:
    """Pickle-aware byte ops: an integer argument set to an edge value (a dtype state's flags,
    an array shape), or an opcode replaced."""
    return st.one_of(
        st.tuples(st.just("int"), st.tuples(st.just("i"), _any_int), st.just(0),
                  st.sampled_from((0, 1, 3, 0x7F, 0xFF, 2**15, 2**31 - 1, 2**32 - 1))),
        st.tuples(st.just("set"), st.tuples(st.just("o"), _any_int), st.sampled_from(PICKLE_OPCODES)),
    )


def byte_op() -> st.SearchStrategy:
    """One generic byte op (see :mod:`.mutate`), half the time at a structural position."""
    flip = st.tuples(st.just("flip"), _pos, st.integers(0, 7))
    put = st.tuples(st.just("set"), _pos, st.integers(0, 255))
    huge = st.tuples(st.just("int"), _hot, st.sampled_from((0, 0, 1, 2, 4, 8)), st.sampled_from(HUGE))
    return st.one_of(
        flip, flip, flip, put, put, huge,
        st.tuples(st.just("trunc"), _pos),
        st.tuples(st.just("insert"), _pos, st.binary(min_size=1, max_size=16).map(bytes.hex)),
        st.tuples(st.just("delete"), _pos, st.integers(1, 64)),
        st.tuples(st.just("zero"), _pos, st.integers(1, 4096)),
        st.tuples(st.just("int"), _hot, st.sampled_from((0, 0, 1, 2, 4, 8)), st.sampled_from(HUGE)),
        st.tuples(st.just("dup"), _pos, st.integers(1, 256), _any_int),
    )


def _ops(op: st.SearchStrategy, max_size: int = 3) -> st.SearchStrategy:
    return st.lists(op, min_size=1, max_size=max_size).map(tuple)


def _scenario_edit() -> st.SearchStrategy:
    path = st.tuples(st.integers(0, len(SCENARIO_PATHS) - 1), st.integers(0, 10_000))
    return st.one_of(
        st.tuples(st.just("set"), path, st.sampled_from(sorted(VALUES))),
        st.tuples(st.just("del"), path),
        st.tuples(st.just("poke"), path, _any_int, st.sampled_from(NUMERIC_KINDS)),
        st.tuples(st.just("shape"), path, st.sampled_from(
            ("transpose", "flatten", "add_axis", "drop_last", "repeat1000", "empty", "scalar"))),
        st.tuples(st.just("dtype"), path, st.sampled_from(
            ("int8", "float16", "complex128", "bool", "object", "<U4", "uint64"))),
        st.tuples(st.just("ts"), st.sampled_from(("reverse", "x1000", "x0.001", "const", "nan", "huge"))),
        st.tuples(st.just("pickle"), st.sampled_from((2, 3, 4, 5))),
    )


def _index_edit() -> st.SearchStrategy:
    return st.one_of(
        st.tuples(st.just("ix_key"), _any_int, st.sampled_from(INDEX_KEY_KINDS)),
        st.tuples(st.just("ix_value"), _any_int, st.sampled_from(sorted(VALUES))),
        st.tuples(st.just("ix_whole"), st.sampled_from(sorted(VALUES))),
        st.one_of(byte_op(), pickle_op(), pickle_op()).map(lambda op: ("ix_bytes",) + tuple(op)),
    )


def _frame_op() -> st.SearchStrategy:
    length = st.one_of(st.sampled_from(HUGE), st.integers(0, 2**64 - 1), st.integers(0, 2**21))
    fixed = st.tuples(st.just("tf_len"), st.integers(0, 1), length, st.just(True))
    return st.one_of(
        fixed, fixed,
        st.tuples(st.just("tf_len"), st.integers(0, 1), length, st.just(False)),
        st.tuples(st.just("tf_append"), st.sampled_from(("rand", "empty", "dup", "header")),
                  st.one_of(st.sampled_from(HUGE), st.integers(0, 4096)), _any_int),
        st.tuples(st.just("tf_keepcrc"), st.just(0), _any_int),
        byte_op(),
    )


def _proto_edit() -> st.SearchStrategy:
    g, i = _any_int, _any_int
    huge_varint = st.one_of(st.sampled_from(HUGE), st.sampled_from((2**64, 2**70 - 1, 2**100)),
                            st.integers(0, 2**64 - 1))
    floats = st.sampled_from(("nan", "inf", "-inf", "1e39", "-1e39", "1e300", "1e20", "-0.0", "5e-324", "0"))
    return st.one_of(
        st.tuples(st.just("pb"), g, i, st.just("varint"), huge_varint),
        st.tuples(st.just("pb"), g, i, st.just("fixed64"), floats),
        st.tuples(st.just("pb"), g, i, st.just("fixed32"), floats),
        st.tuples(st.just("pb"), g, i, st.just("delete"), st.just(0)),
        st.tuples(st.just("pb"), g, i, st.just("dup"), st.just(0)),
        st.tuples(st.just("pb"), g, i, st.just("bytes"), st.tuples(st.integers(0, 64), _any_int)),
        st.tuples(st.just("pb"), g, i, st.just("len_raw"), huge_varint),
        st.tuples(st.just("pb"), g, i, st.just("retag"), st.integers(0, 7)),
        st.tuples(st.just("pb"), g, i, st.just("number"), st.sampled_from((1, 2, 3, 5, 8, 11, 99, 2**29 - 1))),
        st.tuples(st.just("pb"), g, i, st.just("cut"), st.integers(1, 16)),
    )


def _table_edit() -> st.SearchStrategy:
    col = st.integers(0, len(AV2_COLUMNS) - 1)
    rows = st.one_of(st.tuples(st.just("one"), _any_int), st.tuples(st.just("all")),
                     st.tuples(st.just("track"), _any_int))
    return st.one_of(
        st.tuples(st.just("col"), col, rows, st.sampled_from(sorted(AV2_VALUES))),
        st.tuples(st.just("drop"), col),
        st.tuples(st.just("cast"), col, st.sampled_from(("string", "float", "int", "bool"))),
        st.tuples(st.just("rows"), st.sampled_from(("empty", "dup", "shuffle", "reverse", "head")), _any_int),
        st.tuples(st.just("times"), st.sampled_from(("swap", "x1000", "equal"))),
    )


def _json_edit() -> st.SearchStrategy:
    return st.one_of(
        st.tuples(st.just("js_set"), _any_int, _any_int, st.sampled_from(sorted(JSON_VALUES))),
        st.tuples(st.just("js_del"), _any_int, _any_int),
        st.tuples(st.just("js_top"), st.integers(0, 2), st.sampled_from(sorted(JSON_VALUES) + ["missing"])),
        byte_op(),
    )


def case_strategy(fmt: str, corpus: Corpus) -> st.SearchStrategy:
    """Cases of one format."""
    bases = st.sampled_from(corpus.bases(fmt))
    ops = {
        "scenarionet-pickle": _ops(st.one_of(byte_op(), pickle_op()), 2),
        "scenarionet-dict": _ops(_scenario_edit()),
        "scenarionet-index": _ops(_index_edit()),
        "womd-tfrecord": _ops(_frame_op(), 2),
        "womd-proto": st.one_of(_ops(_proto_edit(), 2), _ops(byte_op(), 2)),
        "av2-parquet": _ops(byte_op(), 2),
        "av2-table": _ops(_table_edit()),
        "av2-json": _ops(_json_edit()),
    }[fmt]
    return st.builds(lambda b, o: Case(fmt, b, o), bases, ops)


def draw_cases(fmt: str, corpus: Corpus, n: int, seed_value: int) -> List[Case]:
    """``n`` cases of ``fmt`` drawn deterministically from ``seed_value``."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown fuzz format {fmt!r}")
    out: List[Case] = []
    if n <= 0:
        return out

    @settings(max_examples=n, phases=[Phase.generate], database=None, deadline=None,
              suppress_health_check=list(HealthCheck), verbosity=Verbosity.quiet)
    @seed(seed_value)
    @given(case_strategy(fmt, corpus))
    def collect(case: Case) -> None:
        out.append(case)

    collect()
    return out[:n]
