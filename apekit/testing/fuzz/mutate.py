"""Byte-level mutators, the structural byte positions of each format, and the WOMD edits.

A byte op is a list ``[name, *args]`` applied to a ``bytearray`` in order:

==========================  ============================================================
``["flip", pos, bit]``      flip one bit
``["set", pos, value]``     set one byte
``["trunc", pos]``          keep the first ``pos`` bytes
``["insert", pos, hex]``    insert bytes (hex string)
``["delete", pos, n]``      delete ``n`` bytes
``["zero", pos, n]``        zero ``n`` bytes
``["int", pos, width, v]``  overwrite ``width`` bytes (``0``: the hot entry's width) with ``v``
                            little endian (huge length fields)
``["dup", pos, n, dest]``   copy ``n`` bytes from ``pos`` and insert them at ``dest``
==========================  ============================================================

``pos`` is an int (taken modulo the buffer size) or ``["h", i]``: entry ``i`` (modulo) of the
format's *hot* list, ``(position, width)`` pairs of structural bytes (:func:`pickle_hot`,
:func:`parquet_hot`, :func:`json_hot`, the protobuf tags and lengths); for pickles ``["i", i]``
picks among integer arguments only (dtype states, array shapes) and ``["o", i]`` among opcode
bytes. Positions come from the unmutated file, so ops after an insertion land a little off:
still a valid mutation.

WOMD: :func:`tfrecord_frame_ops` mutates the framing without repairing it; :func:`womd_proto_ops`
mutates the record's protobuf bytes (``["pb", ...]`` structural edits keep every enclosing
length consistent) and then recomputes both CRCs, so the decoder sees the mutation.
"""

from __future__ import annotations

import pickletools
import random
import struct
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from apekit.data.readers.womd.protowire import encode_varint  # any int, also past 64 bits

Hot = List[Tuple[int, int]]

# ------------------------------------------------------------------ generic byte ops


def _pos(pos, n: int, hot: Optional[Callable[[], Hot]]) -> Tuple[int, int]:
    """``(position, hot width or 0)`` of a position spec in a buffer of ``n`` bytes."""
    if isinstance(pos, (list, tuple)) and pos and pos[0] in HOT_KINDS:
        entries = _hot_list(hot, pos[0])
        if entries:
            p, w = entries[int(pos[1]) % len(entries)]
            return (min(p, n) if n else 0), w
        pos = pos[1]
    return (int(pos) % n if n else 0), 0


#: Hot list kinds: ``h`` every structural byte, ``i`` integer arguments (pickle ``BININT*``:
#: array shapes, dtype states), ``o`` opcode bytes. Formats without the finer lists use ``h``.
HOT_KINDS = ("h", "i", "o")


def _hot_list(hot, kind: str) -> Hot:
    if hot is None:
        return []
    found = hot()
    if isinstance(found, dict):
        return found.get(kind) or found.get("h", [])
    return found


def apply_byte_op(buf: bytearray, op: Sequence, hot: Optional[Callable[[], Hot]] = None) -> bytearray:
    name = op[0]
    n = len(buf)
    if name == "trunc":
        p, _ = _pos(op[1], n + 1, hot)
        del buf[p:]
        return buf
    if name == "insert":
        p, _ = _pos(op[1], n + 1, hot)
        buf[p:p] = bytes.fromhex(op[2])
        return buf
    if n == 0:
        return buf
    p, width = _pos(op[1], n, hot)
    if name == "flip":
        if p < n:
            buf[p] ^= 1 << (int(op[2]) % 8)
    elif name == "set":
        if p < n:
            buf[p] = int(op[2]) % 256
    elif name == "delete":
        del buf[p : p + int(op[2])]
    elif name == "zero":
        k = max(0, min(int(op[2]), n - p))
        buf[p : p + k] = bytes(k)
    elif name == "int":
        w = int(op[2]) or width or 4
        v = int(op[3]) % (1 << (8 * w))
        buf[p : p + w] = v.to_bytes(w, "little")
    elif name == "dup":
        chunk = bytes(buf[p : p + int(op[2])])
        d, _ = _pos(op[3], n + 1, None)
        buf[d:d] = chunk
    else:
        raise ValueError(f"unknown byte op {name!r}")
    return buf


def apply_bytes_ops(data: bytes, ops: Sequence[Sequence], hot: Optional[Callable[[], Hot]] = None) -> bytes:
    buf = bytearray(data)
    for op in ops:
        buf = apply_byte_op(buf, op, hot)
    return bytes(buf)


# ------------------------------------------------------------------ hot positions per format

#: Pickle opcodes with an integer or length argument → its width in bytes.
_PICKLE_ARG_WIDTH: Dict[str, int] = {
    "BININT1": 1, "BININT2": 2, "BININT": 4, "LONG1": 1, "LONG4": 4,
    "SHORT_BINSTRING": 1, "BINSTRING": 4, "SHORT_BINBYTES": 1, "BINBYTES": 4, "BINBYTES8": 8,
    "SHORT_BINUNICODE": 1, "BINUNICODE": 4, "BINUNICODE8": 8, "BYTEARRAY8": 8, "FRAME": 8,
    "BINGET": 1, "LONG_BINGET": 4, "BINPUT": 1, "LONG_BINPUT": 4, "PROTO": 1,
    "EXT1": 1, "EXT2": 2, "EXT4": 4,
}


#: Opcodes whose argument is a small integer (dtype states, array shapes, flags, counts).
_PICKLE_INT_OPS = ("BININT1", "BININT2", "BININT")


def pickle_positions(data: bytes) -> Dict[str, Hot]:
    """Structural bytes of a pickle: ``h`` every opcode byte (width 1) and every integer /
    length argument (its width), ``i`` the integer arguments alone, ``o`` the opcode bytes."""
    every: Hot = []
    ints: Hot = []
    ops: Hot = []
    try:
        for opcode, _, pos in pickletools.genops(data):
            every.append((pos, 1))
            ops.append((pos, 1))
            w = _PICKLE_ARG_WIDTH.get(opcode.name)
            if w:
                every.append((pos + 1, w))
                if opcode.name in _PICKLE_INT_OPS:
                    ints.append((pos + 1, w))
    except Exception:  # noqa: BLE001 - a mutated pickle ends the walk early
        pass
    return {"h": every, "i": ints, "o": ops}


def pickle_hot(corpus, base: str) -> Dict[str, Hot]:
    return corpus.cached("hot", base, lambda: pickle_positions(corpus.pickle_bytes(base)))


def parquet_positions(data: bytes) -> Hot:
    """The parquet magic, the footer length and the thrift footer's bytes (where the schema,
    row groups and page offsets live)."""
    n = len(data)
    out: Hot = [(0, 4), (n - 8, 4), (n - 4, 4)]
    if n >= 12:
        footer = int.from_bytes(data[n - 8 : n - 4], "little")
        start = max(4, n - 8 - footer)
        out += [(p, 4) for p in range(start, n - 8)]
    return out


def parquet_hot(corpus, base: str) -> Hot:
    def make():
        parquet, _ = corpus.av2_files(base)
        return parquet_positions(parquet.read_bytes())

    return corpus.cached("hot", f"parquet:{base}", make)


def json_positions(text: bytes) -> Hot:
    """Brackets, quotes, colons, commas and the first character of every number."""
    arr = np.frombuffer(text, np.uint8)
    structural = np.isin(arr, np.frombuffer(b'{}[]:,"', np.uint8))
    num = np.isin(arr, np.frombuffer(b"-0123456789", np.uint8))
    prev = np.concatenate([[False], num[:-1]])
    starts = num & ~prev
    return [(int(p), 1) for p in np.flatnonzero(structural | starts)]


def json_hot(corpus, base: str) -> Hot:
    def make():
        _, map_json = corpus.av2_files(base)
        return json_positions(map_json.read_bytes())

    return corpus.cached("hot", f"json:{base}", make)


# ------------------------------------------------------------------ TFRecord framing

_MASK_DELTA = 0xA282EAD8


def _masked_crc(data: bytes) -> int:
    from apekit.data.readers.womd.tfrecord import crc32c

    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def frame(records: Sequence[bytes]) -> bytes:
    """A valid TFRecord file of ``records``."""
    out = bytearray()
    for rec in records:
        head = struct.pack("<Q", len(rec))
        out += head + struct.pack("<I", _masked_crc(head)) + rec + struct.pack("<I", _masked_crc(rec))
    return bytes(out)


def split_frames(data: bytes) -> List[Tuple[int, int]]:
    """``(offset, length)`` of each well-formed record of a TFRecord file (stops at the first
    malformed one)."""
    out = []
    pos = 0
    while pos + 12 <= len(data):
        (length,) = struct.unpack_from("<Q", data, pos)
        if pos + 16 + length > len(data):
            break
        out.append((pos, length))
        pos += 16 + length
    return out


def tfrecord_hot(data: bytes) -> Hot:
    out: Hot = []
    for off, length in split_frames(data):
        out += [(off, 8), (off + 8, 4), (off + 12 + length, 4)]
        out += [(off + i, 1) for i in range(12)]
    return out


def tfrecord_frame_ops(data: bytes, ops: Sequence[Sequence]) -> bytes:
    """Framing ops (no CRC repair):

    - ``["tf_len", record, value, fix_length_crc]``: set a record's length field;
    - ``["tf_append", kind, n, seed]``: append a record, ``kind`` ``"rand"`` (``n`` random bytes,
      valid CRCs), ``"empty"``, ``"dup"`` (a copy of record 0) or ``"header"`` (a header alone,
      declaring ``n`` bytes, with a valid length CRC);
    - ``["tf_keepcrc", record, pos]``: flip a data byte and keep the stored data CRC;
    - every byte op, aimed at the headers and CRCs by ``["h", i]``.
    """
    buf = bytearray(data)
    for op in ops:
        name = op[0]
        frames = split_frames(bytes(buf))
        if name == "tf_len":
            if not frames:
                continue
            off, _ = frames[int(op[1]) % len(frames)]
            head = struct.pack("<Q", int(op[2]) % (1 << 64))
            buf[off : off + 8] = head
            if op[3]:
                buf[off + 8 : off + 12] = struct.pack("<I", _masked_crc(head))
        elif name == "tf_append":
            kind, n, seed = op[1], int(op[2]), int(op[3])
            if kind == "rand":
                buf += frame([random.Random(seed).randbytes(n % 4096)])
            elif kind == "empty":
                buf += frame([b""])
            elif kind == "dup" and frames:
                off, length = frames[0]
                buf += buf[off : off + 16 + length]
            elif kind == "header":
                head = struct.pack("<Q", n % (1 << 64))
                buf += head + struct.pack("<I", _masked_crc(head))
        elif name == "tf_keepcrc":
            if not frames:
                continue
            off, length = frames[int(op[1]) % len(frames)]
            if length:
                buf[off + 12 + int(op[2]) % length] ^= 0x01
        else:
            snapshot = bytes(buf)
            buf = apply_byte_op(buf, op, lambda: tfrecord_hot(snapshot))
    return bytes(buf)


# ------------------------------------------------------------------ protobuf fields


def _varint(buf: bytes, pos: int) -> Tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise ValueError("bad varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7




@dataclass
class ProtoIndex:
    """Every field of a protobuf message tree (message-like payloads are walked, to depth 6).

    Arrays, one entry per field: ``start`` (tag byte), ``vstart`` (value / payload start),
    ``end``, ``wire``, ``number``, ``lpos`` and ``llen`` (the length varint of a LEN field,
    else -1 / 0), ``parent`` (index of the enclosing LEN field, -1 at the top). ``groups``
    maps each path of field numbers (``"8/3/2"``) to its field indices.
    """

    start: np.ndarray
    vstart: np.ndarray
    end: np.ndarray
    wire: np.ndarray
    number: np.ndarray
    lpos: np.ndarray
    llen: np.ndarray
    parent: np.ndarray
    groups: Dict[str, np.ndarray]
    group_keys: Tuple[str, ...]


def _scan(buf: bytes, lo: int, hi: int) -> Optional[List[Tuple[int, int, int, int, int, int, int]]]:
    """Fields of ``buf[lo:hi]`` as ``(start, vstart, end, wire, number, lpos, llen)``, or None
    if those bytes are not a complete message."""
    out = []
    pos = lo
    try:
        while pos < hi:
            start = pos
            tag, pos = _varint(buf, pos)
            number, wire = tag >> 3, tag & 7
            if number == 0 or number > 10_000:
                return None
            lpos, llen = -1, 0
            if wire == 0:
                vstart = pos
                _, pos = _varint(buf, pos)
            elif wire == 1:
                vstart, pos = pos, pos + 8
            elif wire == 5:
                vstart, pos = pos, pos + 4
            elif wire == 2:
                lpos = pos
                n, vstart = _varint(buf, pos)
                llen = vstart - lpos
                pos = vstart + n
            else:
                return None
            if pos > hi:
                return None
            out.append((start, vstart, pos, wire, number, lpos, llen))
    except ValueError:
        return None
    return out


def proto_index(buf: bytes, max_depth: int = 6) -> ProtoIndex:
    rows: List[Tuple[int, ...]] = []
    paths: List[str] = []
    stack = [(0, len(buf), -1, "", 0)]
    while stack:
        lo, hi, parent, prefix, depth = stack.pop()
        fields = _scan(buf, lo, hi)
        if fields is None:
            continue
        for f in fields:
            idx = len(rows)
            rows.append(f + (parent,))
            key = f"{prefix}{f[4]}" + ("" if f[3] == 2 else f":{f[3]}")
            paths.append(key)
            if f[3] == 2 and f[2] > f[1] and depth + 1 < max_depth:
                stack.append((f[1], f[2], idx, key + "/", depth + 1))
    arr = np.array(rows, dtype=np.int64).reshape(-1, 8)
    groups: Dict[str, List[int]] = {}
    for i, k in enumerate(paths):
        groups.setdefault(k, []).append(i)
    return ProtoIndex(
        start=arr[:, 0], vstart=arr[:, 1], end=arr[:, 2], wire=arr[:, 3], number=arr[:, 4],
        lpos=arr[:, 5], llen=arr[:, 6], parent=arr[:, 7],
        groups={k: np.array(v, np.int64) for k, v in groups.items()},
        group_keys=tuple(sorted(groups)),
    )


def _float_bytes(value, size: int) -> bytes:
    v = float(value)
    with np.errstate(over="ignore"):
        return np.array([v], "<f8" if size == 8 else "<f4").tobytes()


def proto_edit(buf: bytes, index: ProtoIndex, op: Sequence) -> bytes:
    """``["pb", group, i, kind, arg]``: edit field ``i`` of group ``group`` (both modulo) and
    fix the lengths of every enclosing message (except for ``len_raw``).

    Kinds: ``varint`` (value ``arg``, wire 0), ``fixed64`` / ``fixed32`` (float ``arg``, may be
    ``"nan"`` / ``"inf"``), ``delete``, ``dup``, ``bytes`` (``arg = [n, seed]`` random payload),
    ``len_raw`` (overwrite a LEN field's length with ``arg``, enclosing lengths left as they
    are), ``retag`` (wire type ``arg``), ``number`` (field number ``arg``), ``cut`` (drop the last
    ``arg`` payload bytes).
    """
    _, g, i, kind, arg = op[:5]
    keys = index.group_keys
    members = index.groups[keys[int(g) % len(keys)]]
    f = int(members[int(i) % len(members)])
    start, vstart, end = int(index.start[f]), int(index.vstart[f]), int(index.end[f])
    wire, number = int(index.wire[f]), int(index.number[f])
    tag_of = lambda num, w: encode_varint((int(num) << 3) | (int(w) & 7))  # noqa: E731
    old = buf[start:end]
    payload = buf[vstart:end]
    if kind == "len_raw":
        if wire != 2:
            new = tag_of(number, 2) + encode_varint(int(arg)) + payload
        else:
            lpos = int(index.lpos[f])
            return buf[:lpos] + encode_varint(int(arg)) + buf[vstart:]
        return buf[:start] + new + buf[end:]
    if kind == "varint":
        new = tag_of(number, 0) + encode_varint(int(arg))
    elif kind == "fixed64":
        new = tag_of(number, 1) + _float_bytes(arg, 8)
    elif kind == "fixed32":
        new = tag_of(number, 5) + _float_bytes(arg, 4)
    elif kind == "delete":
        new = b""
    elif kind == "dup":
        new = old + old
    elif kind == "bytes":
        n, seed = arg
        new = tag_of(number, 2) + encode_varint(int(n)) + random.Random(int(seed)).randbytes(int(n))
    elif kind == "retag":
        new = tag_of(number, arg) + buf[int(index.start[f]) + len(tag_of(number, wire)) : end]
    elif kind == "number":
        new = tag_of(arg, wire) + buf[int(index.start[f]) + len(tag_of(number, wire)) : end]
    elif kind == "cut":
        if wire != 2:
            new = old[: max(1, len(old) - int(arg))]
        else:
            keep = payload[: max(0, len(payload) - int(arg))]
            new = tag_of(number, 2) + encode_varint(len(keep)) + keep
    else:
        raise ValueError(f"unknown protobuf edit {kind!r}")
    out = bytearray(buf[:start] + new + buf[end:])
    delta = len(new) - len(old)
    p = int(index.parent[f])
    while p >= 0 and delta:
        lpos, llen = int(index.lpos[p]), int(index.llen[p])
        old_len, _ = _varint(bytes(out[lpos : lpos + llen]), 0)
        enc = encode_varint(old_len + delta)
        out[lpos : lpos + llen] = enc
        delta += len(enc) - llen
        p = int(index.parent[p])
    return bytes(out)


def womd_record(corpus, base: str) -> bytes:
    def make():
        data = corpus.tfrecord_bytes(base)
        off, length = split_frames(data)[0]
        return data[off + 12 : off + 12 + length]

    return corpus.cached("record", base, make)


def womd_index(corpus, base: str) -> ProtoIndex:
    return corpus.cached("proto", base, lambda: proto_index(womd_record(corpus, base)))


def womd_hot(corpus, base: str) -> Hot:
    def make():
        idx = womd_index(corpus, base)
        hot = [(int(p), 1) for p in idx.start]
        hot += [(int(p), int(w)) for p, w in zip(idx.lpos, idx.llen) if p >= 0]
        return hot

    return corpus.cached("hot", f"womd:{base}", make)


def womd_proto_ops(corpus, base: str, ops: Sequence[Sequence]) -> bytes:
    """Edit record 0's protobuf bytes (``["pb", ...]`` and byte ops), then frame it again with
    valid CRCs (the other records are kept as they are)."""
    data = corpus.tfrecord_bytes(base)
    frames = split_frames(data)
    rec = womd_record(corpus, base)
    index = womd_index(corpus, base)
    fresh = True  # the index describes ``rec`` until a byte op or a resizing edit runs
    for op in ops:
        if op[0] == "pb":
            if not fresh:
                index = proto_index(rec)
            rec = proto_edit(rec, index, op)
            fresh = False
        else:
            rec = apply_bytes_ops(rec, [op], hot=(lambda: womd_hot(corpus, base)) if fresh else None)
            fresh = False
    rest = [data[o + 12 : o + 12 + n] for o, n in frames[1:]]
    return frame([rec] + rest)
