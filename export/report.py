"""Measured figures for the bundle report and the bench: MACs, the CPU's peak, latency.

:func:`count_macs` reads the multiply-accumulate count off an ONNX graph's
shapes (Conv, ConvInteger/QLinearConv, Gemm, MatMul), so the number printed is
the one of the graph that runs, not of a formula that may drift from it.
:func:`peak_limits` turns MACs into the latency floor a CPU's vector units allow;
``docs/export.md`` carries the arithmetic.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import BundleCorruptError, ConfigError

__all__ = [
    "CpuPeak",
    "count_macs",
    "cpu_peak",
    "interleaved_ms",
    "latency_ms",
    "make_session",
    "peak_limits",
    "stable_softmax",
    "summarize_ms",
]

# Per-core multiply-accumulates per cycle the vector units sustain (two 512-bit ports):
# fp32 FMA: 2 × 16 lanes; int8 AVX-512 VNNI VPDPBUSD: 2 × 64 (u8×s8 → s32).
FP32_MACS_PER_CYCLE = 32
INT8_VNNI_MACS_PER_CYCLE = 128


def stable_softmax(logits: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.float64]:
    """Row-wise softmax that cannot overflow: subtract the row maximum first."""
    z = np.asarray(logits, dtype=np.float64)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    out: npt.NDArray[np.float64] = e / e.sum(axis=-1, keepdims=True)
    return out


def count_macs(model: Any, batch: int = 1) -> dict[str, int]:
    """Multiply-accumulates of one forward pass at ``batch``, per op type and ``"total"``.

    ``model``: an ``onnx.ModelProto`` or its serialized bytes. Shapes come from ONNX
    shape inference with the batch dimension fixed, so every form is counted the same way.
    """
    import onnx
    from onnx import numpy_helper, shape_inference

    proto = onnx.load_from_string(model) if isinstance(model, bytes) else onnx.ModelProto()
    if not isinstance(model, bytes):
        proto.CopyFrom(model)
    for vi in proto.graph.input:
        dims = vi.type.tensor_type.shape.dim
        if dims and dims[0].dim_param:
            dims[0].dim_value = batch
    proto = shape_inference.infer_shapes(proto, data_prop=True)
    shapes: dict[str, tuple[int, ...]] = {}
    for vi in list(proto.graph.value_info) + list(proto.graph.input) + list(proto.graph.output):
        dims = vi.type.tensor_type.shape.dim
        if all(d.HasField("dim_value") for d in dims):
            shapes[vi.name] = tuple(int(d.dim_value) for d in dims)
    for init in proto.graph.initializer:
        shapes[init.name] = tuple(numpy_helper.to_array(init).shape)
    # Weights behind DequantizeLinear (QDQ graphs) have the initializer's shape.
    for node in proto.graph.node:
        if node.op_type == "DequantizeLinear" and node.input[0] in shapes:
            shapes.setdefault(node.output[0], shapes[node.input[0]])

    out: dict[str, int] = {}

    def add(op: str, n: int) -> None:
        out[op] = out.get(op, 0) + n

    for node in proto.graph.node:
        op = node.op_type
        if op in ("Conv", "ConvInteger", "QLinearConv"):
            w_name = node.input[3] if op == "QLinearConv" else node.input[1]
            y = shapes.get(node.output[0])
            w = shapes.get(w_name)
            if y is None or w is None:
                raise ConfigError(f"count_macs: no shape for {node.name or op}")
            add("Conv", math.prod(y) * math.prod(w[1:]))
        elif op in ("Gemm", "MatMul", "QGemm", "MatMulInteger", "QLinearMatMul"):
            a = shapes.get(node.input[0])
            y = shapes.get(node.output[0])
            if a is None or y is None:
                raise ConfigError(f"count_macs: no shape for {node.name or op}")
            k = a[-1]
            if op == "Gemm" and any(a.name == "transA" and a.i for a in node.attribute):
                k = a[-2]
            add("Gemm", math.prod(y) * k)
    out["total"] = sum(out.values())
    return out


@dataclass(frozen=True)
class CpuPeak:
    """What this CPU's vector units allow: assumed clock, cores, MACs per cycle per core."""

    model_name: str
    clock_ghz: float
    cores: int
    fp32_macs_per_cycle: int
    int8_macs_per_cycle: int
    vnni: bool
    amx: bool

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def cpu_peak(cpuinfo: Path = Path("/proc/cpuinfo")) -> CpuPeak:
    """The clock (``cpu MHz`` of /proc/cpuinfo: the nominal clock; turbo may go higher),
    cores available to this process, and the per-cycle MACs assumed for each precision."""
    name, mhz = "unknown", 0.0
    flags: set[str] = set()
    try:
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            key, value = key.strip(), value.strip()
            if key == "model name" and name == "unknown":
                name = value
            elif key == "cpu MHz" and not mhz:
                mhz = float(value)
            elif key == "flags" and not flags:
                flags = set(value.split())
    except (OSError, ValueError):
        pass
    vnni = "avx512_vnni" in flags
    int8 = INT8_VNNI_MACS_PER_CYCLE if vnni else INT8_VNNI_MACS_PER_CYCLE // 2
    return CpuPeak(
        model_name=name,
        clock_ghz=round(mhz / 1000.0, 3),
        cores=len(os.sched_getaffinity(0)),
        fp32_macs_per_cycle=FP32_MACS_PER_CYCLE if "avx512f" in flags else FP32_MACS_PER_CYCLE // 2,
        int8_macs_per_cycle=int8,
        vnni=vnni,
        amx="amx_int8" in flags,
    )


def peak_limits(macs: int, peak: CpuPeak) -> dict[str, float]:
    """The latency floor (ms) of ``macs`` at peak, per precision, on 1 core and on all cores."""
    hz = peak.clock_ghz * 1e9
    if hz <= 0:
        return {}
    out: dict[str, float] = {}
    for prec, per_cycle in (("fp32", peak.fp32_macs_per_cycle), ("int8", peak.int8_macs_per_cycle)):
        one = macs / (hz * per_cycle) * 1e3
        out[f"{prec}_1core_ms"] = round(one, 4)
        out[f"{prec}_{peak.cores}core_ms"] = round(one / peak.cores, 4)
    return out


def make_session(model: bytes | str | Path, threads: int = 1, exact_int8: bool = False) -> Any:
    """An onnxruntime CPU session with exactly the robot's options
    (:func:`tactedge.runtime.bundle.session_options`): the latency the report and the
    bench measure is the latency of the session the runtime builds. ``exact_int8=True``
    where the runtime would avoid saturating int8 kernels too
    (``tactedge.runtime.saturation``)."""
    import onnxruntime as ort

    from tactedge.runtime.bundle import session_options

    so = session_options(threads, exact_int8)
    src = str(model) if isinstance(model, Path) else model
    try:
        return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors
        raise BundleCorruptError(f"onnxruntime cannot load the model: {exc}") from exc


def interleaved_ms(
    calls: list[Callable[[], object]], repeats: int, chunk: int = 10, warmup: int = 3
) -> list[npt.NDArray[np.float64]]:
    """Wall times (ms) of each call, ``repeats`` each, taken round-robin in chunks, so
    that load from other processes falls on every call alike (the machine is shared)."""
    if repeats < 1:
        raise ConfigError(f"repeats must be >= 1, got {repeats}")
    for c in calls:
        for _ in range(warmup):
            c()
    times: list[list[float]] = [[] for _ in calls]
    done = 0
    while done < repeats:
        n = min(chunk, repeats - done)
        for i, c in enumerate(calls):
            for _ in range(n):
                t0 = time.perf_counter()
                c()
                times[i].append((time.perf_counter() - t0) * 1e3)
        done += n
    return [np.asarray(t) for t in times]


def summarize_ms(times: npt.NDArray[np.float64]) -> dict[str, float]:
    """p50 / p99 / mean of wall times in ms."""
    return {
        "p50": round(float(np.percentile(times, 50)), 4),
        "p99": round(float(np.percentile(times, 99)), 4),
        "mean": round(float(times.mean()), 4),
    }


def latency_ms(
    fn: Callable[[], object], repeats: int = 200, warmup: int = 10
) -> dict[str, float]:
    """p50 / p99 / mean wall time of ``fn()`` in milliseconds."""
    return summarize_ms(interleaved_ms([fn], repeats, warmup=warmup)[0])
