"""The MAC counter on graphs small enough to count by hand: taps on zero padding are
not multiply-accumulates of the input and are counted apart."""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from tactedge.export.report import conv_taps, count_macs  # noqa: E402


def _model(nodes: list, inits: dict[str, tuple[int, ...]], x: list, y: list) -> bytes:  # type: ignore[type-arg]
    g = helper.make_graph(
        nodes, "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, x)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, y)],
        [numpy_helper.from_array(np.zeros(s, np.float32), n) for n, s in inits.items()])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def _padded_net() -> bytes:
    """x [N, 2, 6, 4] → Conv 5×3 pads 2/1 → [N, 3, 6, 4] → Conv 3×1 stride 2 pad 1 →
    [N, 2, 3, 4] → Flatten [N, 24] → Gemm 24 → 5."""
    nodes = [
        helper.make_node("Conv", ["x", "w1"], ["a"], pads=[2, 1, 2, 1]),
        helper.make_node("Conv", ["a", "w2"], ["b"], pads=[1, 0, 1, 0], strides=[2, 1]),
        helper.make_node("Flatten", ["b"], ["f"]),
        helper.make_node("Gemm", ["f", "w3"], ["y"]),
    ]
    return _model(nodes, {"w1": (3, 2, 5, 3), "w2": (2, 3, 3, 1), "w3": (24, 5)},
                  ["N", 2, 6, 4], ["N", 5])


def test_count_macs_leaves_out_the_taps_on_zero_padding() -> None:
    # conv1, time axis (6 in, 6 out, kernel 5, pad 2): output o reads o-2..o+2, of which
    # 3, 4, 5, 5, 4, 3 lie inside -> 24 taps of 30; taxel axis (4, kernel 3, pad 1):
    # 2, 3, 3, 2 -> 10 of 12. MACs: C_out 3 x C_in 2 x 24 x 10 = 1440 (dense: 3·6·4 · 2·5·3
    # = 2160).
    # conv2, time (6 in, 3 out, kernel 3, stride 2, pad 1): o reads 2o-1..2o+1: 2, 3, 3
    # -> 8 of 9; taxel kernel 1: 4. MACs: 2 x 3 x 8 x 4 = 192 (dense: 2·3·4 · 3·3 = 216).
    # Gemm: 24 x 5 = 120.
    macs = count_macs(_padded_net())
    assert macs == {"Conv": 1440 + 192, "Gemm": 120, "total": 1752,
                    "padded_total": 2160 + 216 + 120}
    assert count_macs(_padded_net(), batch=3) == {k: 3 * v for k, v in macs.items()}


def test_count_macs_reads_auto_pad() -> None:
    # SAME_UPPER, kernel 4 over 5 steps: 3 padded steps, 1 before and 2 after; output o
    # reads o-1..o+2: 3, 4, 4, 3, 2 inside -> 16 taps of 20.
    node = helper.make_node("Conv", ["x", "w"], ["y"], auto_pad="SAME_UPPER")
    macs = count_macs(_model([node], {"w": (1, 1, 4)}, [1, 1, 5], [1, 1, 5]))
    assert macs == {"Conv": 16, "total": 16, "padded_total": 20}


def test_conv_taps_counts_what_lies_inside() -> None:
    assert conv_taps(6, 6, 5, pad_begin=2) == 24
    assert conv_taps(6, 3, 3, stride=2, pad_begin=1) == 8
    assert conv_taps(7, 3, 3, dilation=2, pad_begin=0) == 9  # valid: nothing padded
    # dilation 2, pad 2: output o reads o-2, o, o+2 -> 2, 2, 3, 2, 2 inside
    assert conv_taps(5, 5, 3, dilation=2, pad_begin=2) == 11
