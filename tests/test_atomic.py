"""Atomic writes keep ordinary file modes without touching the process umask."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from tactedge import _atomic


def test_atomic_write_never_changes_the_umask(tmp_path: Path, monkeypatch) -> None:
    # os.umask can only be read by setting it; in a threaded process (the daemon) a
    # socket or file created by another thread meanwhile would get the wrong mode.
    def forbidden(mask: int) -> int:
        raise AssertionError(f"os.umask({mask:o}) called in a running process")

    monkeypatch.setattr(os, "umask", forbidden)
    target = tmp_path / "f.bin"
    _atomic.atomic_write_bytes(target, b"abc")
    assert target.read_bytes() == b"abc"
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~_atomic.process_umask()


@pytest.mark.parametrize("mask", ["027", "002"])
def test_process_umask_reads_the_real_umask(mask: str) -> None:
    # set after import: the live value is read, not the one remembered at import
    code = (
        f"import os; from tactedge import _atomic; os.umask(0o{mask}); "
        "print(oct(_atomic.process_umask()))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == oct(int(mask, 8))


def test_without_proc_the_umask_at_import_is_used(monkeypatch) -> None:
    real_open = open

    def no_proc(path, *a, **k):  # type: ignore[no-untyped-def]
        if str(path) == "/proc/self/status":
            raise FileNotFoundError(path)
        return real_open(path, *a, **k)

    monkeypatch.setattr("builtins.open", no_proc)
    assert _atomic.process_umask() == _atomic._UMASK_AT_IMPORT
