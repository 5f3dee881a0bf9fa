"""Raw captures (``.tecap``): the bytes a skin sent and when, for ``replay://``.

Layout (little-endian; PROTOCOL.md, appendix A)::

    b"TECAP\\x00\\x01\\n"  u32 header length  JSON header (utf-8)
    records: f64 t (s since capture start)  u8 kind (0 HID report, 1 bulk bytes)  u32 n  n bytes

A capture is written to a temporary file beside its destination and moved into
place (fsync + ``os.replace``) only when complete, so a crash never leaves a
half-written capture under the real name.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from tactedge._atomic import atomic_file
from tactedge.errors import SourceError
from tactedge.geometry import SensorGeometry

__all__ = ["MAGIC", "CaptureWriter", "read_capture"]

MAGIC = b"TECAP\x00\x01\n"
FORMAT = "tactedge-capture/1"
_LEN = struct.Struct("<I")
_RECORD = struct.Struct("<dBI")
HID, BULK = 0, 1


class CaptureWriter:
    """Append raw chunks; ``commit()`` makes the file appear, ``abort()`` leaves nothing."""

    def __init__(self, path: str | os.PathLike[str], geometry: SensorGeometry, framing: str,
                 meta: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        # The shared atomic writer, held open across the session: commit() completes
        # it (fsync, rename, folder fsync), abort() unwinds it (the temp file goes).
        self._atomic = atomic_file(self.path, "wb")
        self._f: IO[bytes] = self._atomic.__enter__()
        self._t0: float | None = None
        self.records = 0
        header = json.dumps({"format": FORMAT, "framing": framing,
                             "geometry": geometry.to_dict(), **(meta or {})}).encode()
        self._f.write(MAGIC + _LEN.pack(len(header)) + header)

    def __call__(self, t_host: float, raw: list[bytes] | bytes) -> None:
        if self._t0 is None:
            self._t0 = t_host
        t = t_host - self._t0
        chunks = [(HID, r) for r in raw] if isinstance(raw, list) else [(BULK, raw)]
        for kind, data in chunks:
            self._f.write(_RECORD.pack(t, kind, len(data)) + bytes(data))
            self.records += 1

    def commit(self) -> Path:
        self._atomic.__exit__(None, None, None)
        return self.path

    def abort(self) -> None:
        if not self._f.closed:
            self._atomic.__exit__(_Aborted, _Aborted(), None)


class _Aborted(Exception):
    """Thrown into the atomic writer so it removes the temporary file."""


Record = tuple[float, int, bytes]


def read_capture(path: str | os.PathLike[str]) -> tuple[dict[str, Any], Iterator[Record]]:
    """The header and an iterator of ``(t, kind, data)`` records. A torn last record (the
    recorder died mid-write of a copied file) ends the iteration; it is not an error."""
    p = Path(path)
    try:
        f = open(p, "rb")
    except OSError as exc:
        raise SourceError(f"cannot open capture {p}: {exc.strerror}") from exc
    head = f.read(len(MAGIC) + _LEN.size)
    if len(head) < len(MAGIC) + _LEN.size or head[: len(MAGIC)] != MAGIC:
        f.close()
        raise SourceError(f"{p} is not a tactedge capture (.tecap)")
    (n,) = _LEN.unpack_from(head, len(MAGIC))
    try:
        header = json.loads(f.read(n))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        f.close()
        raise SourceError(f"{p}: capture header is not valid JSON") from exc
    if header.get("format") != FORMAT:
        f.close()
        raise SourceError(f"{p}: capture format {header.get('format')!r}, expected {FORMAT}")

    def records() -> Iterator[Record]:
        with f:
            while True:
                rec = f.read(_RECORD.size)
                if len(rec) < _RECORD.size:
                    return
                t, kind, size = _RECORD.unpack(rec)
                data = f.read(size)
                if len(data) < size:
                    return
                yield t, kind, data

    return header, records()
