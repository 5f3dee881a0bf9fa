"""cffi build script for the C preprocessing core, ``tactedge._core``.

The cdef is the marked block of ``csrc/tactedge_core.h`` (one header holds
every declaration). Flags are portable (no ``-march``) so a wheel built here
runs on any x86-64/arm64 machine; ``-O3`` lets gcc/clang auto-vectorize the
per-taxel loops. ``-ffp-contract=off`` keeps the arithmetic operation for
operation equal to the numpy reference (no fused multiply-add).

A missing compiler or a compiler error stops the build with a message that
says so: there is no silent fallback at build time. Where no compiler can
exist, ``TACTEDGE_BUILD_C=0`` (read by setup.py) installs without the core; at
import time ``tactedge.preprocess`` then falls back to numpy *with a warning*.
"""

from __future__ import annotations

import os
import shlex
import shutil
import sys
from pathlib import Path

from cffi import FFI

HERE = Path(__file__).resolve().parent
HEADER = HERE / "tactedge_core.h"
SOURCE = HERE / "tactedge_core.c"


def _cdef() -> str:
    text = HEADER.read_text(encoding="utf-8")
    try:
        start = text.index("/* cffi:begin */") + len("/* cffi:begin */")
        end = text.index("/* cffi:end */")
    except ValueError as exc:  # a broken header must not produce an empty module
        raise SystemExit(f"{HEADER}: cffi markers missing") from exc
    return text[start:end]


def _compile_args() -> list[str]:
    if sys.platform == "win32":
        return ["/O2", "/fp:precise"]
    # -fno-trapping-math / -fno-math-errno change no result (no FP traps or errno
    # are used); they let gcc if-convert and vectorize the NaN-policy selects.
    return ["-std=c99", "-O3", "-ffp-contract=off", "-fno-trapping-math", "-fno-math-errno",
            "-Wall", "-Wextra",
            "-Werror=implicit-function-declaration", "-Werror=incompatible-pointer-types"]


def _require_compiler() -> None:
    if sys.platform == "win32":
        return  # MSVC is located by setuptools itself
    cc = shlex.split(os.environ.get("CC", "") or "cc")[0]
    if shutil.which(cc) is None and shutil.which("gcc") is None and shutil.which("clang") is None:
        raise SystemExit(
            f"tactedge: no C compiler found (tried {cc!r}, gcc, clang) to build the C core "
            "tactedge._core. Install one (e.g. `apt install gcc`), or set TACTEDGE_BUILD_C=0 "
            "to install without it and run on the slower numpy reference."
        )


_require_compiler()
ffibuilder = FFI()
ffibuilder.cdef(_cdef())
ffibuilder.set_source(
    "tactedge._core",
    '#include "tactedge_core.h"',
    # Relative paths: setuptools refuses absolute source paths in editable builds.
    sources=[str(SOURCE.relative_to(Path.cwd()))] if SOURCE.is_relative_to(Path.cwd())
    else [str(SOURCE)],
    include_dirs=[str(HERE)],
    extra_compile_args=_compile_args(),
    libraries=[] if sys.platform == "win32" else ["m"],
    py_limited_api=True,
)

if __name__ == "__main__":
    ffibuilder.compile(verbose=True)
