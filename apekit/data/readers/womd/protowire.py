"""A minimal protobuf wire-format decoder (no ``protobuf`` package needed).

Wire types: 0 varint, 1 fixed64, 2 length-delimited, 5 fixed32 (groups, 3 and 4, are
rejected). :func:`parse_message` splits a message into ``{field_number: [values]}`` where a
varint is an ``int`` (unsigned, as on the wire) and every other value is a ``memoryview`` of its
bytes (8 for fixed64, 4 for fixed32, the payload for length-delimited). Typed helpers turn these
into Python or numpy values, accepting both packed and unpacked repeated scalars.

:class:`FixedLayout` decodes many small sub-messages of one fixed encoding (all fields present,
each fixed-size) at once with a numpy structured dtype; messages that do not match it fall back
to :func:`parse_message`.

Malformed input raises :class:`WireError` (a ``ValueError``) saying what and at which byte.
"""

from __future__ import annotations

from typing import Dict, Iterator, List, Sequence, Tuple, Union

import numpy as np

__all__ = [
    "WireError",
    "VARINT",
    "FIXED64",
    "LEN",
    "FIXED32",
    "read_varint",
    "iter_fields",
    "parse_message",
    "encode_varint",
    "encode_field",
    "to_int32",
    "to_int64",
    "to_bool",
    "to_double",
    "to_float",
    "to_string",
    "repeated_doubles",
    "repeated_floats",
    "repeated_varints",
    "decode_packed_varints",
    "FixedLayout",
]

VARINT, FIXED64, LEN, FIXED32 = 0, 1, 2, 5

Value = Union[int, memoryview]
Message = Dict[int, List[Value]]


class WireError(ValueError):
    """Bytes that are not a valid protobuf encoding (or not of the expected type)."""


def read_varint(buf: memoryview, pos: int) -> Tuple[int, int]:
    """Decode a varint at ``buf[pos]``; returns ``(value, next_pos)``.

    At most 10 bytes and 64 bits: a longer varint, or a 10th byte above 1, is a
    :class:`WireError` (protobuf varints are 64-bit; a larger value would overflow the int64
    arrays it ends up in).
    """
    result = 0
    shift = 0
    end = len(buf)
    while True:
        if pos >= end:
            raise WireError(f"truncated varint at byte {pos}")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            if result >> 64:
                raise WireError(f"varint ending at byte {pos} overflows 64 bits")
            return result, pos
        shift += 7
        if shift >= 70:
            raise WireError(f"varint longer than 10 bytes ending at byte {pos}")


def iter_fields(buf) -> Iterator[Tuple[int, int, Value]]:
    """Yield ``(field_number, wire_type, value)`` for each field of a message, in wire order."""
    view = buf if isinstance(buf, memoryview) else memoryview(buf)
    if view.format != "B" or view.ndim != 1:
        view = view.cast("B")
    pos = 0
    end = len(view)
    while pos < end:
        start = pos
        # Fast path: one-byte tags cover field numbers 1-15, the common case.
        tag = view[pos]
        if tag < 0x80:
            pos += 1
        else:
            tag, pos = read_varint(view, pos)
        number, wire = tag >> 3, tag & 7
        if number == 0:
            raise WireError(f"field number 0 at byte {start}")
        if wire == VARINT:
            if pos < end and view[pos] < 0x80:  # one-byte value
                value: Value = view[pos]
                pos += 1
            else:
                value, pos = read_varint(view, pos)
        elif wire == LEN:
            if pos < end and view[pos] < 0x80:  # one-byte length
                n = view[pos]
                pos += 1
            else:
                n, pos = read_varint(view, pos)
            if pos + n > end:
                raise WireError(
                    f"field {number}: length {n} at byte {start} runs past the end ({end} bytes)"
                )
            value = view[pos : pos + n]
            pos += n
        elif wire == FIXED64:
            if pos + 8 > end:
                raise WireError(f"field {number}: truncated fixed64 at byte {start}")
            value = view[pos : pos + 8]
            pos += 8
        elif wire == FIXED32:
            if pos + 4 > end:
                raise WireError(f"field {number}: truncated fixed32 at byte {start}")
            value = view[pos : pos + 4]
            pos += 4
        else:
            raise WireError(f"field {number}: unsupported wire type {wire} at byte {start}")
        yield number, wire, value


def parse_message(buf) -> Message:
    """``{field_number: [values in wire order]}`` of one message (see the module docstring)."""
    out: Message = {}
    for number, _, value in iter_fields(buf):
        lst = out.get(number)
        if lst is None:
            out[number] = [value]
        else:
            lst.append(value)
    return out


# --- encoding (for tests and hand-made records) ------------------------------------------------


def encode_varint(value: int) -> bytes:
    """Varint bytes of a non-negative int (negative ints as 64-bit two's complement)."""
    if value < 0:
        value &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = value & 0x7F
        value >>= 7
        if value:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def encode_field(number: int, wire: int, payload: Union[int, bytes]) -> bytes:
    """One encoded field: ``payload`` is an int for varints, raw bytes otherwise."""
    tag = encode_varint((number << 3) | wire)
    if wire == VARINT:
        return tag + encode_varint(int(payload))
    payload = bytes(payload)
    if wire == LEN:
        return tag + encode_varint(len(payload)) + payload
    if wire == FIXED64 and len(payload) == 8 or wire == FIXED32 and len(payload) == 4:
        return tag + payload
    raise ValueError(f"bad payload of {len(payload)} bytes for wire type {wire}")


# --- typed scalars ------------------------------------------------------------------------------


def _need(value: Value, kind: type, what: str) -> None:
    if not isinstance(value, kind):
        raise WireError(f"expected {what}, got wire value of type {type(value).__name__}")


def to_int64(value: Value) -> int:
    """Signed 64-bit value of a varint (int32/int64 fields)."""
    _need(value, int, "a varint")
    return value - (1 << 64) if value >= 1 << 63 else value


def to_int32(value: Value) -> int:
    """Signed 32-bit value of a varint (negative int32 are sign-extended to 64 bits)."""
    v = to_int64(value)
    if not -(1 << 31) <= v < 1 << 31:
        v = (v + (1 << 31)) % (1 << 32) - (1 << 31)
    return v


def to_bool(value: Value) -> bool:
    _need(value, int, "a varint")
    return value != 0


def to_double(value: Value) -> float:
    if not isinstance(value, memoryview) or len(value) != 8:
        raise WireError("expected a fixed64 double")
    return float(np.frombuffer(value, "<f8")[0])


def to_float(value: Value) -> float:
    if not isinstance(value, memoryview) or len(value) != 4:
        raise WireError("expected a fixed32 float")
    return float(np.frombuffer(value, "<f4")[0])


def to_string(value: Value) -> str:
    _need(value, memoryview, "a length-delimited string")
    try:
        return bytes(value).decode("utf-8")
    except UnicodeDecodeError as err:
        raise WireError(f"string is not UTF-8 ({err.reason} at byte {err.start})") from None


# --- repeated scalars (packed or not) ---------------------------------------------------------


def _repeated_fixed(values: Sequence[Value], size: int, dtype: str, name: str) -> np.ndarray:
    """Concatenate unpacked fixed values (``size`` bytes each) and packed runs."""
    parts = []
    for v in values:
        if not isinstance(v, memoryview):
            raise WireError(f"expected {name} values, got a varint")
        if len(v) % size:
            raise WireError(f"packed {name} run of {len(v)} bytes is not a multiple of {size}")
        parts.append(v)
    if not parts:
        return np.zeros(0, dtype)
    return np.frombuffer(b"".join(parts), dtype).astype(dtype[1:])


def repeated_doubles(values: Sequence[Value]) -> np.ndarray:
    """``[n]`` float64 from a repeated double field (unpacked fixed64s and/or packed runs)."""
    return _repeated_fixed(values, 8, "<f8", "double")


def repeated_floats(values: Sequence[Value]) -> np.ndarray:
    """``[n]`` float32 from a repeated float field (unpacked fixed32s and/or packed runs)."""
    return _repeated_fixed(values, 4, "<f4", "float")


def decode_packed_varints(buf) -> np.ndarray:
    """``[n]`` uint64 varints of a packed run, decoded with numpy (no per-value loop)."""
    arr = np.frombuffer(buf, np.uint8)
    if arr.size == 0:
        return np.zeros(0, np.uint64)
    last = arr < 0x80
    if not last[-1]:
        raise WireError("packed varints end inside a varint")
    ends = np.flatnonzero(last)
    starts = np.concatenate([[0], ends[:-1] + 1])
    width = ends - starts
    if width.max() >= 10:
        raise WireError("packed varint longer than 10 bytes")
    if (arr[ends[width == 9]] > 1).any():
        raise WireError("packed varint overflows 64 bits")
    group = np.repeat(np.arange(ends.size), ends - starts + 1)
    shifts = (7 * (np.arange(arr.size) - starts[group])).astype(np.uint64)
    parts = (arr & 0x7F).astype(np.uint64) << shifts
    return np.bitwise_or.reduceat(parts, starts)


def repeated_varints(values: Sequence[Value], dtype=np.int64) -> np.ndarray:
    """``[n]`` integers of a repeated varint field (unpacked ints and/or packed runs).

    ``dtype=np.int64`` (or int32) reinterprets the 64-bit two's complement, as proto int32 /
    int64 fields need.
    """
    parts: List[np.ndarray] = []
    loose: List[int] = []
    for v in values:
        if isinstance(v, int):
            loose.append(v)
            continue
        if loose:
            parts.append(np.array(loose, dtype=np.uint64))
            loose = []
        parts.append(decode_packed_varints(v))
    if loose:
        parts.append(np.array(loose, dtype=np.uint64))
    if not parts:
        return np.zeros(0, dtype)
    raw = np.concatenate(parts)
    return raw.view(np.int64).astype(dtype) if np.dtype(dtype).kind == "i" else raw.astype(dtype)


# --- fixed-layout fast path -------------------------------------------------------------------

#: field kind → (wire type, numpy dtype of the payload)
_KINDS = {
    "double": (FIXED64, "<f8"),
    "float": (FIXED32, "<f4"),
    "fixed64": (FIXED64, "<u8"),
    "fixed32": (FIXED32, "<u4"),
    "bool": (VARINT, "u1"),  # one-byte varint 0/1
}


class FixedLayout:
    """Vectorised decoder for sub-messages whose every field is present, in a fixed order.

    Args:
        fields: ``(name, field_number, kind)`` in wire order; ``kind`` in ``double``, ``float``,
            ``fixed64``, ``fixed32``, ``bool`` (a one-byte varint).

    A message matches the layout when its length equals :attr:`size` and every tag byte (and
    every ``bool`` byte, which must be 0 or 1) is as expected. :meth:`decode` returns the
    field arrays of the matching messages plus the indices of the others, for a slow path.
    """

    def __init__(self, fields: Sequence[Tuple[str, int, str]]) -> None:
        dt: List[Tuple[str, str]] = []
        tags: Dict[str, int] = {}
        for name, number, kind in fields:
            wire, payload = _KINDS[kind]
            tag = (number << 3) | wire
            if tag >= 0x80:
                raise ValueError(f"field {number} needs a multi-byte tag; FixedLayout takes 1-15")
            dt.append((f"_tag_{name}", "u1"))
            dt.append((name, payload))
            tags[f"_tag_{name}"] = tag
        self.fields = tuple(fields)
        self.dtype = np.dtype(dt)
        self.size = self.dtype.itemsize
        self._tags = tags
        self._bools = [name for name, _, kind in fields if kind == "bool"]

    def decode(self, messages: Sequence[memoryview]) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Decode ``messages`` (each a message's bytes).

        Returns:
            records: structured array (this layout's dtype) of the matching messages, in order.
            matched: ``[k]`` int64 indices into ``messages`` of those records.
            others: ``[n - k]`` int64 indices of the messages that need the slow path.
        """
        n = len(messages)
        lengths = np.fromiter((len(m) for m in messages), dtype=np.int64, count=n)
        fit = lengths == self.size
        matched = np.flatnonzero(fit)
        if matched.size:
            blob = b"".join([messages[i] for i in matched])
            records = np.frombuffer(blob, self.dtype)
            ok = np.ones(matched.size, bool)
            for name, tag in self._tags.items():
                ok &= records[name] == tag
            for name in self._bools:
                ok &= records[name] <= 1
            if not ok.all():
                records = records[ok]
                matched = matched[ok]
        else:
            records = np.zeros(0, self.dtype)
        others = np.setdiff1d(np.arange(n), matched, assume_unique=True)
        return records, matched, others
