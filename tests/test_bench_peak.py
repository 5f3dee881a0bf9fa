"""The peak microbenchmark: the C module, its run-time kernel choice, the floor
arithmetic, and the bench's flag for a measurement under its floor."""

from __future__ import annotations

import argparse
import contextlib
import io
import json

import pytest

from tactedge.bench.model import Variant, check_floors
from tactedge.errors import ConfigError
from tactedge.machine.peak import KERNELS, PEAK_VERSION, KernelRate, MeasuredPeak, measure_peak

_peak = pytest.importorskip("tactedge._peak")


def test_the_compiled_module_is_the_one_this_wrapper_expects() -> None:
    assert _peak.lib.te_peak_version() == PEAK_VERSION
    assert _peak.lib.TE_PEAK_KERNELS == len(KERNELS)


def test_unsupported_kernels_run_nothing_and_portable_ones_always_run() -> None:
    lib, ffi = _peak.lib, _peak.ffi
    sink = ffi.new("int64_t *")
    assert lib.te_peak_supported(0) == 1 and lib.te_peak_supported(3) == 1
    assert lib.te_peak_run(len(KERNELS), 10, sink) == 0  # no such kernel
    assert lib.te_peak_supported(-1) == 0
    for k in KERNELS:
        done = lib.te_peak_run(k, 10, sink)
        assert done == (10 * lib.te_peak_macs_per_iter(k) if lib.te_peak_supported(k) else 0)


def test_kernels_follow_the_cpu_flags() -> None:
    """What CPUID reports matches what the kernel (Linux) reports in /proc/cpuinfo."""
    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo") as f:
            flags = set(next(line for line in f if line.startswith("flags")).split(":")[1].split())
    except (OSError, StopIteration):
        pytest.skip("no /proc/cpuinfo flags")
    lib = _peak.lib
    assert bool(lib.te_peak_supported(1)) == ({"avx2", "fma"} <= flags)
    assert bool(lib.te_peak_supported(2)) == ("avx512f" in flags)
    assert bool(lib.te_peak_supported(4)) == ("avx2" in flags)
    assert bool(lib.te_peak_supported(7)) == ({"avx512f", "avx512_vnni"} <= flags)


def test_measure_peak_reports_the_best_kernel_of_each_precision() -> None:
    peak = measure_peak(target_s=0.001, repeats=2)
    names = {k.kernel for k in peak.kernels}
    assert {"portable C"} <= names
    for prec in ("fp32", "int8"):
        best = max((k for k in peak.kernels if k.precision == prec), key=lambda k: k.best_gmacs)
        assert peak.gmacs(prec) == best.best_gmacs > 0
        assert best.kernel == (peak.fp32_kernel if prec == "fp32" else peak.int8_kernel)
    assert all(k.best_gmacs >= k.median_gmacs for k in peak.kernels)
    assert len(peak.loadavg_before) == 3 and peak.cores >= 1
    json.dumps(peak.to_dict())  # plain JSON


def _peak_of(fp32: float, int8: float, cores: int = 2) -> MeasuredPeak:
    rates = (KernelRate("a", "fp32", fp32, fp32, 1), KernelRate("b", "int8", int8, int8, 1))
    return MeasuredPeak("cpu", cores, fp32, int8, "a", "b", rates, (0.0,) * 3, (0.0,) * 3, 0.0)


def test_floor_arithmetic() -> None:
    peak = _peak_of(fp32=50.0, int8=200.0, cores=2)
    assert peak.floor_ms(100_000_000, "fp32") == pytest.approx(2.0)  # 1e8 / 50e9 s
    assert peak.floor_ms(100_000_000, "int8") == pytest.approx(0.5)
    assert peak.floor_ms(100_000_000, "int8", threads=4) == pytest.approx(0.25)  # 2 cores
    # int8 without a fast path: fp32's FMA bounds it
    assert _peak_of(50.0, 20.0).floor_ms(100_000_000, "int8") == pytest.approx(2.0)
    with pytest.raises(ConfigError):
        peak.floor_ms(1, "fp16")
    with pytest.raises(ConfigError):
        peak.floor_ms(1, "fp32", threads=0)


def _timed(name: str, precision: str, p50: float) -> Variant:
    v = Variant(name, precision, lambda t: (lambda x: x), 0)
    v.results["latency_ms"] = {"1t": {"p50": p50, "p99": p50}, "2t": {"p50": p50, "p99": p50}}
    return v


def test_the_bench_flags_a_variant_faster_than_its_floor() -> None:
    pytest.importorskip("onnx")
    from test_export_macs import _padded_net  # 1752 MACs at batch 1

    peak = _peak_of(fp32=1e-3, int8=1e-3, cores=1)  # 1 MMAC/s: floor 1.752 ms
    slow, fast = _timed("ORT fp32", "fp32", 2.0), _timed("bundle", "bundle", 1.0)
    slow.model = fast.model = _padded_net()
    torch_eager = _timed("torch eager fp32", "fp32", 1.7)  # counted on the fp32 graph
    below = check_floors([slow, torch_eager, fast], peak, "int8")
    assert slow.results["macs"] == torch_eager.results["macs"] == 1752
    assert slow.results["floor_ms"]["1t"] == pytest.approx(1.752)
    assert slow.results["vs_floor"]["1t"] == pytest.approx(2.0 / 1.752, abs=0.01)
    assert [(b["variant"], b["threads"]) for b in below] == [
        ("torch eager fp32", 1), ("torch eager fp32", 2), ("bundle", 1), ("bundle", 2)]


def test_bench_peak_command_prints_json() -> None:
    from tactedge.commands import bench

    out = io.StringIO()
    args = argparse.Namespace(target="peak", json=True, repeats=2)
    with contextlib.redirect_stdout(out):
        assert bench.run(args) == 0
    doc = json.loads(out.getvalue())
    assert doc["fp32_gmacs"] > 0 and doc["int8_gmacs"] > 0
    assert doc["int8_kernel"] in {name for _, name in KERNELS.values()}
