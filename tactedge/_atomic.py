"""Atomic file writes: readers see the old file or the new one, never half of one.

The one implementation every room uses (datasets, runs, bundles, plots): a
temporary file in the destination's folder, fsync, ``os.replace``, then an
fsync of the folder so the rename itself survives a power cut.

``check_writable`` is the check a command makes on its output paths *before*
doing the work (a recording, a training run): the write at the end must not be
the first time anyone learns that the folder is read-only.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from tactedge._cli_types import check_output_file

__all__ = [
    "atomic_file", "atomic_write_bytes", "atomic_write_text", "check_writable", "fsync_dir",
    "partial_path", "process_umask",
]


def partial_path(path: str | os.PathLike[str]) -> Path:
    """Where a file that grows over minutes lives until it is complete: ``NAME.partial``.

    Visible on purpose (not a hidden temp name): after a crash it is what is left
    of the work, and the user can see it and recover it.
    """
    p = Path(path)
    return p.with_name(p.name + ".partial")


def check_writable(path: str | os.PathLike[str], force: bool = False,
                   what: str = "") -> Path:
    """Refuse now, in one line, an output that :func:`atomic_file` could not write later
    (the rule of :func:`tactedge._cli_types.check_output_file`); raises ``ConfigError``."""
    return check_output_file(path, force, what)


def fsync_dir(folder: Path) -> None:
    """Persist a rename in ``folder`` (POSIX); a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask_by_setting() -> int:
    # os.umask can only be read by setting it: never do this once threads run (a file or
    # socket another thread creates in between would get mode 0666/0777).
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# Read once at import time, when the importing (main) thread is normally the only one.
_UMASK_AT_IMPORT = _umask_by_setting()


def process_umask() -> int:
    """The process umask, read without changing it (``/proc/self/status`` on Linux).

    Where the kernel does not report it (other systems, Linux before 4.7) this is the
    umask at import time: nothing in tactedge changes the umask afterwards.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return _UMASK_AT_IMPORT


@contextmanager
def atomic_file(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file that replaces ``path`` only if the block completes.

    The file gets the permissions a plain ``open`` would give it (``0666 & ~umask``,
    not mkstemp's 0600): datasets, bundles and plots are ordinary files that a
    service account or another user may need to read.
    """
    if "w" not in mode:
        raise ValueError(f"atomic_file writes a new file; mode {mode!r} has no 'w'")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        try:
            os.fchmod(fd, 0o666 & ~process_umask())
        except (AttributeError, OSError):
            pass  # platforms without fchmod keep mkstemp's mode
        encoding = None if "b" in mode else "utf-8"
        with os.fdopen(fd, mode, encoding=encoding) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(target.parent)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_file(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_file(path, "w") as f:
        f.write(text)
