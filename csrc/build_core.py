"""cffi build script for the C preprocessing core (placeholder until the core lands)."""

from pathlib import Path

from cffi import FFI

HERE = Path(__file__).resolve().parent

ffibuilder = FFI()
ffibuilder.cdef("int te_version(void);")
ffibuilder.set_source(
    "tactedge._core",
    "static int te_version(void) { return 1; }",
)

if __name__ == "__main__":
    ffibuilder.compile(verbose=True)
