"""TFRecord framing and CRC32-C, without TensorFlow.

A TFRecord file is a sequence of records, each::

    uint64  length            (little endian)
    uint32  masked_crc32c(length bytes)
    byte    data[length]
    uint32  masked_crc32c(data)

with ``masked(crc) = ((crc >> 15) | (crc << 17)) + 0xA282EAD8  (mod 2**32)``.

CRC32-C (Castagnoli, reflected polynomial ``0x82F63B78``) is computed with numpy, chunk CRCs
by per-position table gathers merged pairwise with GF(2) shift matrices, so no Python loop runs
over bytes (the method: ``docs/data.md``, TFRecord CRC32-C).
"""

from __future__ import annotations

import os
import struct
from functools import lru_cache
from typing import Iterable, Iterator, List, Tuple

import numpy as np

from apekit.errors import CorruptFileError
from apekit.typing import PathLike

__all__ = [
    "crc32c",
    "masked_crc32c",
    "iter_records",
    "read_record_index",
    "write_records",
]

_POLY = 0x82F63B78
_MASK_DELTA = 0xA282EAD8
_U32 = 0xFFFFFFFF
#: Bytes per chunk of the vectorised CRC (a power of two).
_CHUNK = 256
#: Bytes per block: bounds the temporary ``[B]`` uint32 gather to 16 MiB.
_BLOCK = 1 << 22
#: Below this size a plain table loop is faster than numpy's per-call overhead.
_SMALL = 64


def _byte_table() -> np.ndarray:
    """``[256]`` uint32: CRC register after feeding byte ``b`` into a zero register."""
    crc = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        crc = np.where(crc & 1, (crc >> 1) ^ np.uint32(_POLY), crc >> 1).astype(np.uint32)
    return crc


_TABLE = _byte_table()
_TABLE_LIST = [int(v) for v in _TABLE]


def _zero_byte(reg: np.ndarray) -> np.ndarray:
    """Advance CRC registers ``reg`` (uint32, any shape) over one zero byte."""
    return _TABLE[reg & 0xFF] ^ (reg >> np.uint32(8))


def _position_table() -> np.ndarray:
    """``[_CHUNK, 256]`` uint32: CRC of byte ``b`` at offset ``j`` in a zero chunk."""
    out = np.empty((_CHUNK, 256), dtype=np.uint32)
    out[_CHUNK - 1] = _TABLE
    for j in range(_CHUNK - 2, -1, -1):
        out[j] = _zero_byte(out[j + 1])
    return out


_POS_TABLE = _position_table()
#: Flat index base of each position's row in ``_POS_TABLE``.
_POS_BASE = (np.arange(_CHUNK, dtype=np.intp) * 256)


# --- GF(2) shift operators ------------------------------------------------------------------
# A 32x32 GF(2) matrix is a tuple of 32 ints: the image of each register bit.


def _mat_apply(mat: Tuple[int, ...], vec: int) -> int:
    out = 0
    i = 0
    while vec:
        if vec & 1:
            out ^= mat[i]
        vec >>= 1
        i += 1
    return out


def _mat_mul(a: Tuple[int, ...], b: Tuple[int, ...]) -> Tuple[int, ...]:
    """``a @ b`` (apply ``b`` first)."""
    return tuple(_mat_apply(a, col) for col in b)


@lru_cache(maxsize=None)
def _shift_matrix(log2_bytes: int) -> Tuple[int, ...]:
    """Operator advancing a register over ``2**log2_bytes`` zero bytes."""
    if log2_bytes == 0:
        return tuple(
            (_TABLE_LIST[(1 << i) & 0xFF] ^ ((1 << i) >> 8)) for i in range(32)
        )
    half = _shift_matrix(log2_bytes - 1)
    return _mat_mul(half, half)


def _shift(reg: int, nbytes: int) -> int:
    """Advance one register over ``nbytes`` zero bytes (``O(log nbytes)`` matrix steps)."""
    k = 0
    while nbytes and reg:
        if nbytes & 1:
            reg = _mat_apply(_shift_matrix(k), reg)
        nbytes >>= 1
        k += 1
    return reg


@lru_cache(maxsize=None)
def _shift_byte_tables(log2_bytes: int) -> np.ndarray:
    """``[4, 256]`` uint32 tables applying ``_shift_matrix(log2_bytes)`` one byte at a time."""
    mat = _shift_matrix(log2_bytes)
    vals = np.arange(256, dtype=np.uint32)
    out = np.zeros((4, 256), dtype=np.uint32)
    for j in range(4):
        for bit in range(8):
            out[j] ^= np.where((vals >> bit) & 1, np.uint32(mat[8 * j + bit]), np.uint32(0))
    return out


def _apply_tables(tables: np.ndarray, reg: np.ndarray) -> np.ndarray:
    return (
        tables[0][reg & 0xFF]
        ^ tables[1][(reg >> np.uint32(8)) & 0xFF]
        ^ tables[2][(reg >> np.uint32(16)) & 0xFF]
        ^ tables[3][reg >> np.uint32(24)]
    )


_LOG2_CHUNK = _CHUNK.bit_length() - 1


def _raw_block(data: np.ndarray) -> int:
    """CRC register after feeding ``data`` (uint8 ``[B]``) into a zero register.

    Leading zero bytes do not change a zero register, so the block is padded at the front to
    whole chunks, and the chunk list is padded at the front with zero CRCs to an even count at
    every tree level.
    """
    pad = (-data.size) % _CHUNK
    if pad:
        data = np.concatenate([np.zeros(pad, np.uint8), data])
    chunks = data.reshape(-1, _CHUNK)
    # One gather for every byte: table row = position in chunk, column = byte value.
    lookups = _POS_TABLE.ravel()[_POS_BASE[None, :] + chunks]
    regs = np.bitwise_xor.reduce(lookups, axis=1)
    level = _LOG2_CHUNK
    while regs.size > 1:
        if regs.size % 2:
            regs = np.concatenate([np.zeros(1, np.uint32), regs])
        left, right = regs[0::2], regs[1::2]
        regs = _apply_tables(_shift_byte_tables(level), left) ^ right
        level += 1
    return int(regs[0])


def _crc_small(data, reg: int) -> int:
    tbl = _TABLE_LIST
    for b in data:
        reg = tbl[(reg ^ b) & 0xFF] ^ (reg >> 8)
    return reg


def crc32c(data, value: int = 0) -> int:
    """CRC32-C of ``data`` (bytes-like), optionally continuing from a previous ``value``.

    ``crc32c(b"123456789") == 0xE3069283``. Throughput is about 10-20 ms per MiB.
    """
    view = memoryview(data).cast("B")
    reg = (value ^ _U32) & _U32
    n = view.nbytes
    if n <= _SMALL:
        return _crc_small(view, reg) ^ _U32
    arr = np.frombuffer(view, dtype=np.uint8)
    for start in range(0, n, _BLOCK):
        block = arr[start : start + _BLOCK]
        reg = _shift(reg, block.size) ^ _raw_block(block)
    return reg ^ _U32


def masked_crc32c(data) -> int:
    """The TFRecord checksum: CRC32-C rotated right by 15 bits plus ``0xA282EAD8``."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & _U32) + _MASK_DELTA) & _U32


# --- framing ---------------------------------------------------------------------------------

_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")


def _iter_frames(path: PathLike, verify: bool, with_data: bool) -> Iterator[Tuple[int, int, bytes]]:
    """Yield ``(offset, length)`` and the data per record (``data`` empty when neither
    ``with_data`` nor ``verify``).

    Every declared length is checked against the bytes left in the file before anything is
    read or allocated, so a corrupt length (``2**40``, ``2**63``) is a :class:`CorruptFileError`
    and never a ``MemoryError`` or ``OverflowError``. With ``verify`` both CRCs are checked,
    whether or not the data is returned.
    """
    name = os.fspath(path)
    try:
        fh = open(name, "rb")
        size = os.fstat(fh.fileno()).st_size
    except OSError as err:
        raise CorruptFileError(f"cannot open TFRecord file ({err.strerror})", file=name) from err
    with fh:
        index = 0
        offset = 0
        while True:
            loc = dict(file=name, record=f"#{index}")
            header = fh.read(_HEADER.size)
            if not header:
                return
            if len(header) < _HEADER.size:
                raise CorruptFileError(
                    f"truncated record header at byte {offset}: {len(header)} of "
                    f"{_HEADER.size} bytes",
                    field="header", **loc,
                )
            length, length_crc = _HEADER.unpack(header)
            if verify and masked_crc32c(header[:8]) != length_crc:
                raise CorruptFileError(
                    f"bad CRC of the record length at byte {offset} "
                    f"(stored {length_crc:#010x}, computed {masked_crc32c(header[:8]):#010x})",
                    field="length_crc", **loc,
                )
            left = size - offset - _HEADER.size
            if length > left:
                raise CorruptFileError(
                    f"truncated record data: {left} of {length} bytes (the length at byte {offset} "
                    f"runs past the end of the file)",
                    field="data", **loc,
                )
            if with_data or verify:
                data = fh.read(length)
                if len(data) < length:  # the file shrank while being read
                    raise CorruptFileError(
                        f"truncated record data: {len(data)} of {length} bytes", field="data", **loc
                    )
            else:
                data = b""
                fh.seek(length, os.SEEK_CUR)
            footer = fh.read(_FOOTER.size)
            if len(footer) < _FOOTER.size:
                raise CorruptFileError(
                    f"truncated record: data CRC has {len(footer)} of {_FOOTER.size} bytes",
                    field="data_crc", **loc,
                )
            if verify:
                (data_crc,) = _FOOTER.unpack(footer)
                computed = masked_crc32c(data)
                if computed != data_crc:
                    raise CorruptFileError(
                        f"bad CRC of the record data ({length} bytes; stored {data_crc:#010x}, "
                        f"computed {computed:#010x})",
                        field="data_crc", **loc,
                    )
            yield offset, length, data if with_data else b""
            offset += _HEADER.size + length + _FOOTER.size
            index += 1


def iter_records(path: PathLike, verify: bool = True) -> Iterator[bytes]:
    """Yield the data of each record of a TFRecord file, in order.

    Args:
        path: the file.
        verify: check both CRCs of every record.

    Raises:
        CorruptFileError: truncated header, data or CRC, or a CRC mismatch; the message names
            the file and the record (``#<index>``).
    """
    for _, _, data in _iter_frames(path, verify, with_data=True):
        yield data


def read_record_index(path: PathLike, verify: bool = False) -> List[Tuple[int, int]]:
    """``(offset, length)`` of each record: ``offset`` is the byte where its header starts,
    ``length`` the number of data bytes (which begin at ``offset + 12``).

    Without ``verify`` only the headers are read and the data is skipped with seeks (no CRC is
    checked); with ``verify`` the data is read too and both CRCs are checked, so a flipped
    data byte raises :class:`CorruptFileError`. Truncation and lengths running past the end of
    the file are always detected.
    """
    return [(off, n) for off, n, _ in _iter_frames(path, verify, with_data=False)]


def write_records(path: PathLike, records: Iterable[bytes]) -> int:
    """Write ``records`` as a valid TFRecord file; returns the number written."""
    count = 0
    with open(os.fspath(path), "wb") as fh:
        for rec in records:
            rec = bytes(rec)
            length = struct.pack("<Q", len(rec))
            fh.write(length)
            fh.write(_FOOTER.pack(masked_crc32c(length)))
            fh.write(rec)
            fh.write(_FOOTER.pack(masked_crc32c(rec)))
            count += 1
    return count
