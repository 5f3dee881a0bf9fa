"""The int8 first layer: a 12-bit input split, error-compensating rounding, a compact band.

Measured on the shipped model (``docs/export.md``): with plain QDQ the first
convolution causes most of the int8/fp32 disagreement. Two errors add up there,
each about as large as the other: the window itself rounded to 8 bits (a texture is
a small ripple on a large pressure) and the first layer's 75 taps per filter rounded
to nearest. The remedies, all exact in float and cheap on the CPU:

* **Input split** (:class:`InputGrid`): the graph computes ``xh``, the window on the
  uint8 grid the first convolution's input is quantized to, and the residual
  ``r = x - xh`` amplified by ``gain``, and feeds ``[xh, gain·r]`` to a convolution
  with twice the input channels and weights ``[W, W/gain]``. In float this is the
  same function; in int8 the input keeps ``8 + log2(gain)`` bits, for one more
  int8 GEMM of the first layer's size.
* **GPTQ rounding** (:func:`gptq_round`): the first layer's int8 weights are rounded
  one column at a time, each rounding error compensated on the columns still to come
  through the inverse of the input second moment ``H = E[p pᵀ]`` (Frantar et al.,
  2023), measured on calibration windows exactly as the int8 convolution sees them.
  The scales stay those onnxruntime chose; only the integers change.
* **Compact band** (:func:`pack_banded`): the taxel-major first layer is banded
  (each taxel sees its ``kx`` neighbours). The bundle stores only the band and a
  few reshape nodes that rebuild the full int8 tensor; onnxruntime folds them at
  session start, so the running graph is unchanged and the file is smaller.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError, ExportError

__all__ = ["Band", "InputGrid", "conv_hessian", "gptq_round", "pack_banded", "unpack_banded"]

F32 = npt.NDArray[np.float32]
_QMAX = 255  # uint8 activations
_WMAX = 127  # symmetric int8 weights


@dataclass(frozen=True)
class InputGrid:
    """The uint8 grid of the first convolution's input and the residual's gain.

    ``scale`` and ``zero_point`` are fixed before quantization (the quantizer is told
    to use exactly these for the split tensor), so ``xh`` lies on the grid and the
    amplified residual ``gain·r`` (at most ``scale/2`` before the gain) lands on it
    within ``±(gain/2 + 1)`` steps of the zero point.

    ``qmax``: the grid's top, 127 (7 bits, the default) or 255. On CPUs without VNNI
    onnxruntime sums each pair of uint8×int8 products in a saturating 16-bit lane;
    inputs up to 127 against weights up to 127 keep every pair under 2¹⁵
    (``2·127·127 = 32258``), inputs up to 255 do not (``tactedge.runtime.saturation``).
    A 7-bit grid with twice the gain keeps the input's resolution: ``7 + log2(32)``
    bits against ``8 + log2(16)``.
    """

    scale: float
    zero_point: int
    gain: int
    qmax: int = 127

    def __post_init__(self) -> None:
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ConfigError(f"input grid scale must be finite and > 0, got {self.scale}")
        if self.gain < 2 or self.gain & (self.gain - 1):
            raise ConfigError(f"residual gain must be a power of two >= 2, got {self.gain}")
        if self.qmax not in (127, _QMAX):
            raise ConfigError(f"input grid qmax must be 127 (7 bits) or {_QMAX}, got {self.qmax}")
        m = self.margin
        if not m <= self.zero_point <= self.qmax - m:
            raise ConfigError(f"zero point {self.zero_point} leaves no room for the residual "
                              f"(needs {m} steps either side)")

    @property
    def margin(self) -> int:
        """Grid steps the amplified residual may take either side of the zero point."""
        return self.gain // 2 + 1

    @classmethod
    def fit(cls, windows: F32, gain: int = 32, qmax: int = 127) -> InputGrid:
        """MinMax over ``windows`` (as onnxruntime's calibrator does), widened where
        needed so the residual fits around the zero point."""
        x = np.asarray(windows, dtype=np.float64)
        if x.size == 0 or not np.isfinite(x).all():
            raise ConfigError("input grid: calibration windows must be non-empty and finite")
        lo, hi = min(float(x.min()), 0.0), max(float(x.max()), 0.0)
        if hi - lo < 1e-6:
            hi = lo + 1.0
        margin = gain // 2 + 1
        # Widen by a little more than the margin: the scale grows with the range.
        step = (hi - lo) / (qmax - 2 * margin)
        lo, hi = min(lo, -margin * step), max(hi, margin * step)
        scale = (hi - lo) / qmax
        return cls(scale=float(np.float32(scale)), zero_point=int(round(-lo / scale)), gain=gain,
                   qmax=qmax)

    def quantize(self, x: npt.NDArray[Any]) -> npt.NDArray[Any]:
        """``x`` rounded onto the grid (``0..qmax``, clipped), in float."""
        q = np.clip(np.round(x / np.float32(self.scale)) + self.zero_point, 0, self.qmax)
        out: npt.NDArray[Any] = ((q - self.zero_point) * np.float32(self.scale)).astype(np.float32)
        return out

    def split(self, x: npt.NDArray[Any], axis: int = 1) -> F32:
        """``[xh, gain·r]`` concatenated on ``axis``, both as the int8 convolution sees
        them (each rounded onto the grid): the numpy twin of the graph's split."""
        xh = self.quantize(x)
        r = self.quantize((np.asarray(x, np.float32) - xh) * np.float32(self.gain))
        return np.concatenate([xh, r], axis=axis)


@dataclass(frozen=True)
class Band:
    """The band of the taxel-major first convolution, weight ``[C·T, S·T, kt]``:
    output ``c·T + t`` reads input ``s·T + t + j - px`` for ``0 <= j < kx`` (and
    ``0 <= t + j - px < T``); ``S`` is 2 with the input split, else 1."""

    channels: int
    taxels: int
    splits: int
    kt: int
    kx: int
    px: int

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.channels * self.taxels, self.splits * self.taxels, self.kt)

    @property
    def compact_shape(self) -> tuple[int, int, int, int, int]:
        return (self.channels, self.splits, self.kt, self.taxels, self.kx)

    def mask(self) -> npt.NDArray[np.bool_]:
        """True where the full weight may be non-zero, shaped like it."""
        t_out = np.arange(self.taxels)[:, None]
        t_in = np.arange(self.taxels)[None, :]
        j = t_in - t_out + self.px
        band = (j >= 0) & (j < self.kx)  # [T_out, T_in]
        m = np.broadcast_to(band[None, :, None, :, None],
                            (self.channels, self.taxels, self.splits, self.taxels, self.kt))
        return np.ascontiguousarray(m).reshape(self.shape)


def conv_hessian(inputs: F32, kernel: tuple[int, ...], padding: tuple[int, ...],
                 chunk: int = 16) -> npt.NDArray[np.float64]:
    """``E[p pᵀ]`` over every input patch ``p`` (channel-major, then kernel positions, as
    in ``weight.reshape(out, -1)``) of a zero-padded, stride-1 Conv1d or Conv2d on
    ``inputs [n, C, *spatial]``; ``kernel`` and ``padding`` give one entry per spatial axis."""
    x = np.asarray(inputs, dtype=np.float32)
    dims = x.ndim - 2
    if dims not in (1, 2) or len(kernel) != dims or len(padding) != dims:
        raise ConfigError(f"conv_hessian: inputs {x.shape}, kernel {kernel}, padding {padding}")
    d = x.shape[1] * int(np.prod(kernel))
    axes = tuple(range(2, 2 + dims))
    h = np.zeros((d, d), dtype=np.float64)
    rows = 0
    for i in range(0, len(x), chunk):
        part = np.pad(x[i : i + chunk], [(0, 0), (0, 0)] + [(p, p) for p in padding])
        win = np.lib.stride_tricks.sliding_window_view(part, kernel, axis=axes)
        # [b, C, *out, *k] -> [b, *out, C, *k] -> rows of C·prod(k)
        order = (0, *range(2, 2 + dims), 1, *range(2 + dims, 2 + 2 * dims))
        p = np.ascontiguousarray(win.transpose(order)).reshape(-1, d)
        h += (p.T @ p).astype(np.float64)
        rows += len(p)
    if rows == 0:
        raise ConfigError("conv_hessian: no input patches")
    return h / rows


def gptq_round(weight: npt.NDArray[Any], hessian: npt.NDArray[np.float64],
               scale: npt.NDArray[Any], mask: npt.NDArray[np.bool_] | None = None,
               damp: float = 0.01, qmax: int = _WMAX) -> npt.NDArray[np.int8]:
    """Integers ``q`` (int8, ``|q| <= qmax``) for ``weight [out, d]`` at the per-row
    ``scale [out]`` that minimize ``(W - s·q) H (W - s·q)ᵀ`` greedily: columns are
    rounded in order of decreasing ``H`` diagonal and each error is spread over the
    columns not yet rounded (GPTQ). ``mask [out, d]``: entries that must stay zero
    where False (rows sharing a mask are solved together). ``damp`` · mean diagonal
    is added to ``H`` so that it inverts. ``qmax``: 127, or 64 for onnxruntime's
    ``reduce_range`` 7-bit weights."""
    w_all = np.asarray(weight, dtype=np.float64)
    out, d = w_all.shape
    s_all = np.asarray(scale, dtype=np.float64).reshape(-1)
    if hessian.shape != (d, d) or s_all.shape != (out,):
        raise ConfigError(f"gptq_round: weight {w_all.shape}, hessian {hessian.shape} "
                          f"and scale {s_all.shape} do not fit")
    if not (s_all > 0).all():
        raise ConfigError("gptq_round: scales must be > 0")
    if not 1 <= qmax <= _WMAX:
        raise ConfigError(f"gptq_round: qmax must be within [1, {_WMAX}], got {qmax}")
    full = np.ones((out, d), dtype=bool) if mask is None else np.asarray(mask, bool).reshape(out, d)
    q_all = np.zeros((out, d), dtype=np.int8)
    patterns, group = np.unique(full, axis=0, return_inverse=True)
    for g, pattern in enumerate(patterns):
        rows, cols = np.flatnonzero(group.reshape(-1) == g), np.flatnonzero(pattern)
        if cols.size == 0:
            continue
        h = hessian[np.ix_(cols, cols)].copy()
        dead = np.diag(h) <= 0  # an input that is always zero: its weight does not matter
        h[dead, dead] = 1.0
        h += damp * float(np.mean(np.diag(h))) * np.eye(len(cols))
        order = np.argsort(-np.diag(h), kind="stable")
        h = h[np.ix_(order, order)]
        w = w_all[np.ix_(rows, cols[order])]
        w[:, dead[order]] = 0.0
        s = s_all[rows]
        try:  # upper Cholesky factor of H^-1: row i holds the updates for column i
            u = np.linalg.cholesky(np.linalg.inv(h)).T
        except np.linalg.LinAlgError as exc:
            raise ExportError(
                f"gptq_round: the input second moment does not invert: {exc}") from exc
        q = np.zeros_like(w)
        for i in range(len(cols)):
            q[:, i] = np.clip(np.round(w[:, i] / s), -qmax, qmax)
            err = (w[:, i] - q[:, i] * s) / u[i, i]
            w[:, i + 1 :] -= np.outer(err, u[i, i + 1 :])
        q_all[np.ix_(rows, cols[order])] = q.astype(np.int8)
    return q_all


def _compact(full: npt.NDArray[np.int8], band: Band) -> npt.NDArray[np.int8]:
    if full.shape != band.shape:
        raise ExportError(f"pack_banded: weight {full.shape} is not the band's {band.shape}")
    if np.any(full[~band.mask()]):
        raise ExportError("pack_banded: the weight has entries outside its band")
    c, t, s, kt, kx, px = (band.channels, band.taxels, band.splits, band.kt, band.kx, band.px)
    w = full.reshape(c, t, s, t, kt)  # [c, t_out, s, t_in, k]
    out = np.zeros(band.compact_shape, dtype=np.int8)  # [c, s, k, t_out, j]
    for t_out in range(t):
        for j in range(kx):
            t_in = t_out + j - px
            if 0 <= t_in < t:
                out[:, :, :, t_out, j] = w[:, t_out, :, t_in, :]
    return out


def unpack_banded(compact: npt.NDArray[Any], band: Band) -> npt.NDArray[Any]:
    """The full weight from the band, by the graph's own steps (pad, flatten, drop,
    reshape, slice, transpose): the numpy twin of the nodes :func:`pack_banded` adds.

    Row ``t`` of ``[T, R+1]`` (``R = T + kx - 1``, the band then zeros), flattened and
    cut to ``T·R``, reads back as ``[T, R]`` with row ``t`` shifted right by ``t``."""
    c, s, kt, t, kx = band.compact_shape
    r = t + kx - 1
    x = np.pad(compact, [(0, 0)] * 4 + [(0, r + 1 - kx)])
    x = x.reshape(c, s, kt, t * (r + 1))[..., : t * r].reshape(c, s, kt, t, r)
    x = x[..., band.px : band.px + t]  # [c, s, k, t_out, t_in]
    return np.ascontiguousarray(x.transpose(0, 3, 1, 4, 2)).reshape(band.shape)


def pack_banded(proto: Any, name: str, band: Band) -> int:
    """Replace the int8 initializer ``name`` of ``proto`` (an ``onnx.ModelProto``, edited
    in place) by its band and the nodes that rebuild it; returns the bytes saved."""
    import onnx
    from onnx import helper, numpy_helper

    graph = proto.graph
    found = [i for i in graph.initializer if i.name == name]
    if len(found) != 1:
        raise ExportError(f"pack_banded: no single initializer {name!r}")
    full = numpy_helper.to_array(found[0])
    compact = _compact(full, band)
    if not np.array_equal(unpack_banded(compact, band), full):  # pragma: no cover - a bug
        raise ExportError("pack_banded: the band does not rebuild the weight")
    c, s, kt, t, kx = band.compact_shape
    r = t + kx - 1
    p = f"{name}_band"

    def const(suffix: str, values: list[int]) -> str:
        graph.initializer.append(numpy_helper.from_array(np.asarray(values, np.int64),
                                                         p + "_const" + suffix))
        return p + "_const" + suffix

    graph.initializer.remove(found[0])
    graph.initializer.append(numpy_helper.from_array(compact, p))
    nodes = [
        helper.make_node("Pad", [p, const("_pads", [0] * 9 + [r + 1 - kx])], [p + "_padded"]),
        helper.make_node("Reshape", [p + "_padded", const("_flat", [c, s, kt, t * (r + 1)])],
                         [p + "_flat"]),
        helper.make_node("Slice", [p + "_flat", const("_zero", [0]), const("_tr", [t * r]),
                                   const("_axis3", [3])], [p + "_cut"]),
        helper.make_node("Reshape", [p + "_cut", const("_rows", [c, s, kt, t, r])], [p + "_rows"]),
        helper.make_node("Slice", [p + "_rows", const("_lo", [band.px]),
                                   const("_hi", [band.px + t]), const("_axis4", [4])],
                         [p + "_square"]),
        helper.make_node("Transpose", [p + "_square"], [p + "_t"], perm=[0, 3, 1, 4, 2]),
        helper.make_node("Reshape", [p + "_t", const("_full", list(band.shape))], [name]),
    ]
    for i, node in enumerate(nodes):
        node.name = f"{p}_{i}"
    rest = list(graph.node)
    del graph.node[:]
    graph.node.extend(nodes + rest)
    onnx.checker.check_model(proto)
    return int(full.nbytes - compact.nbytes)
