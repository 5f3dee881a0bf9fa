from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from tactedge.errors import ConfigError
from tactedge.export.onnx_export import build_export_module, fold_batchnorm, to_onnx_bytes
from tactedge.export.report import count_macs, make_session
from tactedge.train.model import build_model


def _model(length: int = 60, taxels: int = 3, classes: int = 4, **kw: object) -> torch.nn.Module:
    torch.manual_seed(0)
    m = build_model({"length": length, "taxels": taxels, "classes": classes,
                     "channels": [4, 8, 8], "hidden": 16, **kw})
    # Non-trivial BN statistics, so folding has something to get wrong.
    for mod in m.modules():
        if isinstance(mod, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
    return m.eval()


def test_fold_batchnorm_removes_bn_and_keeps_outputs() -> None:
    m = _model()
    folded = fold_batchnorm(m)
    assert not any(isinstance(x, torch.nn.modules.batchnorm._BatchNorm) for x in folded.modules())
    assert any(isinstance(x, torch.nn.modules.batchnorm._BatchNorm) for x in m.modules())
    x = torch.randn(3, 1, 60, 3)
    with torch.no_grad():
        for a, b in zip(m(x), folded(x), strict=True):
            assert torch.allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("taxels", [1, 3, 9, 16])
def test_taxel_major_form_equals_model(taxels: int) -> None:
    m = _model(taxels=taxels, length=45)
    tm = build_export_module(m, "taxel-major")
    x = torch.randn(2, 1, 45, taxels) * 3
    with torch.no_grad():
        (la, ea), (lb, eb) = m(x), tm(x)
    assert torch.allclose(la, lb, atol=1e-4)
    assert torch.allclose(ea, eb, atol=1e-4)


def test_auto_int8_form_depends_on_the_taxel_count() -> None:
    from tactedge.export.onnx_export import auto_int8_form

    assert auto_int8_form(_model(taxels=16)) == "taxel-major"  # 16 / 5 = 3.2
    assert auto_int8_form(_model(taxels=9)) == "taxel-major"
    assert auto_int8_form(_model(taxels=64)) == "conv2d"  # 64 / 5 = 12.8: too many zeros


def test_unknown_form_is_refused() -> None:
    with pytest.raises(ConfigError, match="graph form"):
        build_export_module(_model(), "winograd")  # type: ignore[arg-type]


@pytest.mark.slow  # two torch exports through the onnx checker
@pytest.mark.parametrize("form", ["conv2d", "taxel-major"])
def test_onnx_graph_contract(form: str) -> None:
    m = _model()
    data = to_onnx_bytes(build_export_module(m, form), 60, 3)  # type: ignore[arg-type]
    proto = onnx.load_from_string(data)
    onnx.checker.check_model(proto, full_check=True)
    assert max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert [i.name for i in proto.graph.input] == ["window"]
    assert [o.name for o in proto.graph.output] == ["logits", "embedding"]
    assert "BatchNormalization" not in {n.op_type for n in proto.graph.node}
    # One file: every weight inline.
    assert all(t.data_location != onnx.TensorProto.EXTERNAL for t in proto.graph.initializer)
    dim0 = proto.graph.input[0].type.tensor_type.shape.dim[0]
    assert dim0.dim_param == "N"
    sess = make_session(data)
    for n in (1, 5):  # dynamic batch
        x = np.random.default_rng(n).standard_normal((n, 1, 60, 3)).astype(np.float32)
        logits, emb = sess.run(None, {"window": x})
        with torch.no_grad():
            ref_l, ref_e = m(torch.from_numpy(x))
        assert logits.shape == (n, 4) and emb.shape == (n, 8 * 3)
        assert np.abs(logits - ref_l.numpy()).max() <= 1e-4
        assert np.abs(emb - ref_e.numpy()).max() <= 1e-4
    # MACs read off the graph against the formula: L_out · T · C_out · C_in · kt · kx
    # per conv (taxel kernel capped at 3 for 3 taxels; pools 4/4/4: 60 → 15 → 4 → 1),
    # counting only the taps on the input: time kernel 15, 7 padded steps each side,
    # over 60 steps reads 60·15 − 2·(7+6+…+1) = 844 taps, over 15 steps 225 − 56 = 169,
    # over 4 steps all 4·4 = 16; the taxel kernel 3 over 3 taxels, 1 padded each side, 7.
    macs = count_macs(data)
    conv1, dense1 = 4 * 1 * 844 * 7, 60 * 3 * 4 * 1 * 15 * 3
    if form == "taxel-major":  # the banded Conv1d: T inputs, C·T outputs, kernel 15
        conv1, dense1 = (4 * 3) * 3 * 844, 60 * (4 * 3) * 3 * 15
    conv = conv1 + 8 * 4 * 169 * 7 + 8 * 8 * 16 * 7
    dense = dense1 + (15 * 3 * 8 * 4 + 4 * 3 * 8 * 8) * 15 * 3
    gemm = 8 * 3 * 16 + 16 * 4
    assert macs == {"Conv": conv, "Gemm": gemm, "total": conv + gemm,
                    "padded_total": dense + gemm}
    assert count_macs(data, batch=4)["total"] == 4 * (conv + gemm)


def _options(session: object) -> dict[str, object]:
    """What decides how a session runs, read back from the live session."""
    from tactedge.runtime.saturation import PRECISE_KEY
    from tactedge.runtime.sessions import SESSION_CONFIG

    so = session.get_session_options()  # type: ignore[attr-defined]
    seen: dict[str, object] = {
        a: str(getattr(so, a))
        for a in ("intra_op_num_threads", "inter_op_num_threads", "execution_mode",
                  "execution_order", "graph_optimization_level", "enable_cpu_mem_arena",
                  "enable_mem_pattern", "use_deterministic_compute", "log_severity_level")
    }
    for key in (*SESSION_CONFIG, PRECISE_KEY):
        try:
            seen[key] = so.get_session_config_entry(key)
        except RuntimeError:  # onnxruntime: "does not have configuration with key"
            seen[key] = None
    return seen


@pytest.mark.parametrize("threads", [1, 2])
def test_report_latency_session_is_the_runtime_session(threads: int) -> None:
    """export's report and the bench time sessions with the runtime's very options."""
    from tactedge.runtime.bundle import Bundle, default_model_path

    data = default_model_path().read_bytes()
    bundle = Bundle.from_bytes(data, threads=threads)
    robot = _options(bundle.session)
    assert robot["session.inter_op.allow_spinning"] == "0"
    assert robot["intra_op_num_threads"] == str(threads)
    # Kernels that cannot saturate where this CPU's would on it (test_runtime_saturation).
    assert _options(make_session(data, threads, exact_int8=bool(bundle.warnings))) == robot


@pytest.mark.parametrize(("taxels", "tried"), [(16, ["taxel-major", "conv2d"]),
                                               (60, ["conv2d", "taxel-major"]),
                                               (100, ["conv2d"])])
def test_the_int8_form_candidates_follow_the_band_blowup(taxels: int, tried: list[str],
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Both forms are timed while the banded form's first layer stays within 16x the MACs
    (T / kx); past that it cannot win and is not exported (16x16 would cost minutes)."""
    from types import SimpleNamespace

    import tactedge.export.pipeline as pipeline

    seen: list[str] = []

    def candidate(run, options, form, logits32):  # type: ignore[no-untyped-def]
        seen.append(form)
        return pipeline._Candidate(form, pipeline._Graph(b"", None, logits32), b"",
                                   {"top1_agreement": 1.0}, None)

    monkeypatch.setattr(pipeline, "_int8_candidate", candidate)
    monkeypatch.setattr(pipeline, "interleaved_ms",
                        lambda calls, repeats, **_: [np.ones(3) for _ in calls])
    run = SimpleNamespace(model=_model(taxels=taxels), test_x=np.zeros((1, 1, 60, taxels),
                                                                        np.float32))
    chosen, choice = pipeline._choose_form(run, pipeline.ExportOptions(), np.zeros((1, 4)),
                                           lambda _: None)  # type: ignore[arg-type]
    assert seen == tried and [c["form"] for c in choice["candidates"]] == tried
    assert chosen.form == tried[0]  # equal timings: the rule's form is kept
