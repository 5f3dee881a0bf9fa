"""Measured figures for the bundle report and the bench: MACs, the CPU's peak, latency.

:func:`count_macs` reads the multiply-accumulate count off an ONNX graph's
shapes and attributes (Conv, ConvInteger/QLinearConv, Gemm, MatMul), so the number
printed is the one of the graph that runs, not of a formula that may drift from it.
A convolution's kernel taps that fall on its zero padding are not counted: they
multiply nothing the input holds, so a floor that included them would be one a
kernel skipping them could beat. :func:`peak_limits` turns MACs into the latency
floor the measured peak (:mod:`tactedge.machine.peak`) allows; ``docs/export.md``
carries the arithmetic.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError
from tactedge.machine.peak import MeasuredPeak
from tactedge.runtime.bundle import open_session

__all__ = [
    "conv_taps",
    "count_macs",
    "interleaved_ms",
    "latency_ms",
    "make_session",
    "peak_limits",
    "stable_softmax",
    "summarize_ms",
]


def stable_softmax(logits: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.float64]:
    """Row-wise softmax that cannot overflow: subtract the row maximum first."""
    z = np.asarray(logits, dtype=np.float64)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    out: npt.NDArray[np.float64] = e / e.sum(axis=-1, keepdims=True)
    return out


def conv_taps(size: int, out: int, kernel: int, stride: int = 1, dilation: int = 1,
              pad_begin: int = 0) -> int:
    """Of the ``out × kernel`` (output position, kernel tap) pairs of one convolution
    axis, how many read the input (``0 <= o·stride − pad_begin + k·dilation < size``)
    rather than its zero padding."""
    o = np.arange(out, dtype=np.int64)[:, None]
    k = np.arange(kernel, dtype=np.int64)[None, :]
    pos = o * stride - pad_begin + k * dilation
    return int(((pos >= 0) & (pos < size)).sum())


def _ints(node: Any, name: str, default: Sequence[int]) -> list[int]:
    for a in node.attribute:
        if a.name == name:
            return list(a.ints)
    return list(default)


def _pad_begins(node: Any, size: Sequence[int], out: Sequence[int], kernel: Sequence[int],
                strides: Sequence[int], dilations: Sequence[int]) -> list[int]:
    auto = next((a.s.decode() for a in node.attribute if a.name == "auto_pad"), "NOTSET")
    if auto in ("NOTSET", ""):
        return _ints(node, "pads", [0] * (2 * len(size)))[: len(size)]
    if auto == "VALID":
        return [0] * len(size)
    begins = []
    for n, o, k, st, d in zip(size, out, kernel, strides, dilations, strict=True):
        total = max(0, (o - 1) * st + (k - 1) * d + 1 - n)
        begins.append(total // 2 if auto == "SAME_UPPER" else total - total // 2)
    return begins


def _conv_macs(node: Any, x: tuple[int, ...], w: tuple[int, ...],
               y: tuple[int, ...]) -> tuple[int, int]:
    """(MACs on the input, MACs including the taps on zero padding) of one Conv node."""
    size, out, kernel = x[2:], y[2:], w[2:]
    nd = len(kernel)
    strides = _ints(node, "strides", [1] * nd)
    dilations = _ints(node, "dilations", [1] * nd)
    begins = _pad_begins(node, size, out, kernel, strides, dilations)
    real = math.prod(conv_taps(n, o, k, st, d, b) for n, o, k, st, d, b
                     in zip(size, out, kernel, strides, dilations, begins, strict=True))
    per_tap = y[0] * y[1] * w[1]  # batch × C_out × C_in / group
    return per_tap * real, math.prod(y) * math.prod(w[1:])


def count_macs(model: Any, batch: int = 1) -> dict[str, int]:
    """Multiply-accumulates of one forward pass at ``batch``: per op type (``"Conv"``,
    ``"Gemm"``) and ``"total"``, counting only the kernel taps that read the input;
    ``"padded_total"`` counts the taps on zero padding too (what a dense im2col
    multiplies).

    ``model``: an ``onnx.ModelProto`` or its serialized bytes. Shapes come from ONNX
    shape inference with the batch dimension fixed, so every form is counted the same way.
    """
    import onnx

    proto = onnx.load_from_string(model) if isinstance(model, bytes) else onnx.ModelProto()
    if not isinstance(model, bytes):
        proto.CopyFrom(model)
    proto, shapes = _shapes(proto, batch)
    out: dict[str, int] = {}
    padded = 0

    def add(op: str, n: int) -> None:
        out[op] = out.get(op, 0) + n

    for node in proto.graph.node:
        op = node.op_type
        if op in ("Conv", "ConvInteger", "QLinearConv"):
            w_name = node.input[3] if op == "QLinearConv" else node.input[1]
            x, w, y = (shapes.get(node.input[0]), shapes.get(w_name),
                       shapes.get(node.output[0]))
            if x is None or y is None or w is None:
                raise ConfigError(f"count_macs: no shape for {node.name or op}")
            real, dense = _conv_macs(node, x, w, y)
            add("Conv", real)
            padded += dense - real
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
    out["padded_total"] = out["total"] + padded
    return out


def _shapes(proto: Any, batch: int) -> tuple[Any, dict[str, tuple[int, ...]]]:
    """``proto`` shape-inferred with its batch dimension fixed at ``batch``, and every
    tensor's static shape (weights behind DequantizeLinear: their initializer's)."""
    from onnx import numpy_helper, shape_inference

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
    return proto, shapes


def peak_limits(macs: int, peak: MeasuredPeak) -> dict[str, float]:
    """The latency floor (ms) of ``macs`` at the measured peak, per precision, on 1 core
    and on all cores (perfect scaling assumed: a bound, not a forecast)."""
    out: dict[str, float] = {}
    for prec in ("fp32", "int8"):
        out[f"{prec}_1core_ms"] = round(peak.floor_ms(macs, prec, 1), 4)
        out[f"{prec}_{peak.cores}core_ms"] = round(peak.floor_ms(macs, prec, peak.cores), 4)
    return out


def make_session(model: bytes | str | Path, threads: int = 1, exact_int8: bool = False) -> Any:
    """An onnxruntime CPU session with exactly the robot's options
    (:func:`tactedge.runtime.bundle.session_options`): the latency the report and the
    bench measure is the latency of the session the runtime builds. ``exact_int8=True``
    where the runtime would avoid saturating int8 kernels too
    (``tactedge.runtime.saturation``)."""
    return open_session(model, threads, exact_int8, where=str(model) if isinstance(
        model, (str, Path)) else "<bytes>", refusal="onnxruntime cannot load the model")


def interleaved_ms(
    calls: list[Callable[[], object]], repeats: int, chunk: int = 10, warmup: int = 3,
    alternate: bool = False,
) -> list[npt.NDArray[np.float64]]:
    """Wall times (ms) of each call, ``repeats`` each, taken round-robin in chunks, so
    that load from other processes falls on every call alike (the machine is shared).
    ``alternate``: every other round runs the calls in reverse order, so that none
    always runs right after another (whose data then fill the caches)."""
    if repeats < 1:
        raise ConfigError(f"repeats must be >= 1, got {repeats}")
    for c in calls:
        for _ in range(warmup):
            c()
    times: list[list[float]] = [[] for _ in calls]
    done, rnd = 0, 0
    while done < repeats:
        n = min(chunk, repeats - done)
        order = list(enumerate(calls))
        if alternate and rnd % 2:
            order.reverse()
        rnd += 1
        for i, c in order:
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
