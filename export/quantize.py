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
* The logit layer computes in float (see :func:`_logit_layers`); its weights are
  stored float16 and cast at load, which keeps the bundle under 2 MB.
* The first layer: a 12-bit input split and GPTQ rounding (``first_layer.py``);
  they take int8/fp32 top-1 agreement from 97.5 % to 99.7 % on the shipped model.
* ``portable`` (the default): no pair of u8×s8 products can reach 2¹⁵, so every
  x86 CPU computes the int8 model's integers (up to requantization rounding: 0.026 %
  RMS on logits measured against the exact result). Without VNNI onnxruntime adds such
  pairs in saturating 16-bit lanes (``tactedge.runtime.saturation``): the first
  layer's split input goes on a 7-bit grid (``input_bits=7``, with gain 32 it keeps
  its 12 bits of resolution) against 8-bit weights, and every later layer, whose
  uint8 inputs reach 255, gets 7-bit weights (a ``reduce_range`` override per weight
  tensor, naming its channel axis so the scales stay per channel).
  ``portable=False`` with ``input_bits=8`` is the graph of earlier bundles, for
  robots with VNNI only.
* ``reduce_range`` (7-bit weights everywhere, the first layer's too) off by default:
  it costs agreement with fp32 (98.9 % against 99.7 % on the shipped model).
"""

from __future__ import annotations

import contextlib
import io
import logging
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError
from tactedge.runtime.metadata import INPUT_NAME

from .first_layer import Band, InputGrid, conv_hessian, gptq_round, pack_banded

__all__ = ["CALIBRATION_METHODS", "QuantConfig", "calibration_subset", "export_int8",
           "quantize_int8"]

CalibrationName = Literal["minmax", "entropy", "percentile"]
CALIBRATION_METHODS: tuple[CalibrationName, ...] = ("minmax", "entropy", "percentile")
QuantFormatName = Literal["qdq", "qoperator"]
RoundingName = Literal["gptq", "nearest"]
_CALIB_BATCH = 16
log = logging.getLogger(__name__)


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
    fp16_logit_weights: bool = True
    split_input: bool = True  # TacNet's first layer, either graph form
    portable: bool = True  # no u8s8 pair can saturate, VNNI or not (see the module doc)
    input_bits: int = 7  # the split input's grid: 7 bits cannot saturate u8s8 pairs
    residual_gain: int = 32  # the split input keeps input_bits + log2(gain) bits
    rounding: RoundingName = "gptq"  # of the first layer's weights

    def __post_init__(self) -> None:
        if self.method not in CALIBRATION_METHODS:
            raise ConfigError(
                f"unknown calibration method {self.method!r}; choose from {CALIBRATION_METHODS}"
            )
        if self.quant_format not in ("qdq", "qoperator"):
            raise ConfigError(f"unknown quantization format {self.quant_format!r} (qdq|qoperator)")
        if not 0.0 < self.percentile <= 100.0:
            raise ConfigError(f"percentile must be within (0, 100], got {self.percentile}")
        if self.rounding not in ("gptq", "nearest"):
            raise ConfigError(f"unknown rounding {self.rounding!r} (gptq|nearest)")
        if self.residual_gain < 2 or self.residual_gain & (self.residual_gain - 1):
            raise ConfigError(
                f"residual_gain must be a power of two >= 2, got {self.residual_gain}")
        if self.input_bits not in (7, 8):
            raise ConfigError(f"input_bits must be 7 or 8, got {self.input_bits}")
        if self.portable and self.split_input and self.input_bits != 7:
            raise ConfigError("portable int8 keeps the split input on a 7-bit grid: "
                              "input_bits=8 needs portable=False")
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
            "fp16_logit_weights": self.fp16_logit_weights,
            "first_layer_rounding": self.rounding,
            "split_input": self.split_input,
            "residual_gain": self.residual_gain if self.split_input else None,
            "input_bits": self.input_bits if self.split_input else None,
            "portable": self.portable,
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


def export_int8(model: Any, form: str, calibration: npt.NDArray[np.float32],
                config: QuantConfig = QuantConfig()) -> tuple[bytes, bytes]:
    """``(int8, fp32 source)`` ONNX of the torch ``model`` in graph ``form``: the whole
    int8 road (input split where the form has it, export, calibration, first-layer
    rounding, compact band), so that the export and the bench build the same thing."""
    # torch (the train extra): QuantConfig and quantize_int8 of an ONNX file are used
    # without it (tactedge export --help, the bench's graph passes).
    from .onnx_export import TaxelMajorTacNet, build_export_module, is_tacnet, to_onnx_bytes

    grid = None
    if config.split_input and is_tacnet(model):
        grid = InputGrid.fit(calibration_subset(np.asarray(calibration, np.float32), config),
                             config.residual_gain, qmax=(1 << config.input_bits) - 1)
    module = build_export_module(model, form, grid)  # type: ignore[arg-type]
    band = module.band if isinstance(module, TaxelMajorTacNet) else None
    cfg = model.cfg
    src = to_onnx_bytes(module, int(cfg.length), int(cfg.taxels))
    return quantize_int8(src, calibration, config, grid, band), src


def quantize_int8(
    fp32_onnx: bytes, calibration: npt.NDArray[np.float32], config: QuantConfig = QuantConfig(),
    grid: InputGrid | None = None, band: Band | None = None,
) -> bytes:
    """Static int8 ONNX (serialized) of ``fp32_onnx``, calibrated on ``calibration``.

    ``calibration``: normalized windows ``[n, 1, L, T]`` float32, from the training split;
    at most ``config.max_windows`` of them are used (evenly spaced, so every class is seen).
    ``grid``: the graph splits the first layer's input on this grid (built with
    :func:`~tactedge.export.onnx_export.build_export_module`); the split tensor is
    quantized with exactly the grid's scale and zero point, and what computes it stays
    float. ``band``: the first layer is this band; it is stored compact.
    """
    import onnx
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    calib = _calibration_windows(calibration, config)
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
        pre_proto = onnx.load(str(pre))
        first = _first_conv(pre_proto.graph)
        exclude = _exclusions(pre, pre_proto, first, config, grid, band, extra)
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
        proto = onnx.load(str(dst))
    _finish(proto, pre_proto, first, calib, config, band)
    data: bytes = proto.SerializeToString()
    return data


def _calibration_windows(calibration: npt.NDArray[np.float32], config: QuantConfig
                         ) -> npt.NDArray[np.float32]:
    calib = np.asarray(calibration, dtype=np.float32)
    if calib.ndim != 4 or calib.shape[1] != 1 or len(calib) == 0:
        raise ConfigError(f"calibration windows must be [n>=1, 1, L, T], got {calib.shape}")
    if not np.isfinite(calib).all():
        raise ConfigError("calibration windows hold NaN or Inf; normalize them first")
    return calibration_subset(calib, config)


def _exclusions(pre: Path, pre_proto: Any, first: Any, config: QuantConfig,
                grid: InputGrid | None, band: Band | None, extra: dict[str, Any]) -> list[str]:
    """The nodes the quantizer leaves in float; the tensor overrides it must honour go
    into ``extra`` (the input grid's scale, the portable bundle's 7-bit weights)."""
    exclude = _logit_layers(pre) if config.float_logits else []
    if (grid is not None or band is not None) and first is None:
        raise ConfigError("an input grid or band was given for a model without convolution")
    if grid is not None:
        # The split runs in float; its output goes onto the grid it was built for.
        exclude += [n.name for n in _ancestors(pre_proto.graph, first.input[0])]
        extra["TensorQuantOverrides"] = {first.input[0]: [{
            "scale": np.array(grid.scale, dtype=np.float32),
            "zero_point": np.array(grid.zero_point, dtype=np.uint8)}]}
    if config.portable and not config.reduce_range:
        overrides = extra.setdefault("TensorQuantOverrides", {})
        for name, axis in _weights_to_reduce(pre_proto.graph, first, grid is not None,
                                             exclude):
            # With per-channel weights the override must name the channel axis, or
            # onnxruntime takes it for a per-tensor override (or refuses it).
            overrides[name] = [{"reduce_range": True, **(
                {"axis": axis} if config.per_channel else {})}]
    return exclude


def _finish(proto: Any, pre_proto: Any, first: Any, calib: npt.NDArray[np.float32],
            config: QuantConfig, band: Band | None) -> None:
    """After the quantizer, in place: GPTQ rounding and the compact band of the first
    layer, fp16 weights of the float logit layer."""
    if config.quant_format == "qdq" and first is not None:
        weights = {i.name: i for i in pre_proto.graph.initializer}
        if config.rounding == "gptq" and not _gptq_first_layer(
                proto, weights[first.input[1]], calib, band, config.per_channel):
            log.warning("first layer %s left at nearest rounding: GPTQ here handles "
                        "stride-1, ungrouped, symmetric-padded convolutions", first.name)
        if band is not None:
            pack_banded(proto, _weight_dq(proto.graph, first.name).input[0], band)
    if config.fp16_logit_weights and config.float_logits:
        _fp16_logit_weights(proto)


def _weights_to_reduce(graph: Any, first: Any, split: bool,
                       exclude: list[str]) -> list[tuple[str, int]]:
    """The weight initializers a portable bundle stores in 7 bits, each with its output
    channel axis (as onnxruntime's quantizer picks it): those of every quantized Conv /
    Gemm / MatMul, but the first convolution's when its input is the 7-bit split
    (inputs up to 127 already keep its 8-bit weights under the limit)."""
    inits = {i.name for i in graph.initializer}
    names = []
    for node in graph.node:
        if node.op_type not in ("Conv", "Gemm", "MatMul") or node.name in exclude:
            continue
        if split and first is not None and node.name == first.name:
            continue
        if len(node.input) > 1 and node.input[1] in inits:
            trans_b = any(a.name == "transB" and a.i == 1 for a in node.attribute)
            axis = 0 if node.op_type == "Conv" or trans_b else 1
            names.append((node.input[1], axis))
    return names


def _first_conv(graph: Any) -> Any:
    """The first Conv node (the exporter writes nodes in topological order), or None."""
    return next((n for n in graph.node if n.op_type == "Conv"), None)


def _ancestors(graph: Any, tensor: str) -> list[Any]:
    """The nodes ``tensor`` is computed from, in graph order."""
    producer = {o: i for i, n in enumerate(graph.node) for o in n.output}
    seen: set[int] = set()
    stack = [tensor]
    while stack:
        i = producer.get(stack.pop())
        if i is not None and i not in seen:
            seen.add(i)
            stack.extend(graph.node[i].input)
    return [graph.node[i] for i in sorted(seen)]


def _weight_dq(graph: Any, conv_name: str) -> Any:
    """The DequantizeLinear giving the (QDQ) convolution ``conv_name`` its weight."""
    conv = next((n for n in graph.node if n.name == conv_name), None)
    if conv is None:
        raise ConfigError(f"quantized graph lost node {conv_name!r}")
    dq = [n for n in graph.node if n.op_type == "DequantizeLinear" and conv.input[1] in n.output]
    if len(dq) != 1:
        raise ConfigError(f"{conv_name}: weight is not behind one DequantizeLinear")
    return dq[0]


def _conv_input(proto: Any, conv: Any, windows: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """The first convolution's input as the int8 graph gives it (dequantized), from an
    unoptimized session that runs every Q/DQ as written."""
    import onnx
    import onnxruntime as ort

    probe = onnx.ModelProto()
    probe.CopyFrom(proto)
    nodes = [onnx.NodeProto.FromString(n.SerializeToString())  # only what the input needs
             for n in _ancestors(probe.graph, conv.input[0])]
    del probe.graph.node[:]
    probe.graph.node.extend(nodes)
    del probe.graph.output[:]
    probe.graph.output.append(onnx.helper.make_tensor_value_info(conv.input[0],
                                                                 onnx.TensorProto.FLOAT, None))
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.log_severity_level = 3
    sess = ort.InferenceSession(probe.SerializeToString(), so, providers=["CPUExecutionProvider"])
    parts = [sess.run([conv.input[0]], {INPUT_NAME: windows[i : i + _CALIB_BATCH]})[0]
             for i in range(0, len(windows), _CALIB_BATCH)]
    return np.concatenate(parts).astype(np.float32)


def _gptq_first_layer(proto: Any, weight: Any, windows: npt.NDArray[np.float32],
                      band: Band | None, per_channel: bool) -> bool:
    """Re-round the first convolution's int8 weights by GPTQ, in place (same scales and
    integer range); False, changing nothing, where the layer is not one it handles."""
    from onnx import numpy_helper

    graph = proto.graph
    conv = _first_conv(graph)
    if conv is None:
        return False
    dq = _weight_dq(graph, conv.name)
    inits = {i.name: i for i in graph.initializer}
    q_old = numpy_helper.to_array(inits[dq.input[0]])
    w = numpy_helper.to_array(weight).astype(np.float64)
    if w.ndim not in (3, 4) or q_old.shape != w.shape:
        return False
    scale = numpy_helper.to_array(inits[dq.input[1]]).astype(np.float64).reshape(-1)
    if scale.size == 1 or not per_channel:
        scale = np.full(w.shape[0], float(scale.reshape(-1)[0]))
    attrs = {a.name: _attr(a) for a in conv.attribute}
    dims = w.ndim - 2
    pads = [int(p) for p in attrs.get("pads", [0] * 2 * dims)]
    unit = all(int(v) == 1 for key in ("strides", "dilations") for v in attrs.get(key, [1]))
    if pads[:dims] != pads[dims:] or not unit or int(attrs.get("group", 1)) != 1:
        return False  # GPTQ here is for the plain stride-1 first layer TacNet has
    h = conv_hessian(_conv_input(proto, conv, windows), tuple(w.shape[2:]), tuple(pads[:dims]))
    mask = band.mask().reshape(w.shape[0], -1) if band is not None else None
    # Each row's largest weight sits at the integer limit (symmetric scales), so the
    # largest integer is the range the quantizer used: 127, or 64 with reduce_range.
    qmax = max(1, int(np.abs(q_old.astype(np.int32)).max()))
    q = gptq_round(w.reshape(w.shape[0], -1), h, scale, mask, qmax=qmax).reshape(w.shape)
    inits[dq.input[0]].CopyFrom(numpy_helper.from_array(q.astype(q_old.dtype), dq.input[0]))
    return True


def _attr(attr: Any) -> Any:
    from onnx import helper

    return helper.get_attribute_value(attr)


def _fp16_logit_weights(proto: Any) -> None:
    """Store the float logit layer's weight in float16 behind a Cast: the layer still
    computes in float32 (onnxruntime folds the Cast at session start), the file holds
    half the bytes there, and float16's 11-bit mantissa leaves top-1 as it was (int8
    per row cost one test window in 360)."""
    from onnx import TensorProto, helper, numpy_helper

    graph = proto.graph
    inits = {i.name: i for i in graph.initializer}
    targets = [n for n in graph.node
               if "logits" in n.output and n.op_type == "Gemm" and n.input[1] in inits]
    for node in targets:
        name = node.input[1]
        w = numpy_helper.to_array(inits[name])
        if w.dtype != np.float32 or not np.isfinite(w.astype(np.float16)).all():
            continue  # out of float16 range: keep float32
        graph.initializer.remove(inits[name])
        graph.initializer.append(numpy_helper.from_array(w.astype(np.float16), name + "_fp16"))
        cast = helper.make_node("Cast", [name + "_fp16"], [name], name=name + "_cast",
                                to=TensorProto.FLOAT)
        rest = list(graph.node)
        del graph.node[:]
        graph.node.extend([cast, *rest])
