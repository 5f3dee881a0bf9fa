"""CRC-32 of the wire protocol (CRC-32/ISO-HDLC, the zlib/Ethernet CRC).

Parameters: poly 0x04C11DB7 reflected (0xEDB88320), init 0xFFFFFFFF, xorout
0xFFFFFFFF; check value ``crc32(b"123456789") == 0xCBF43926``. The same table
is in ``firmware_protocol/tactile_frame.h``.

Three implementations that tests prove equal: :func:`crc32` (zlib, C speed,
the decoder's hot path: one call per report costs a fraction of a microsecond),
:func:`crc32_batch` (the table, vectorized across many equal-length reports
with numpy), and :func:`crc32_bitwise` (the definition, for tests).
"""

from __future__ import annotations

import zlib

import numpy as np
import numpy.typing as npt

__all__ = ["CRC32_CHECK", "CRC32_TABLE", "crc32", "crc32_batch", "crc32_bitwise"]

CRC32_CHECK = 0xCBF43926
_POLY = 0xEDB88320


def _make_table() -> npt.NDArray[np.uint32]:
    table = np.zeros(256, np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ _POLY if c & 1 else c >> 1
        table[i] = c
    table.flags.writeable = False
    return table


CRC32_TABLE = _make_table()


def crc32(data: bytes | bytearray | memoryview) -> int:
    """CRC-32 of ``data``."""
    return zlib.crc32(data) & 0xFFFFFFFF


def crc32_bitwise(data: bytes | bytearray | memoryview) -> int:
    """CRC-32 computed bit by bit from the definition (slow; the reference for tests)."""
    c = 0xFFFFFFFF
    for byte in bytes(data):
        c ^= byte
        for _ in range(8):
            c = (c >> 1) ^ _POLY if c & 1 else c >> 1
    return c ^ 0xFFFFFFFF


def crc32_batch(rows: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint32]:
    """CRC-32 of every row of ``rows: [N, L] uint8`` at once (table-driven, vectorized over N).

    Cost is L numpy steps whatever N is, so it pays for large batches of
    equal-length reports (a bulk capture, the fuzz corpus).
    """
    if rows.ndim != 2 or rows.dtype != np.uint8:
        raise ValueError(f"crc32_batch needs a [N, L] uint8 array, got {rows.dtype} {rows.shape}")
    c = np.full(rows.shape[0], 0xFFFFFFFF, np.uint32)
    for j in range(rows.shape[1]):
        c = CRC32_TABLE[(c ^ rows[:, j]) & 0xFF] ^ (c >> np.uint32(8))
    result: npt.NDArray[np.uint32] = c ^ np.uint32(0xFFFFFFFF)
    return result
