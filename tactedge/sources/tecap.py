"""Raw captures (``.tecap``): the bytes a skin sent and when, for ``replay://``.

Layout (little-endian; PROTOCOL.md, appendix A)::

    b"TECAP\\x00\\x01\\n"  u32 header length  JSON header (utf-8)
    records: f64 t (s since capture start)  u8 kind (0 HID report, 1 bulk bytes)  u32 n  n bytes

A capture grows in ``NAME.partial`` beside its destination and is moved into
place (fsync + ``os.replace``) only when complete, so the real name never holds
half a capture. The partial file is flushed to the OS on every write and
fsynced about once a second: after SIGKILL it holds everything written, after a
power cut everything up to the last second or so. It is an ordinary capture
with a possibly torn last record, which :func:`read_capture` ignores, so
``replay://`` and ``tactedge record --recover`` read it as it is.
"""

from __future__ import annotations

import json
import os
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from tactedge._atomic import fsync_dir, partial_path
from tactedge.errors import SourceError
from tactedge.geometry import SensorGeometry

__all__ = ["MAGIC", "CaptureWriter", "read_capture"]

MAGIC = b"TECAP\x00\x01\n"
FORMAT = "tactedge-capture/1"
_LEN = struct.Struct("<I")
_RECORD = struct.Struct("<dBI")
HID, BULK = 0, 1


class CaptureWriter:
    """Append raw chunks; ``commit()`` makes the file appear, ``abort()`` leaves nothing.

    The chunks go to ``journal`` (default ``partial_path(path)``), created new:
    an existing journal is the unfinished work of an earlier run and is never
    overwritten. ``path=None`` keeps a journal only, for a caller that removes it
    once the work it protects is safely written (``tactedge record`` without
    ``--capture``).
    """

    SYNC_S = 1.0  # fsync the journal at most this often: power loss costs about this much

    def __init__(self, path: str | os.PathLike[str] | None, geometry: SensorGeometry,
                 framing: str, meta: dict[str, Any] | None = None, *,
                 journal: str | os.PathLike[str] | None = None) -> None:
        if path is None and journal is None:
            raise ValueError("CaptureWriter needs a path or a journal")
        self.path = None if path is None else Path(path)
        self.journal = Path(journal) if journal is not None else partial_path(Path(str(path)))
        try:
            fd = os.open(self.journal, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError as exc:
            raise SourceError(f"{self.journal} exists: an unfinished capture is there") from exc
        except OSError as exc:
            raise SourceError(f"cannot create {self.journal}: {exc.strerror}") from exc
        self._f: IO[bytes] = os.fdopen(fd, "wb")
        self._t0: float | None = None
        self._synced = time.monotonic()
        self.records = 0
        header = json.dumps({"format": FORMAT, "framing": framing,
                             "geometry": geometry.to_dict(), **(meta or {})}).encode()
        self._f.write(MAGIC + _LEN.pack(len(header)) + header)
        self._sync()

    def __call__(self, t_host: float, raw: list[bytes] | bytes) -> None:
        if self._t0 is None:
            self._t0 = t_host
        t = t_host - self._t0
        chunks = [(HID, r) for r in raw] if isinstance(raw, list) else [(BULK, raw)]
        for kind, data in chunks:
            self._f.write(_RECORD.pack(t, kind, len(data)) + bytes(data))
            self.records += 1
        self._f.flush()  # in the OS now: a SIGKILL loses nothing
        if time.monotonic() - self._synced >= self.SYNC_S:
            self._sync()

    def _sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())
        self._synced = time.monotonic()

    def close(self) -> Path:
        """Make the journal durable and leave it where it is (the caller will recover it)."""
        if not self._f.closed:
            self._sync()
            self._f.close()
        return self.journal

    def commit(self) -> Path:
        if self.path is None:
            raise ValueError("a journal-only capture has no destination to commit to")
        self.close()
        os.replace(self.journal, self.path)
        fsync_dir(self.path.parent)
        return self.path

    def abort(self) -> None:
        if not self._f.closed:
            self._f.close()
        self.journal.unlink(missing_ok=True)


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
