"""The multiply-accumulate throughput one core of this machine
sustains, measured, and the latency floor it puts under a model.

The C microbenchmark ``tactedge._peak`` (``csrc/tactedge_peak.c``) runs independent
chains of one vector instruction per kernel: fp32 FMA (AVX-512, AVX2, portable C)
and the int8 dot product (AMX-INT8 TDPBUSD, AVX-512 VNNI / AVX-VNNI VPDPBUSD, the
VPMADDUBSW + VPMADDWD sequence onnxruntime runs without VNNI, portable C). Which
kernels run is decided at run time from CPUID and the OS's state mask, so the
figure is this CPU's, not a table's. Each kernel is timed ``repeats`` times for
about ``target_s`` each and its best run kept: the peak is what the core can do,
and on a shared machine the best of several short runs is the one least disturbed
by other processes. The load average before and after is recorded beside it: a
loaded machine measures a low peak, so the floor computed from it comes out too
high, and a model timed in a quieter moment can then land under it (the bench flags
that; run it again on a quiet machine before trusting either figure).

``floor_ms(macs, precision, threads)``: ``macs`` at the best kernel of that
precision, on ``min(threads, cores)`` cores assumed to scale perfectly — a bound no
run can beat. :func:`tactedge.export.report.count_macs` gives the MACs.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from typing import Any

from tactedge.errors import BenchmarkError, ConfigError
from tactedge.machine import cpu_label

__all__ = ["KERNELS", "PEAK_VERSION", "KernelRate", "MeasuredPeak", "measure_peak"]

#: The microbenchmark version this wrapper was written against (TE_PEAK_VERSION).
PEAK_VERSION = 10000

#: Kernel id (enum te_peak_kernel) → (precision, what it runs).
KERNELS: dict[int, tuple[str, str]] = {
    0: ("fp32", "portable C"),
    1: ("fp32", "AVX2 FMA"),
    2: ("fp32", "AVX-512 FMA"),
    3: ("int8", "portable C"),
    4: ("int8", "AVX2 VPMADDUBSW+VPMADDWD"),
    5: ("int8", "AVX-512BW VPMADDUBSW+VPMADDWD"),
    6: ("int8", "AVX-VNNI VPDPBUSD"),
    7: ("int8", "AVX-512 VNNI VPDPBUSD"),
    8: ("int8", "AMX-INT8 TDPBUSD"),
}
PRECISIONS = ("fp32", "int8")


def _lib() -> Any:
    try:  # built by setup.py; where it is not, the bench says how to build it
        from tactedge import _peak
    except ImportError as exc:
        raise BenchmarkError(
            f"the peak microbenchmark tactedge._peak is not built ({exc}); rebuild with "
            "`pip install -e . --no-build-isolation` (a C compiler is needed)") from exc
    found = int(_peak.lib.te_peak_version())
    if found != PEAK_VERSION:
        raise BenchmarkError(
            f"tactedge._peak is stale (version {found}, expected {PEAK_VERSION}); rebuild "
            "with `pip install -e . --no-build-isolation`")
    return _peak


@dataclass(frozen=True)
class KernelRate:
    """One kernel's throughput on one core, in GMAC/s: best and median of ``runs``."""

    kernel: str
    precision: str
    best_gmacs: float
    median_gmacs: float
    runs: int


@dataclass(frozen=True)
class MeasuredPeak:
    """The best measured throughput per precision on one core, and how it was taken."""

    cpu: str
    cores: int
    fp32_gmacs: float
    int8_gmacs: float
    fp32_kernel: str
    int8_kernel: str
    kernels: tuple[KernelRate, ...]
    loadavg_before: tuple[float, float, float]
    loadavg_after: tuple[float, float, float]
    seconds: float

    def gmacs(self, precision: str) -> float:
        if precision not in PRECISIONS:
            raise ConfigError(f"no peak for precision {precision!r} (fp32 | int8)")
        return self.fp32_gmacs if precision == "fp32" else self.int8_gmacs

    def floor_ms(self, macs: int, precision: str, threads: int = 1) -> float:
        """The least time ``macs`` can take at this peak on ``min(threads, cores)`` cores.

        An int8 graph is bounded by the faster of the two peaks: in a QDQ graph a Conv
        may run in either precision (and where int8 has no fast path, fp32 is faster)."""
        if macs < 0 or threads < 1:
            raise ConfigError(f"need macs >= 0 and threads >= 1, got {macs}, {threads}")
        rate = self.gmacs(precision)
        if precision == "int8":
            rate = max(rate, self.fp32_gmacs)
        return macs / (rate * 1e9 * min(threads, self.cores)) * 1e3

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["kernels"] = [asdict(k) for k in self.kernels]
        return d


def _loadavg() -> tuple[float, float, float]:
    try:
        a, b, c = os.getloadavg()
    except (AttributeError, OSError):  # no load average on this platform (Windows)
        return (float("nan"),) * 3
    return (round(a, 2), round(b, 2), round(c, 2))


def _rate(lib: Any, ffi: Any, kernel: int, target_s: float, repeats: int) -> KernelRate:
    sink = ffi.new("int64_t *")
    iters = 256
    while True:  # calibrate: double until one run takes a quarter of the target
        t0 = time.perf_counter()
        lib.te_peak_run(kernel, iters, sink)
        dt = time.perf_counter() - t0
        if dt >= target_s / 4 or iters >= 1 << 40:
            break
        iters *= 2
    iters = max(1, int(iters * target_s / max(dt, 1e-9)))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        macs = int(lib.te_peak_run(kernel, iters, sink))
        rates.append(macs / (time.perf_counter() - t0) / 1e9)
    rates.sort()
    precision, name = KERNELS[kernel]
    return KernelRate(name, precision, round(rates[-1], 2), round(rates[len(rates) // 2], 2),
                      repeats)


def measure_peak(target_s: float = 0.005, repeats: int = 21) -> MeasuredPeak:
    """Time every kernel this CPU can run on one core (see the module docstring)."""
    if target_s <= 0 or repeats < 1:
        raise ConfigError(f"need target_s > 0 and repeats >= 1, got {target_s}, {repeats}")
    mod = _lib()
    lib, ffi = mod.lib, mod.ffi
    before, t0 = _loadavg(), time.perf_counter()
    rates = tuple(_rate(lib, ffi, k, target_s, repeats) for k in KERNELS
                  if lib.te_peak_supported(k))
    best = {p: max((r for r in rates if r.precision == p), key=lambda r: r.best_gmacs)
            for p in PRECISIONS}  # the portable kernels always run: never empty
    return MeasuredPeak(
        cpu=cpu_label(), cores=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else (os.cpu_count() or 1),
        fp32_gmacs=best["fp32"].best_gmacs, int8_gmacs=best["int8"].best_gmacs,
        fp32_kernel=best["fp32"].kernel, int8_kernel=best["int8"].kernel, kernels=rates,
        loadavg_before=before, loadavg_after=_loadavg(),
        seconds=round(time.perf_counter() - t0, 2))
