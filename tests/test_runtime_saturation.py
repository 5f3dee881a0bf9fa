"""The int8 saturation probe and what the runtime says of a bundle on a saturating CPU."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import onnxruntime as ort
import pytest
from runtime_bundles import LEGACY_SHIPPED

from tactedge.runtime import saturation
from tactedge.runtime.bundle import Bundle


def test_the_probe_is_the_qlinearconv_its_doc_says() -> None:
    onnx = pytest.importorskip("onnx")
    from onnx import numpy_helper

    model = onnx.load_from_string(saturation.PROBE_MODEL)
    onnx.checker.check_model(model)
    (node,) = model.graph.node
    assert node.op_type == "QLinearConv"
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    assert inits["w"].dtype == np.int8 and inits["w"].tolist() == [[[[127]], [[127]]]]
    assert float(inits["ys"]) == pytest.approx(64770 / saturation.EXACT)
    # What a kernel that saturates each pair at 32767 gives, rounded as QLinearConv rounds.
    assert round(32767 / float(inits["ys"])) == saturation.SATURATED


def test_the_probe_tells_exact_from_saturating_on_this_cpu() -> None:
    value = saturation.probe_value()
    assert value in (saturation.EXACT, saturation.SATURATED)
    assert saturation.u8s8_saturates() is (value == saturation.SATURATED)


def test_onnxruntimes_precise_mode_is_exact_on_this_cpu() -> None:
    """Where the kernels saturate this is the remedy the runtime relies on (the probe
    gives 101 without it on such CPUs); where they do not, the mode must not hurt."""
    assert saturation.probe_value(precise=True) == saturation.EXACT
    assert saturation.precise_kernels_exact() is True


def _quant(**kw: object) -> dict[str, object]:
    return {"quantization": {"reduce_range": False, **kw}}


def test_which_bundles_are_warned_about(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(saturation, "u8s8_saturates", lambda: True)
    assert saturation.bundle_warnings("int8", _quant())  # a bundle from before 'portable'
    assert saturation.bundle_warnings("int8", _quant(portable=False, input_bits=8))
    assert "saturate" in saturation.bundle_warnings("int8", {})[0]
    assert saturation.bundle_warnings("int8", _quant(portable=True)) == ()
    assert saturation.bundle_warnings("int8", {"quantization": {"reduce_range": True}}) == ()
    assert saturation.bundle_warnings("fp32", _quant()) == ()
    # A recalibrated bundle runs its parent's graph: the parent's quantization decides.
    assert saturation.bundle_warnings("int8", {"parent": _quant(portable=True)}) == ()
    assert saturation.bundle_warnings("int8", {"parent": _quant()})
    # It says what the runtime does instead on this machine.
    monkeypatch.setattr(saturation, "precise_kernels_exact", lambda: True)
    assert "precise mode" in saturation.bundle_warnings("int8", _quant())[0]
    monkeypatch.setattr(saturation, "precise_kernels_exact", lambda: False)
    (text,) = saturation.bundle_warnings("int8", _quant())
    assert "unfused" in text and "precise" not in text
    monkeypatch.setattr(saturation, "u8s8_saturates", lambda: False)
    assert saturation.bundle_warnings("int8", _quant()) == ()
    monkeypatch.setattr(saturation, "u8s8_saturates", lambda: None)  # the probe could not tell
    assert saturation.bundle_warnings("int8", _quant()) == ()


def test_a_bundle_at_risk_is_loaded_with_its_warning_logged_once(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    from runtime_bundles import make_metadata, write_bundle

    from tactedge.daemon.protocol import model_info
    from tactedge.runtime import bundle as bundle_mod

    monkeypatch.setattr(saturation, "u8s8_saturates", lambda: True)
    monkeypatch.setattr(bundle_mod, "_WARNED", set())
    # What an int8 bundle exported before 'portable' says of itself.
    meta = replace(make_metadata(), precision="int8",
                   report={"quantization": {"reduce_range": False, "input_bits": None}})
    path = write_bundle(tmp_path / "old.onnx", meta)
    with caplog.at_level(logging.WARNING, logger="tactedge.runtime.bundle"):
        first, second = Bundle.load(path), Bundle.load(path)
    assert first.warnings and first.warnings == second.warnings
    logged = [r for r in caplog.records if "saturate" in r.getMessage()]
    assert len(logged) == 1 and str(path) in logged[0].getMessage()
    assert model_info(first)["warnings"] == list(first.warnings)  # a daemon's hello says it
    # It runs with kernels that cannot saturate: onnxruntime's uint8×uint8 ones where
    # the probe shows them exact (on every CPU this suite has met), else the graph as
    # written, unfused.
    so = first.session.get_session_options()
    assert so.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    assert so.get_session_config_entry(saturation.PRECISE_KEY) == "1"
    monkeypatch.setattr(saturation, "precise_kernels_exact", lambda: False)
    level = Bundle.load(path).session.get_session_options().graph_optimization_level
    assert level == ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    monkeypatch.undo()
    monkeypatch.setattr(saturation, "u8s8_saturates", lambda: True)
    portable = replace(meta, report={"quantization": {"reduce_range": False, "portable": True}})
    new = Bundle.load(write_bundle(tmp_path / "new.onnx", portable))
    assert new.warnings == ()
    so = new.session.get_session_options()
    assert so.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    with pytest.raises(RuntimeError):  # the fast uint8×int8 kernels: no precise mode
        so.get_session_config_entry(saturation.PRECISE_KEY)
    monkeypatch.setattr(saturation, "u8s8_saturates", lambda: False)
    assert Bundle.load(path).warnings == ()


def _window_batch(b: Bundle) -> npt.NDArray[np.float32]:
    rng = np.random.default_rng(0)
    shape = (8, 1, b.metadata.window.length, b.metadata.geometry.taxels)
    return np.clip(rng.standard_normal(shape), -3, 3).astype(np.float32)


def _against_exact(path: Path, x: npt.NDArray[np.float32]) -> Callable[[np.ndarray], float]:
    """RMS error relative to the graph run as written (no fusion: its float arithmetic
    gives the int8 model's exact integers at these sizes)."""
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    exact = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    want = exact.run(["logits"], {"window": x})[0]

    def rel(a: np.ndarray) -> float:
        return float(np.sqrt(((a - want) ** 2).mean() / (want ** 2).mean()))

    return rel


def test_the_formerly_shipped_model_runs_exactly_where_the_kernels_saturate() -> None:
    """On a CPU whose kernels saturate, Bundle runs the model shipped until 2026-12-23
    (pre-portable) with kernels that cannot and gets the int8 model's logits; elsewhere
    it keeps the fast ones. The graph as written (no fusion) is the reference: its float
    arithmetic gives the exact integers at these sizes."""
    path = LEGACY_SHIPPED
    b = Bundle.load(path)
    x = _window_batch(b)
    rel = _against_exact(path, x)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    fused = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    if saturation.u8s8_saturates():
        assert b.warnings
        # Fused kernels requantize in their own rounding (as on a CPU with VNNI):
        # 2-6e-5 RMS measured on such inputs; the graph as written differs by float
        # summation order only. The saturating kernels: 5-7e-3 measured.
        precise = saturation.precise_kernels_exact()
        assert rel(b.run(x)[0]) < (5e-4 if precise else 1e-5)
        assert rel(fused.run(["logits"], {"window": x})[0]) > 2e-3  # what it avoids
    else:
        assert b.warnings == ()
        assert rel(b.run(x)[0]) < 1e-3


def test_the_shipped_model_is_portable_and_exact_with_fused_kernels(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The shipped model is exported portable: no warning even where the probe says the
    kernels saturate, sessions keep the fused kernels, and on this CPU (whichever it is)
    they give the int8 graph's own logits. The formerly shipped model, run the same way,
    is 2.7 % RMS off on a CPU without VNNI (docs/export.md)."""
    from tactedge.runtime.bundle import default_model_path

    path = default_model_path()
    b = Bundle.load(path)
    assert b.metadata.report["quantization"]["portable"] is True
    assert b.warnings == ()
    x = _window_batch(b)
    # Measured on a Zen 3 with AVX2 only (saturating kernels): 2e-7 on these inputs and
    # 9e-5 on the test windows; the formerly shipped model's fused kernels: 5e-3 here.
    assert _against_exact(path, x)(b.run(x)[0]) < 1e-3
    monkeypatch.setattr(saturation, "u8s8_saturates", lambda: True)
    again = Bundle.load(path)
    assert again.warnings == ()
    so = again.session.get_session_options()
    assert so.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    with pytest.raises(RuntimeError):  # the fast uint8×int8 kernels: no precise mode
        so.get_session_config_entry(saturation.PRECISE_KEY)
