"""The int8 first layer: input split, GPTQ rounding, compact band, int8 logit weights."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from tactedge.errors import ConfigError, ExportError
from tactedge.export.first_layer import (
    Band,
    InputGrid,
    conv_hessian,
    gptq_round,
    pack_banded,
    unpack_banded,
)
from tactedge.export.onnx_export import build_export_module
from tactedge.export.quantize import QuantConfig, _conv_input, _first_conv, export_int8
from tactedge.export.report import make_session
from tactedge.train.model import build_model

LENGTH, TAXELS = 60, 9


def _windows(n: int, seed: int = 0) -> np.ndarray:
    """Pressure-like windows: a large slow level plus a small fast ripple per taxel."""
    rng = np.random.default_rng(seed)
    t = np.arange(LENGTH)[None, :, None]
    level = rng.uniform(0.5, 6.0, (n, 1, TAXELS))
    ripple = 0.05 * np.sin(t * rng.uniform(0.3, 1.5, (n, 1, TAXELS)))
    return (level + ripple + 0.01 * rng.standard_normal((n, LENGTH, TAXELS)))[:, None].astype(
        np.float32)


def _model() -> torch.nn.Module:
    torch.manual_seed(1)
    return build_model({"length": LENGTH, "taxels": TAXELS, "classes": 4,
                        "channels": [4, 8, 8], "hidden": 16}).eval()


def test_grid_fit_leaves_room_for_the_residual() -> None:
    x = _windows(8)
    grid = InputGrid.fit(x, gain=16)
    assert grid.margin <= grid.zero_point <= 255 - grid.margin
    # All-positive data would put the zero point at 0: the fit widens the range below zero.
    assert InputGrid.fit(np.abs(x) + 1.0, gain=16).zero_point >= grid.margin
    with pytest.raises(ConfigError, match="power of two"):
        InputGrid(scale=0.1, zero_point=100, gain=12)
    with pytest.raises(ConfigError, match="no room"):
        InputGrid(scale=0.1, zero_point=2, gain=16)
    with pytest.raises(ConfigError, match="finite"):
        InputGrid.fit(np.full((2, 1, 4, 4), np.nan, np.float32))


@pytest.mark.parametrize(("gain", "qmax"), [(2, 255), (16, 255), (32, 127), (64, 127)])
def test_split_keeps_grid_bits_plus_log2_gain_bits(gain: int, qmax: int) -> None:
    x = _windows(4)
    grid = InputGrid.fit(x, gain=gain, qmax=qmax)
    parts = grid.split(x, axis=1)
    xh, r = parts[:, :1], parts[:, 1:]
    back = xh + r / gain
    plain = grid.quantize(x)
    assert np.abs(back - x).max() <= grid.scale / (2 * gain) * 1.001
    assert np.abs(plain - x).max() <= grid.scale / 2 * 1.001
    # The residual's integers stay within the margin around the zero point.
    assert np.abs(np.round(r / grid.scale)).max() <= grid.gain // 2


@pytest.mark.slow
@pytest.mark.parametrize("form", ["taxel-major", "conv2d"])
def test_split_module_is_the_same_function_in_float(form: str) -> None:
    m = _model()
    x = torch.from_numpy(_windows(3))
    grid = InputGrid.fit(x.numpy(), gain=16)
    plain = build_export_module(m, form)  # type: ignore[arg-type]
    split = build_export_module(m, form, grid)  # type: ignore[arg-type]
    with torch.no_grad():
        for a, b in zip(plain(x), split(x), strict=True):
            assert torch.allclose(a, b, atol=1e-5)
    first = [c for c in split.modules() if isinstance(c, (torch.nn.Conv1d, torch.nn.Conv2d))][0]
    plain_first = [c for c in plain.modules()
                   if isinstance(c, (torch.nn.Conv1d, torch.nn.Conv2d))][0]
    assert first.in_channels == 2 * plain_first.in_channels


def test_split_needs_a_tacnet() -> None:
    lin = build_model({"arch": "linear", "length": LENGTH, "taxels": TAXELS, "classes": 4})
    with pytest.raises(ConfigError, match="needs a TacNet"):
        build_export_module(lin, "conv2d", InputGrid.fit(_windows(2)))


@pytest.mark.slow
@pytest.mark.parametrize("form", ["taxel-major", "conv2d"])
def test_int8_graph_sees_exactly_the_numpy_split(form: str) -> None:
    """The quantized graph's first-conv input equals InputGrid.split: the twin the
    GPTQ statistics are taken on is what the int8 convolution really reads."""
    m, x = _model(), _windows(32)
    config = QuantConfig(max_windows=32)
    int8, _ = export_int8(m, form, x, config)
    proto = onnx.load_from_string(int8)
    grid = InputGrid.fit(x, gain=config.residual_gain, qmax=(1 << config.input_bits) - 1)
    seen = _conv_input(proto, _first_conv(proto.graph), x[:16])
    layout = x[:16, 0].transpose(0, 2, 1) if form == "taxel-major" else x[:16]
    want = grid.split(layout, axis=1)
    assert seen.shape == want.shape
    assert np.abs(seen - want).max() <= 1e-6 * max(1.0, float(np.abs(want).max()))


def _ort_logits(model: bytes, x: np.ndarray, optimized: bool) -> np.ndarray:
    """Logits of ``model``: with onnxruntime's int8 kernels (``optimized``), or with every
    DequantizeLinear → float op → QuantizeLinear left as it is, which computes the int8
    model's integers exactly in float at these sizes (no 16-bit lane anywhere)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimized
                                   else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    s = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    return np.asarray(s.run(["logits"], {"window": x})[0])


@pytest.mark.slow
@pytest.mark.parametrize("bits", [7, 8])
def test_the_first_layer_input_grid_has_the_bits_it_says(bits: int) -> None:
    m, x = _model(), _windows(32)
    config = QuantConfig(max_windows=32, portable=bits == 7, input_bits=bits,
                         residual_gain=32 if bits == 7 else 16)
    int8, _ = export_int8(m, "taxel-major", x, config)
    proto = onnx.load_from_string(int8)
    conv = _first_conv(proto.graph)
    inits = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    q_node = next(n for n in proto.graph.node
                  if n.op_type == "QuantizeLinear" and n.input[0] == "cat")
    scale, zp = float(inits[q_node.input[1]]), int(inits[q_node.input[2]])
    q = np.round(_conv_input(proto, conv, x) / scale) + zp
    assert q.min() >= 0
    if bits == 7:
        assert q.max() <= 127  # 2·127·127 < 2^15: no u8s8 pair can saturate
    else:
        assert q.max() > 200  # the 8-bit grid does use its top: what saturates


@pytest.mark.slow  # two int8 exports: 6.4 s, the slowest of the quick set
def test_a_portable_bundle_computes_its_integers_exactly_on_this_cpu() -> None:
    """A portable int8 graph (the default) gives the exact integer model's logits on any
    CPU; the VNNI-only graph differs exactly where this CPU's kernels saturate (the
    runtime's probe). The small random model here saturates in every layer."""
    from tactedge.runtime.saturation import u8s8_saturates

    m, x = _model(), _windows(32)
    rel = {}
    for target, config in (("portable", QuantConfig(max_windows=32)),
                           ("vnni", QuantConfig(max_windows=32, portable=False, input_bits=8,
                                                residual_gain=16))):
        int8, _ = export_int8(m, "taxel-major", x, config)
        fast, exact = _ort_logits(int8, x, True), _ort_logits(int8, x, False)
        rel[target] = float(np.sqrt(((fast - exact) ** 2).mean() / (exact ** 2).mean()))
    assert rel["portable"] < 1e-3
    if u8s8_saturates():
        assert rel["vnni"] > 10 * max(rel["portable"], 1e-4)
    else:
        assert rel["vnni"] < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("form", ["taxel-major", "conv2d"])
@pytest.mark.parametrize("fmt", ["qdq", "qoperator"])
def test_portable_weights_stay_per_channel(form: str, fmt: str) -> None:
    """The 7-bit overrides of a portable export name the channel axis: without it
    onnxruntime takes them for per-tensor overrides (QDQ) or refuses them (QOperator)."""
    m, x = _model(), _windows(32)
    int8, _ = export_int8(m, form, x, QuantConfig(max_windows=32, quant_format=fmt))  # type: ignore[arg-type]
    graph = onnx.load_from_string(int8).graph
    inits = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    scales = {k: v for k, v in inits.items() if k.endswith("weight_scale")}
    assert len(scales) == 4
    assert all(v.size > 1 for v in scales.values())  # one scale per output channel
    first = ("conv1.", "encoder.blocks.0.")
    later = [v for k, v in inits.items()
             if k.endswith("weight_quantized") and not k.startswith(first)]
    assert len(later) == 3 and all(int(np.abs(v.astype(np.int32)).max()) <= 64 for v in later)
    fast, exact = _ort_logits(int8, x, True), _ort_logits(int8, x, False)
    assert np.sqrt(((fast - exact) ** 2).mean() / (exact ** 2).mean()) < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("form", ["taxel-major", "conv2d"])
def test_gptq_changes_only_the_first_layer_integers(form: str) -> None:
    m, x = _model(), _windows(32)
    inits = {}
    for rounding in ("nearest", "gptq"):
        config = QuantConfig(max_windows=32, rounding=rounding)  # type: ignore[arg-type]
        q, _ = export_int8(m, form, x, config)
        inits[rounding] = {i.name: numpy_helper.to_array(i)
                           for i in onnx.load_from_string(q).graph.initializer}
    assert inits["nearest"].keys() == inits["gptq"].keys()
    changed = [k for k in inits["gptq"]
               if not np.array_equal(inits["gptq"][k], inits["nearest"][k])]
    first = "conv1.weight_quantized_band" if form == "taxel-major" else \
        "encoder.blocks.0.conv.conv.weight_quantized"
    assert changed == [first]


def _correlated(n: int, d: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n, d))
    return np.cumsum(z, axis=1) / np.sqrt(np.arange(1, d + 1))  # neighbours correlate


def test_gptq_beats_nearest_rounding_on_correlated_inputs() -> None:
    rng = np.random.default_rng(1)
    x = _correlated(4000, 30)
    h = x.T @ x / len(x)
    w = rng.standard_normal((12, 30))
    scale = np.abs(w).max(1) / 127
    q = gptq_round(w, h, scale)
    assert q.dtype == np.int8 and np.abs(q.astype(int)).max() <= 127

    def loss(qi: np.ndarray) -> float:
        e = w - qi * scale[:, None]
        return float(np.einsum("ij,jk,ik->", e, h, e))

    nearest = np.clip(np.round(w / scale[:, None]), -127, 127)
    assert loss(q) < 0.5 * loss(nearest)
    # Uncorrelated inputs leave nothing to compensate: GPTQ is nearest rounding.
    assert np.array_equal(gptq_round(w, np.eye(30), scale, damp=0.0), nearest.astype(np.int8))


def test_gptq_respects_the_mask_and_dead_inputs() -> None:
    rng = np.random.default_rng(2)
    x = _correlated(2000, 20)
    x[:, 7] = 0.0  # an input that never fires
    h = x.T @ x / len(x)
    w = rng.standard_normal((6, 20))
    mask = rng.random((6, 20)) < 0.6
    q = gptq_round(w, h, np.abs(w).max(1) / 127, mask=mask)
    assert not q[~mask].any()
    assert not q[:, 7].any()
    with pytest.raises(ConfigError, match="do not fit"):
        gptq_round(w, h[:5, :5], np.ones(6))


def test_conv_hessian_matches_unfold_1d_and_2d() -> None:
    x = np.random.default_rng(3).standard_normal((5, 3, 40)).astype(np.float32)
    h = conv_hessian(x, kernel=(7,), padding=(3,), chunk=2)
    p = torch.nn.functional.unfold(torch.from_numpy(x)[:, :, None, :], (1, 7), padding=(0, 3))
    p = p.permute(0, 2, 1).reshape(-1, 21).double()
    assert np.allclose(h, (p.T @ p / len(p)).numpy(), atol=1e-5)
    x2 = np.random.default_rng(4).standard_normal((3, 2, 20, 6)).astype(np.float32)
    h2 = conv_hessian(x2, kernel=(5, 3), padding=(2, 1))
    p2 = torch.nn.functional.unfold(torch.from_numpy(x2), (5, 3), padding=(2, 1))
    p2 = p2.permute(0, 2, 1).reshape(-1, 30).double()
    assert np.allclose(h2, (p2.T @ p2 / len(p2)).numpy(), atol=1e-5)
    with pytest.raises(ConfigError, match="conv_hessian"):
        conv_hessian(x2, kernel=(5,), padding=(2,))


def _band(splits: int = 2) -> Band:
    return Band(channels=3, taxels=TAXELS, splits=splits, kt=4, kx=5, px=2)


def _banded_int8(band: Band, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    full = rng.integers(-127, 128, band.shape).astype(np.int8)
    full[~band.mask()] = 0
    return full


@pytest.mark.parametrize("splits", [1, 2])
def test_band_mask_matches_the_taxel_major_weight(splits: int) -> None:
    m = _model()
    grid = InputGrid.fit(_windows(2), gain=16) if splits == 2 else None
    tm = build_export_module(m, "taxel-major", grid)
    assert tm.band.shape == tuple(tm.conv1.weight.shape)
    w = tm.conv1.weight.detach().numpy()
    assert not w[~tm.band.mask()].any()  # nothing outside the band
    assert (w[tm.band.mask()] != 0).mean() > 0.99  # and the band is all used


def test_pack_banded_rebuilds_the_weight_in_onnxruntime() -> None:
    band = _band()
    full = _banded_int8(band)
    scale = np.linspace(0.01, 0.02, band.shape[0]).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("DequantizeLinear", ["w", "s", "z"], ["out"], axis=0)],
        "g", [], [helper.make_tensor_value_info("out", TensorProto.FLOAT, list(band.shape))],
        [numpy_helper.from_array(full, "w"), numpy_helper.from_array(scale, "s"),
         numpy_helper.from_array(np.zeros(band.shape[0], np.int8), "z")])
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    before = make_session(proto.SerializeToString()).run(None, {})[0]
    saved = pack_banded(proto, "w", band)
    assert saved == full.nbytes - int(np.prod(band.compact_shape))
    after = make_session(proto.SerializeToString()).run(None, {})[0]
    assert np.array_equal(before, after)
    assert np.array_equal(unpack_banded(np.zeros(band.compact_shape, np.int8), band),
                          np.zeros(band.shape, np.int8))
    off = full.copy()
    off[0, -1, 0] = 1  # taxel 0 never reads the last taxel
    assert not band.mask()[0, -1, 0]
    graph.initializer[0].CopyFrom(numpy_helper.from_array(off, "w"))
    with pytest.raises(ExportError, match="outside its band"):
        pack_banded(helper.make_model(graph), "w", band)


@pytest.mark.slow
def test_int8_export_stores_band_and_logit_weights_compactly() -> None:
    m, x = _model(), _windows(32)
    plain, _ = export_int8(m, "taxel-major", x, QuantConfig(
        max_windows=32, fp16_logit_weights=False, split_input=False))
    small, _ = export_int8(m, "taxel-major", x, QuantConfig(max_windows=32, split_input=False))
    proto = onnx.load_from_string(small)
    ops = {n.op_type for n in proto.graph.node}
    assert {"Pad", "Slice", "Transpose"} <= ops  # the band's rebuild
    logit = next(n for n in proto.graph.node if "logits" in n.output)
    assert logit.op_type == "Gemm"
    cast = next(n for n in proto.graph.node if logit.input[1] in n.output)
    assert cast.op_type == "Cast"
    half = numpy_helper.to_array(next(i for i in proto.graph.initializer
                                      if i.name == cast.input[0]))
    w = numpy_helper.to_array(next(i for i in onnx.load_from_string(plain).graph.initializer
                                   if i.name == logit.input[1]))
    assert half.dtype == np.float16 and half.shape == w.shape and 2 * half.nbytes == w.nbytes
    l_small = make_session(small).run(["logits"], {"window": x})[0]
    l_plain = make_session(plain).run(["logits"], {"window": x})[0]
    assert np.isfinite(l_small).all()
    assert np.abs(l_small - l_plain).max() <= 1e-2 * max(1.0, float(np.abs(l_plain).max()))


@pytest.mark.slow
def test_gptq_keeps_the_reduce_range_integer_limit() -> None:
    m, x = _model(), _windows(32)
    ints = {}
    for rounding in ("nearest", "gptq"):
        config = QuantConfig(max_windows=32, rounding=rounding,  # type: ignore[arg-type]
                             reduce_range=True)
        q, _ = export_int8(m, "taxel-major", x, config)
        graph = onnx.load_from_string(q).graph
        ints[rounding] = numpy_helper.to_array(
            next(i for i in graph.initializer if i.name == "conv1.weight_quantized_band"))
    limit = int(np.abs(ints["nearest"].astype(int)).max())
    assert limit <= 64  # 7-bit weights
    assert np.abs(ints["gptq"].astype(int)).max() <= limit
    assert not np.array_equal(ints["gptq"], ints["nearest"])


def test_gptq_round_refuses_a_bad_integer_limit() -> None:
    with pytest.raises(ConfigError, match="qmax"):
        gptq_round(np.ones((2, 3)), np.eye(3), np.ones(2), qmax=200)
