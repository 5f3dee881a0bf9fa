"""cffi build scripts for the C preprocessing core, ``tactedge._core``, and the peak
microbenchmark, ``tactedge._peak`` (``csrc/tactedge_peak.c``: the MAC throughput one
core sustains, which ``tactedge bench`` turns into latency floors).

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


def _cdef(header: Path = HEADER) -> str:
    text = header.read_text(encoding="utf-8")
    try:
        start = text.index("/* cffi:begin */") + len("/* cffi:begin */")
        end = text.index("/* cffi:end */")
    except ValueError as exc:  # a broken header must not produce an empty module
        raise SystemExit(f"{header}: cffi markers missing") from exc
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


def _peak_compile_args() -> list[str]:
    # No -march either: each kernel names its instruction set in a target attribute and
    # runs only where CPUID says it can, so the module stays portable.
    if sys.platform == "win32":
        return ["/O2"]
    return ["-std=c99", "-O2", "-Wall", "-Wextra",
            "-Werror=implicit-function-declaration", "-Werror=incompatible-pointer-types"]


def _builder(module: str, header: Path, source: Path, args: list[str]) -> FFI:
    ffi = FFI()
    ffi.cdef(_cdef(header))
    ffi.set_source(
        module,
        f'#include "{header.name}"',
        # Relative paths: setuptools refuses absolute source paths in editable builds.
        sources=[str(source.relative_to(Path.cwd()))] if source.is_relative_to(Path.cwd())
        else [str(source)],
        include_dirs=[str(HERE)],
        extra_compile_args=args,
        libraries=[] if sys.platform == "win32" else ["m"],
        py_limited_api=True,
    )
    return ffi


_require_compiler()
ffibuilder = _builder("tactedge._core", HEADER, SOURCE, _compile_args())
peak_builder = _builder("tactedge._peak", HERE / "tactedge_peak.h", HERE / "tactedge_peak.c",
                        _peak_compile_args())

if __name__ == "__main__":
    ffibuilder.compile(verbose=True)
    peak_builder.compile(verbose=True)
