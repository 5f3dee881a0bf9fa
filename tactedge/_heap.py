"""The C heap of this process: what glibc's allocator keeps and what it gives back.

Two opposite needs, one per side of the project:

* **Training keeps freed memory** (:func:`keep_freed_memory`). A training step
  allocates and frees the same large tensors every step (a JEPA batch of the
  ``cpu`` profile has activations of 125 MB). glibc serves every block above its
  mmap threshold (at most 32 MB) with a fresh ``mmap`` and unmaps it on free, so
  each step faults in and zeroes every page again: 100 000 page faults a second
  and 40 % of a JEPA pretraining's CPU time spent in the kernel, measured on a
  Zen 4 EPYC VM. With mmap off and the heap never trimmed, freed blocks are
  reused as they are: the same epoch in 22 s instead of 37–41 s, bit for bit the
  same weights, for about 50 % more peak RSS (the heap keeps its high-water
  mark). ``bench/heap.py`` measures it per method side by side.
  ``TACTEDGE_KEEP_FREED_MEMORY=0`` leaves glibc's defaults alone.
* **The daemon gives freed memory back** (:func:`trim`) after a reload, so that
  a long-running process does not keep the high-water mark of two models.

Elsewhere than glibc (musl, macOS) both are no-ops.
"""

from __future__ import annotations

import ctypes
import os
from typing import Any

__all__ = ["KEEP_ENV", "freed_memory", "keep_freed_memory", "trim"]

KEEP_ENV = "TACTEDGE_KEEP_FREED_MEMORY"
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # glibc's <malloc.h>
_INT_MAX = 2**31 - 1
_kept = False


def _glibc() -> Any | None:
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 - glibc only: musl has a mallopt that does nothing
        return libc
    except (OSError, AttributeError):
        return None


def keep_freed_memory() -> bool:
    """Make glibc reuse freed blocks instead of unmapping them (see the module docstring).

    For a process that trains: call it before the training loop. Idempotent; returns
    whether freed memory is now kept (False without glibc or with ``KEEP_ENV=0``)."""
    global _kept
    if _kept:
        return True
    if os.environ.get(KEEP_ENV, "1").strip() == "0":
        return False
    libc = _glibc()
    if libc is None:
        return False
    # mmap off: every block comes from the heap (a failed brk still falls back to
    # mmap inside glibc); trim threshold at its maximum: the heap's top is never
    # handed back between steps.
    _kept = bool(libc.mallopt(_M_MMAP_MAX, 0) == 1
                 and libc.mallopt(_M_TRIM_THRESHOLD, _INT_MAX) == 1)
    return _kept


def freed_memory() -> str:
    """For a run's timing record: ``"kept"`` after :func:`keep_freed_memory`, else
    ``"returned"`` (glibc's defaults, or no glibc)."""
    return "kept" if _kept else "returned"


def trim() -> None:
    """Hand the heap's free memory back to the system (glibc's ``malloc_trim``)."""
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)
