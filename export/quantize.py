"""Static int8 quantization with onnxruntime: QDQ, per-channel weights, calibrated.

Calibration windows must come from the training split, never the test split
(:func:`tactedge.export.pipeline.export_run` takes care of that); they are
normalized exactly as the robot normalizes live windows.

Choices, each measured on this project's model (``docs/export.md``):

* QDQ, not QOperator: onnxruntime fuses DQ→Conv→Q into QLinearConv itself and
  keeps the graph readable; QOperator gives no speed-up and less portability.
* Per-channel int8 weights (signed), uint8 activations (u8s8: the VNNI kernels' form).
* MinMax calibration by default: on the trained model it keeps accuracy (±0 pp) and
  agrees best with fp32; Entropy gave identical results, Percentile lost 1.1 pp.
* The logit layer stays float (see :func:`_logit_layers`).
* ``reduce_range`` off by default: it exists for CPUs without VNNI, where u8s8
  products can saturate; with VNNI it only costs precision. Offered as an option.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError
from tactedge.runtime.metadata import INPUT_NAME

__all__ = ["CALIBRATION_METHODS", "QuantConfig", "calibration_subset", "quantize_int8"]

CalibrationName = Literal["minmax", "entropy", "percentile"]
CALIBRATION_METHODS: tuple[CalibrationName, ...] = ("minmax", "entropy", "percentile")
QuantFormatName = Literal["qdq", "qoperator"]
_CALIB_BATCH = 16


@dataclass(frozen=True)
class QuantConfig:
    """How to quantize; the defaults are the measured best (``docs/export.md``)."""

    method: CalibrationName = "minmax"
    per_channel: bool = True
    reduce_range: bool = False
    quant_format: QuantFormatName = "qdq"
    percentile: float = 99.999
    max_windows: int = 512
    float_logits: bool = True

    def __post_init__(self) -> None:
        if self.method not in CALIBRATION_METHODS:
            raise ConfigError(
                f"unknown calibration method {self.method!r}; choose from {CALIBRATION_METHODS}"
            )
        if self.quant_format not in ("qdq", "qoperator"):
            raise ConfigError(f"unknown quantization format {self.quant_format!r} (qdq|qoperator)")
        if not 0.0 < self.percentile <= 100.0:
            raise ConfigError(f"percentile must be within (0, 100], got {self.percentile}")
        if self.max_windows < 1:
            raise ConfigError(f"max_windows must be >= 1, got {self.max_windows}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "per_channel": self.per_channel,
            "reduce_range": self.reduce_range,
            "format": self.quant_format,
            "percentile": self.percentile if self.method == "percentile" else None,
            "weights": "int8",
            "activations": "uint8",
            "float_logits": self.float_logits,
        }


def calibration_subset(
    windows: npt.NDArray[np.float32], config: QuantConfig
) -> npt.NDArray[np.float32]:
    """The windows calibration actually sees: at most ``max_windows``, evenly spaced
    (every class is seen), trimmed to whole batches (the histogram calibrators stack
    per-batch outputs, so batches must have equal size)."""
    if len(windows) > config.max_windows:
        pick = np.linspace(0, len(windows) - 1, config.max_windows).round().astype(np.int64)
        windows = windows[pick]
    if len(windows) > _CALIB_BATCH:
        windows = windows[: len(windows) // _CALIB_BATCH * _CALIB_BATCH]
    return windows


def _reader(windows: npt.NDArray[np.float32]) -> Any:
    from onnxruntime.quantization import CalibrationDataReader

    class _Windows(CalibrationDataReader):  # type: ignore[misc]
        def __init__(self) -> None:
            self._it = self._batches()

        @staticmethod
        def _batches() -> Iterator[dict[str, npt.NDArray[np.float32]]]:
            batch = min(_CALIB_BATCH, len(windows))
            for i in range(0, len(windows), batch):
                yield {INPUT_NAME: np.ascontiguousarray(windows[i : i + batch])}

        def get_next(self) -> dict[str, npt.NDArray[np.float32]] | None:
            return next(self._it, None)

        def rewind(self) -> None:
            self._it = self._batches()

    return _Windows()


def _logit_layers(path: Path) -> list[str]:
    """The node(s) computing ``logits``: left in float, because a quantized output is
    clipped to its calibrated range, and clipped logits tie at the top on confident
    windows (argmax then picks the first class). That layer is a 512×K GEMM: cheap."""
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph
    return [n.name for n in graph.node if "logits" in n.output and n.op_type in ("Gemm", "MatMul")]


def quantize_int8(
    fp32_onnx: bytes, calibration: npt.NDArray[np.float32], config: QuantConfig = QuantConfig()
) -> bytes:
    """Static int8 ONNX (serialized) of ``fp32_onnx``, calibrated on ``calibration``.

    ``calibration``: normalized windows ``[n, 1, L, T]`` float32, from the training split;
    at most ``config.max_windows`` of them are used (evenly spaced, so every class is seen).
    """
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    calib = np.asarray(calibration, dtype=np.float32)
    if calib.ndim != 4 or calib.shape[1] != 1 or len(calib) == 0:
        raise ConfigError(f"calibration windows must be [n>=1, 1, L, T], got {calib.shape}")
    if not np.isfinite(calib).all():
        raise ConfigError("calibration windows hold NaN or Inf; normalize them first")
    calib = calibration_subset(calib, config)
    method = {
        "minmax": CalibrationMethod.MinMax,
        "entropy": CalibrationMethod.Entropy,
        "percentile": CalibrationMethod.Percentile,
    }[config.method]
    fmt = QuantFormat.QDQ if config.quant_format == "qdq" else QuantFormat.QOperator
    extra: dict[str, Any] = {}
    if config.method == "percentile":
        extra["CalibPercentile"] = config.percentile
    with tempfile.TemporaryDirectory(prefix="tactedge-quant-") as tmp:
        src, pre, dst = Path(tmp, "fp32.onnx"), Path(tmp, "pre.onnx"), Path(tmp, "int8.onnx")
        src.write_bytes(fp32_onnx)
        # The symbolic shape pass is not needed for a static-shape CNN (and wants sympy).
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        exclude = _logit_layers(pre) if config.float_logits else []
        # onnxruntime's calibrators print progress to stdout, which --json owns.
        with contextlib.redirect_stdout(io.StringIO()):
            quantize_static(
                str(pre),
                str(dst),
                _reader(calib),
                quant_format=fmt,
                per_channel=config.per_channel,
                reduce_range=config.reduce_range,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                calibrate_method=method,
                extra_options=extra,
                nodes_to_exclude=exclude,
            )
        return dst.read_bytes()
