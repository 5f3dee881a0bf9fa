"""One BLAS thread while a head is fitted.

The fit is thousands of small products (a few hundred samples × a few hundred
dimensions × the classes). A multi-threaded OpenBLAS splits each across every
core and then waits for the slowest: on a robot whose cores also serve the
daemon, or any loaded machine, that is several times slower than one thread
(``docs/recalibration.md`` has the measurement). numpy has no call for it, so
the BLAS that numpy loaded is found among the process's shared objects and its
own ``set_num_threads`` is called; elsewhere (another BLAS, not Linux) nothing
changes.
"""

from __future__ import annotations

import ctypes
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["single_threaded"]

_PREFIXES = ("scipy_openblas", "openblas")
_SUFFIXES = ("64_", "")


def _controls() -> list[tuple[object, object]]:
    """``(set_num_threads, get_num_threads)`` of each OpenBLAS loaded in this process."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return []
    paths = sorted({line.split()[-1] for line in maps.splitlines()
                    if "openblas" in line.lower() and ".so" in line})
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix in _PREFIXES:
            for suffix in _SUFFIXES:
                setter = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                getter = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                if setter is not None and getter is not None:
                    setter.argtypes, setter.restype = [ctypes.c_int], None
                    getter.argtypes, getter.restype = [], ctypes.c_int
                    out.append((setter, getter))
                    break
            else:
                continue
            break
    return out


@contextmanager
def single_threaded() -> Iterator[int]:
    """Run the block with one BLAS thread; yields how many libraries were set."""
    controls = _controls()
    before = [getter() for _, getter in controls]  # type: ignore[operator]
    for setter, _ in controls:
        setter(1)  # type: ignore[operator]
    try:
        yield len(controls)
    finally:
        for (setter, _), n in zip(controls, before, strict=True):
            setter(n)  # type: ignore[operator]
