from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
from export_runs import built

from tactedge.cli import main

# Every test here needs the smoke-trained run and its exported bundles (minutes).
pytestmark = pytest.mark.slow


def _bench(*args: str) -> dict:  # type: ignore[type-arg]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["bench", *args, "--json"])
    assert rc == 0
    return json.loads(out.getvalue())  # type: ignore[no-any-return]


def test_bench_bundle_alone_rebuilds_the_test_split() -> None:
    b = built()
    doc = _bench(str(b.int8), "--repeats", "3")
    assert doc["test_windows"] == b.int8_report["test_windows"]
    (v,) = doc["variants"]
    assert abs(v["accuracy"] - b.int8_report["accuracy"]["int8"]) < 1e-9
    assert set(v["latency_ms"]) == {"1t", "2t"}
    assert v["latency_ms"]["1t"]["p99"] >= v["latency_ms"]["1t"]["p50"] > 0
    assert v["throughput_wps"] > 0 and v["size_bytes"] == b.int8.stat().st_size
    assert doc["limits"]["macs"]["total"] > 0


def test_bench_with_baseline_side_by_side_and_plot(tmp_path) -> None:  # type: ignore[no-untyped-def]
    b = built()
    png = tmp_path / "acc_vs_latency.png"
    doc = _bench(str(b.int8), "--baseline", str(b.run), "--repeats", "2", "--plot", str(png))
    names = [v["name"] for v in doc["variants"]]
    assert names[0] == "ORT fp32 conv2d" and "torch eager fp32" in names
    assert any("QOperator" in n for n in names) and names[-1].startswith("bundle")
    n = doc["test_windows"]
    assert n == b.int8_report["test_windows"]
    by_name = {v["name"]: v for v in doc["variants"]}
    for v in doc["variants"]:
        assert v["finite"]
        # accuracy and agreement are counts of these n windows, not just numbers in [0, 1]
        for key in ("accuracy", "agreement_vs_ort_fp32"):
            assert abs(v[key] * n - round(v[key] * n)) < 1e-6, (v["name"], key)
    assert doc["variants"][0]["agreement_vs_ort_fp32"] == 1.0
    # The same graphs on the same windows give the export's own figures.
    assert by_name["ORT fp32 conv2d"]["accuracy"] == pytest.approx(
        b.int8_report["accuracy"]["fp32"])
    bundle = doc["variants"][-1]
    assert bundle["accuracy"] == pytest.approx(b.int8_report["accuracy"]["int8"])
    assert bundle["agreement_vs_ort_fp32"] == pytest.approx(b.int8_report["top1_agreement"])
    # torch and onnxruntime run one fp32 network: they pick the same class nearly always.
    assert by_name["torch eager fp32"]["agreement_vs_ort_fp32"] >= 0.95
    assert doc["speedup_bundle_vs_ort_fp32"] > 0 and doc["speedup_bundle_vs_torch"] > 0
    assert doc["limits"]["macs_conv2d_graph"]["total"] > 0
    # every variant has its own floor from its own graph; the int8 forms count more MACs
    # than the fp32 graph they come from (the split first layer), never fewer
    fp32_macs = by_name["ORT fp32 conv2d"]["macs"]
    assert by_name["torch eager fp32"]["macs"] == fp32_macs
    for v in doc["variants"]:
        if "floor_note" in v:  # QOperator graphs: QGemm's shapes are not inferred
            assert "QOperator" in v["name"], v["name"]
            continue
        assert set(v["floor_ms"]) == set(v["vs_floor"]) == {"1t", "2t"}
        assert v["floor_ms"]["2t"] <= v["floor_ms"]["1t"]
    assert bundle["macs"] == doc["limits"]["macs"]["total"] >= fp32_macs
    assert isinstance(doc["below_floor"], list)  # listed, and warned about, when any
    assert doc["limits"]["peak"]["int8_gmacs"] > 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_bundle_alone_refuses_a_dataset_that_is_not_its_own(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import shutil

    from tactedge.data import load_dataset, save_dataset

    b = built()
    bundle = tmp_path / "int8.onnx"
    shutil.copy(b.int8, bundle)
    # same file name beside the bundle, other content: provenance's digest tells them apart
    ds = load_dataset(b.int8.parent / "small.tedata")
    save_dataset(ds.subset(np.arange(len(ds) - 1)), tmp_path / "small.tedata")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["bench", str(bundle), "--repeats", "1", "--json"])
    assert rc == 1
