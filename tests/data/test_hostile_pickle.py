"""Hostile pickles: every reproducer is built here from pickle opcodes (no binary file is
committed). Regression tests for issue 9, root cause 1 (memory corruption and allocations
reached through the allow-listed numpy and builtin globals)."""

from __future__ import annotations

import pickle
import struct
import subprocess
import sys
import time
from collections import defaultdict

import numpy as np
import pytest

from apekit.data.safe_pickle import ALLOWED_GLOBALS, loads_pickle_safely
from apekit.errors import CorruptFileError, DataError, UnsafePickleError

# ----------------------------------------------------------------------------- opcode builders


def _text(s: str) -> bytes:
    """SHORT_BINUNICODE (or BINUNICODE when long)."""
    b = s.encode()
    return (b"\x8c" + bytes([len(b)]) if len(b) < 256 else b"X" + struct.pack("<I", len(b))) + b


def _int(n: int) -> bytes:
    """BININT (4-byte signed) or LONG1 for anything wider."""
    if -(2**31) <= n < 2**31:
        return b"J" + struct.pack("<i", n)
    raw = n.to_bytes((n.bit_length() + 8) // 8, "little", signed=True)
    return b"\x8a" + bytes([len(raw)]) + raw


def _bytes(b: bytes) -> bytes:
    return b"B" + struct.pack("<I", len(b)) + b  # BINBYTES


def _global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


NONE, FALSE, TRUE = b"N", b"\x89", b"\x88"


def _tuple(*items: bytes) -> bytes:
    return b"(" + b"".join(items) + b"t"


def _pickle(body: bytes) -> bytes:
    return b"\x80\x04" + body + b"."


def _dtype(name: str = "f8", state: bytes | None = None) -> bytes:
    """``numpy.dtype(name, False, True)`` then BUILD with ``state`` (numpy's own by default)."""
    if state is None:
        state = _tuple(_int(3), _text("<"), NONE, NONE, NONE, _int(-1), _int(-1), _int(0))
    return _global("numpy", "dtype") + _tuple(_text(name), FALSE, TRUE) + b"R" + state + b"b"


def _array(shape: tuple, data: bytes, dtype: bytes | None = None) -> bytes:
    """``_reconstruct(ndarray, (0,), b'b')`` then BUILD ``(1, shape, dtype, False, data)``."""
    head = _global("numpy.core.multiarray", "_reconstruct") + _tuple(
        _global("numpy", "ndarray"), _tuple(_int(0)), _bytes(b"b")
    ) + b"R"
    state = _tuple(_int(1), _tuple(*map(_int, shape)), dtype or _dtype(), FALSE, _bytes(data))
    return head + state + b"b"


def _corrupt(data: bytes, *words: str) -> CorruptFileError:
    with pytest.raises(CorruptFileError) as exc:
        loads_pickle_safely(data, source="crafted.pkl")
    for w in ("crafted.pkl", *words):
        assert w in str(exc.value), f"{w!r} not in {exc.value}"
    return exc.value


# ----------------------------------------------------------------------------- dtype state


def test_reproducers_are_what_numpy_itself_reads():
    """The builders make real numpy pickles: the trusted loader agrees on the benign ones."""
    np.testing.assert_array_equal(pickle.loads(_pickle(_array((2,), struct.pack("<2d", 1.5, -2)))), [1.5, -2.0])
    assert loads_pickle_safely(_pickle(_dtype("f8"))) == np.dtype("<f8")
    np.testing.assert_array_equal(loads_pickle_safely(_pickle(_array((2,), struct.pack("<2d", 1.5, -2)))), [1.5, -2])


_SEGFAULT_STATE = _tuple(_int(3), _text("<"), NONE, _int(-1), _int(-1), _int(0))


def test_dtype_state_that_crashes_numpy_is_refused_without_reaching_numpy():
    """``(3, '<', None, -1, -1, 0)`` as a dtype's BUILD state segfaults numpy's
    ``dtype.__setstate__`` (reached by a one-byte change of a dataset_summary.pkl). Run in a child
    so that a regression shows as a failed test, not a crashed test run."""
    data = _pickle(_dtype("f8", _SEGFAULT_STATE))
    code = (
        "import sys\n"
        "from apekit.data.safe_pickle import loads_pickle_safely\n"
        "from apekit.errors import CorruptFileError\n"
        "try:\n"
        f"    loads_pickle_safely({data!r}, source='summary.pkl')\n"
        "except CorruptFileError as e:\n"
        "    print('typed', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"child died with {out.returncode}: {out.stderr[-500:]}"
    assert out.stdout.startswith("typed") and "summary.pkl" in out.stdout


def test_dtype_flags_from_the_file_are_never_used():
    """Flags 255 gave a corrupt dtype (then an untyped SystemError): alignment and flags are
    derived from the kind, only the byte order is taken from the state."""
    state = _tuple(_int(3), _text("<"), NONE, NONE, NONE, _int(-1), _int(-1), _int(255))
    out = loads_pickle_safely(_pickle(_dtype("f8", state)))
    assert out == np.dtype("<f8") and out.flags == np.dtype("f8").flags and out.names is None
    arr = loads_pickle_safely(_pickle(_array((1,), struct.pack("<d", 3.0), _dtype("f8", state))))
    assert arr.dtype.flags == np.dtype("f8").flags and arr[0] == 3.0


def test_big_endian_dtype_is_rebuilt_from_the_byte_order():
    state = _tuple(_int(3), _text(">"), NONE, NONE, NONE, _int(-1), _int(-1), _int(0))
    assert loads_pickle_safely(_pickle(_dtype("i4", state))) == np.dtype(">i4")


@pytest.mark.parametrize(
    "state, word",
    [
        (_tuple(_int(4), _text("<"), NONE, NONE, NONE, _int(-1), _int(-1), _int(0), NONE), "version-3"),
        (_tuple(_int(3), _text("<"), NONE, NONE, NONE, _int(-1), _int(-1)), "version-3"),
        (_tuple(_int(3), _text("!"), NONE, NONE, NONE, _int(-1), _int(-1), _int(0)), "byte order"),
        (_tuple(_int(3), _text("<"), _tuple(_int(1)), NONE, NONE, _int(-1), _int(-1), _int(0)), "structure"),
        (_tuple(_int(3), _text("<"), NONE, _tuple(_text("a")), NONE, _int(-1), _int(-1), _int(0)), "structure"),
        (_tuple(_int(3), _text("<"), NONE, NONE, NONE, _int(4), _int(-1), _int(0)), "item size"),
        (_tuple(_int(3), _text("<"), NONE, NONE, NONE, _int(-1), _text("x"), _int(0)), "non-integer"),
        (_int(3), "version-3"),
    ],
)
def test_malformed_dtype_states_are_refused(state, word):
    _corrupt(_pickle(_dtype("f8", state)), word)


@pytest.mark.parametrize("name", ["V16", "f8,i4", "(2,)f8", "M8", "m8[s]", "U0", "i3", "O16", "U99999999", "float64"])
def test_only_plain_dtype_names_are_built(name):
    _corrupt(_pickle(_dtype(name)), "dtype")


def _flexible_state(itemsize: int) -> bytes:
    return _tuple(_int(3), _text("|"), NONE, NONE, NONE, _int(itemsize), _int(1), _int(8))


@pytest.mark.parametrize("kind,width", [("S", 1), ("U", 4)])
def test_flexible_dtypes_are_one_to_the_bound_per_element(kind, width):
    """``S``/``U`` of 1 .. _MAX_FLEXIBLE elements are built (with numpy's own state), 0 and
    one past the bound are refused naming the bound (the edges, where an off-by-one hides)."""
    from apekit.data.safe_pickle import _MAX_FLEXIBLE

    for n in (1, _MAX_FLEXIBLE):
        got = loads_pickle_safely(_pickle(_dtype(f"{kind}{n}", _flexible_state(width * n))))
        assert got == np.dtype(f"{kind}{n}") and got.itemsize == width * n
    for n in (0, _MAX_FLEXIBLE + 1):
        _corrupt(_pickle(_dtype(f"{kind}{n}", _flexible_state(width * n))), "per element")


def test_dtype_called_with_other_arguments_is_refused():
    body = _global("numpy", "dtype") + _tuple(_text("f8"), TRUE, TRUE) + b"R"
    _corrupt(_pickle(body), "numpy.dtype")


# ----------------------------------------------------------------------------- array state


@pytest.mark.parametrize(
    "shape, nbytes, word",
    [
        ((10**6,), 8, "bytes of data"),  # shape x itemsize != len(data)
        ((2,), 24, "bytes of data"),
        ((2**40, 2**40), 8, "bytes of data"),
        ((0, 2**40), 0, "too large"),
        ((-1,), 8, "dimension"),
        ((2**62,), 8, "dimension"),
        ((1,) * 33, 8, "32 dimensions"),
    ],
)
def test_array_state_is_checked_before_numpy_sees_it(shape, nbytes, word):
    _corrupt(_pickle(_array(shape, b"\0" * nbytes)), word)


def test_array_state_must_be_numpys_form():
    head = _global("numpy._core.multiarray", "_reconstruct") + _tuple(
        _global("numpy", "ndarray"), _tuple(_int(0)), _bytes(b"b")) + b"R"
    for state, word in (
        (_tuple(_int(2), _tuple(_int(1)), _dtype(), FALSE, _bytes(b"\0" * 8)), "form"),
        (_tuple(_int(1), _tuple(_int(1)), _text("f8"), FALSE, _bytes(b"\0" * 8)), "expected a dtype"),
        (_tuple(_int(1), _tuple(_int(1)), _dtype(), _int(7), _bytes(b"\0" * 8)), "is_fortran"),
        (_tuple(_int(1), _tuple(_int(1)), _dtype(), FALSE, _text("\0" * 8)), "not bytes"),
        (_tuple(_int(1), _tuple(_int(2)), _dtype("O8", _tuple(_int(3), _text("|"), NONE, NONE, NONE, _int(-1),
                                                               _int(-1), _int(63))), FALSE, b"]" + _int(1) + b"a"),
         "object array"),
    ):
        _corrupt(_pickle(head + state + b"b"), word)


def test_reconstruct_never_allocates_from_the_pickle():
    """``_reconstruct(ndarray, (10**12,), ...)`` and calling ``numpy.ndarray`` itself (REDUCE
    or NEWOBJ) would allocate from a number in the file."""
    body = _global("numpy.core.multiarray", "_reconstruct") + _tuple(
        _global("numpy", "ndarray"), _tuple(_int(10**12)), _bytes(b"b")) + b"R"
    _corrupt(_pickle(body), "_reconstruct")
    t0 = time.perf_counter()
    _corrupt(_pickle(_global("numpy", "ndarray") + _tuple(_tuple(_int(10**12))) + b"R"))
    _corrupt(_pickle(_global("numpy", "ndarray") + _tuple(_tuple(_int(10**12))) + b"\x81"))  # NEWOBJ
    assert time.perf_counter() - t0 < 5


def test_frombuffer_and_scalar_check_lengths():
    fb = _global("numpy.core.numeric", "_frombuffer")
    ok = fb + _tuple(_bytes(struct.pack("<2d", 1, 2)), _dtype(), _tuple(_int(2)), _text("C")) + b"R"
    np.testing.assert_array_equal(loads_pickle_safely(_pickle(ok)), [1.0, 2.0])
    _corrupt(_pickle(fb + _tuple(_bytes(b"\0" * 8), _dtype(), _tuple(_int(10**6)), _text("C")) + b"R"), "bytes of data")
    _corrupt(_pickle(fb + _tuple(_bytes(b"\0" * 8), _dtype(), _tuple(_int(1)), _text("K")) + b"R"), "_frombuffer")
    sc = _global("numpy._core.multiarray", "scalar")
    assert loads_pickle_safely(_pickle(sc + _tuple(_dtype(), _bytes(struct.pack("<d", 2.5))) + b"R")) == 2.5
    _corrupt(_pickle(sc + _tuple(_dtype(), _bytes(b"\0" * 3)) + b"R"), "bytes of data")


def test_build_on_allowed_callables_and_markers_is_refused():
    for target in (_global("numpy", "ndarray"), _global("numpy", "dtype"), _global("_codecs", "encode"),
                   _global("numpy.core.multiarray", "scalar"), _global("builtins", "int")):
        with pytest.raises(DataError):
            loads_pickle_safely(_pickle(target + b"}" + _text("__defaults__") + _tuple(_text("x")) + b"sb"))
    # BUILD on a numpy scalar (numpy scalars have a __setstate__) never reaches numpy
    sc = _global("numpy.core.multiarray", "scalar") + _tuple(_dtype(), _bytes(struct.pack("<d", 1))) + b"R"
    _corrupt(_pickle(sc + _tuple(_int(1)) + b"b"), "BUILD")


# ----------------------------------------------------------------------------- other globals


@pytest.mark.parametrize(
    "module, name",
    [("numpy", "save"), ("numpy", "load"), ("numpy", "fromfile"), ("numpy.core.multiarray", "fromstring"),
     ("numpy._core.multiarray", "_reconstructor"), ("numpy.lib.format", "read_array"), ("numpy", "frombuffer"),
     ("numpy.core.numeric", "ones"), ("builtins", "getattr"), ("builtins", "type"), ("copyreg", "_reconstructor")],
)
def test_numpy_and_other_globals_not_on_the_list_are_refused_by_name(module, name):
    data = _pickle(_global(module, name) + _tuple(_text("/tmp/x"), _int(1)) + b"R")
    with pytest.raises(UnsafePickleError) as exc:
        loads_pickle_safely(data, source="evil.pkl")
    assert f"{module}.{name}" in str(exc.value) and "evil.pkl" in str(exc.value)
    assert exc.value.field == f"{module}.{name}"


@pytest.mark.parametrize(
    "call",
    [
        _global("builtins", "bytes") + _tuple(_int(10**12)),
        _global("builtins", "bytearray") + _tuple(_int(10**12)),
        _global("builtins", "bytes") + _tuple(_text("x"), _text("rot13")),
        _global("builtins", "str") + _tuple(b"]" + _int(1) + b"a"),  # str(container): repr blow-up
        _global("_codecs", "encode") + _tuple(_text("x"), _text("hex")),
        _global("_codecs", "encode") + _tuple(_int(5), _text("latin1")),
    ],
)
def test_builtins_never_allocate_from_a_count_or_run_a_codec(call):
    t0 = time.perf_counter()
    _corrupt(_pickle(call + b"R"))
    assert time.perf_counter() - t0 < 5


def test_builtin_wrappers_keep_what_pickles_need():
    assert loads_pickle_safely(_pickle(_global("builtins", "bytes") + _tuple() + b"R")) == b""
    latin = _global("builtins", "bytearray") + _tuple(_text("ab"), _text("latin-1")) + b"R"
    assert loads_pickle_safely(_pickle(latin)) == bytearray(b"ab")
    assert loads_pickle_safely(_pickle(_global("__builtin__", "str") + _tuple(_int(5)) + b"R")) == "5"
    assert ("numpy", "save") not in ALLOWED_GLOBALS


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_round_trip_equals_plain_pickle(protocol):
    obj = {
        "f4": np.arange(6, dtype=np.float32).reshape(2, 3),
        "f8_fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "be": np.arange(3, dtype=">i4"),
        "u": np.array(["ab", "c"]),
        "s": np.array([b"x", b"yz"]),
        "b": np.array([True, False]),
        "o": np.array(["LANE_STATE_GO", None, np.arange(2)], dtype=object),
        "empty": np.zeros((0, 3)),
        "scalars": (np.float32(1.5), np.int64(-3), np.bool_(True)),
        "dtype": np.dtype("f4"),
        "summary": defaultdict(int, {"VEHICLE": 2}),
        "misc": [b"", bytearray(b"\x00\xff"), {1, 2}, frozenset({"a"}), 1 + 2j, None],
    }
    obj["shared"] = obj["f4"]
    data = pickle.dumps(obj, protocol=protocol)
    ours, ref = loads_pickle_safely(data), pickle.loads(data)
    assert ours.keys() == ref.keys()
    for key in ref:
        a, b = ours[key], ref[key]
        if isinstance(b, np.ndarray):
            assert type(a) is np.ndarray and a.dtype == b.dtype and a.shape == b.shape
            assert a.flags.f_contiguous == b.flags.f_contiguous and a.flags.writeable == b.flags.writeable
            if b.dtype != object:
                np.testing.assert_array_equal(a, b)
        elif key == "scalars":
            assert [type(x) for x in a] == [type(x) for x in b] and a == b
        else:
            assert type(a) is type(b) and a == b, key
    assert ours["shared"] is ours["f4"]
    assert ours["summary"].default_factory is int
    np.testing.assert_array_equal(ours["o"][2], [0, 1])


def test_placeholders_in_sets_and_keys_are_refused():
    arr = _array((1,), struct.pack("<d", 1.0))
    _corrupt(_pickle(b"\x8f(" + arr + b"\x90"), "")  # EMPTY_SET, MARK, array, ADDITEMS
    _corrupt(_pickle(b"}" + arr + _int(1) + b"s"), "dict key")
    pair = _array((2,), struct.pack("<2d", 1.0, 2.0))  # no truth value: refused by identity, not by ==
    _corrupt(_pickle(b"}" + pair + _int(1) + b"s"), "dict key")


def test_the_dtypes_and_shapes_real_files_hold_load_as_numpy_reads_them():
    """Strings longer than a few characters (scenario ids, lane states), complex64, the
    object dtype a 32-bit numpy writes (``O4``) and a 32-dimensional array (the shape
    bound) load as plain pickle loads them."""
    obj = {"ids": np.array(["scenario-" + "x" * 100, "b"]), "raw": np.array([b"y" * 300]),
           "c8": np.array([1 + 2j, -3j], dtype=np.complex64), "deep": np.zeros((1,) * 32, np.float32)}
    data = pickle.dumps(obj, protocol=4)
    ours = loads_pickle_safely(data)
    for key, ref in pickle.loads(data).items():
        assert ours[key].dtype == ref.dtype and ours[key].shape == ref.shape
        np.testing.assert_array_equal(ours[key], ref)
    o4 = pickle.dumps(np.array([None, 1], dtype=object), protocol=2).replace(b"O8", b"O4")
    assert loads_pickle_safely(o4).tolist() == pickle.loads(o4).tolist() == [None, 1]


@pytest.mark.parametrize("opcode", [b"\x8e", b"\x96", b"\x8d"])  # BINBYTES8, BYTEARRAY8, BINUNICODE8
@pytest.mark.parametrize("length", [2**40, 2**62, 2**64 - 1])
def test_huge_declared_lengths_are_typed(opcode, length):
    t0 = time.perf_counter()
    _corrupt(_pickle(opcode + struct.pack("<Q", length) + b"abc"))
    assert time.perf_counter() - t0 < 5


def test_oversized_or_unholdable_files_are_refused_naming_them(tmp_path, monkeypatch):
    """Issue 9's last fuzz failure: a 1000x1000-repeated array made a pickle too big to read
    (MemoryError in read_file_bytes). Files over MAX_FILE_BYTES are refused before reading; a
    MemoryError while reading is typed too."""
    from pathlib import Path

    from apekit.data import bounds
    from apekit.data.safe_pickle import read_file_bytes
    from apekit.errors import LimitExceededError

    path = tmp_path / "sd_big.pkl"
    path.write_bytes(b"\x80\x04" + b"\x00" * 4096)
    monkeypatch.setattr(bounds, "MAX_FILE_BYTES", 1024)
    with pytest.raises(LimitExceededError, match="MAX_FILE_BYTES") as exc:
        read_file_bytes(path)
    assert exc.value.file == str(path)
    monkeypatch.setattr(bounds, "MAX_FILE_BYTES", 1 << 30)

    def no_memory(self):
        raise MemoryError

    monkeypatch.setattr(Path, "read_bytes", no_memory)
    with pytest.raises(LimitExceededError, match="cannot be held in memory") as exc:
        read_file_bytes(path)
    assert exc.value.file == str(path)


def test_str_of_bytes_with_an_encoding_and_an_error_handler_is_built():
    """``str(b, encoding)`` and ``str(b, encoding, errors)`` are what pickles of text need; a
    fourth argument, or an encoding of something that is not bytes, is refused."""
    call = lambda *args: _pickle(_global("__builtin__", "str") + _tuple(*args) + b"R")  # noqa: E731
    assert loads_pickle_safely(call(_bytes(b"abc"), _text("ascii"))) == "abc"
    assert loads_pickle_safely(call(_bytes(b"abc"), _text("utf-8"), _text("strict"))) == "abc"
    _corrupt(call(_bytes(b"abc"), _text("utf-8"), _text("strict"), _text("x")), "encoding")
    _corrupt(call(_text("abc"), _text("utf-8")), "encoding")


def test_float16_arrays_fortran_flag_as_an_integer_and_arrays_inside_tuples_load():
    half = np.arange(4, dtype=np.float16)
    data = pickle.dumps({"half": half, "pair": (np.arange(2.0), np.arange(3))}, protocol=4)
    ours = loads_pickle_safely(data)
    assert ours["half"].dtype == np.float16 and np.array_equal(ours["half"], half)
    assert isinstance(ours["pair"], tuple) and np.array_equal(ours["pair"][0], [0.0, 1.0])
    assert np.array_equal(ours["pair"][1], [0, 1, 2])
    # is_fortran written as the integer 1 (as numpy's own __setstate__ accepts)
    head = _global("numpy.core.multiarray", "_reconstruct") + _tuple(
        _global("numpy", "ndarray"), _tuple(_int(0)), _bytes(b"b")) + b"R"
    state = _tuple(_int(1), _tuple(_int(2), _int(2)), _dtype(), _int(1), _bytes(struct.pack("<4d", 1, 2, 3, 4)))
    f = loads_pickle_safely(_pickle(head + state + b"b"))
    assert f.flags.f_contiguous and f.tolist() == [[1.0, 3.0], [2.0, 4.0]]
