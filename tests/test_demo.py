"""``tactedge demo`` and ``tactedge info`` in short modes, with the shipped model and a tiny one."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from runtime_bundles import make_metadata, write_bundle

from tactedge.cli import main
from tactedge.runtime.bundle import Bundle, default_model_path
from tactedge.runtime.classifier import Classifier


def test_default_model_ships_and_loads() -> None:
    path = default_model_path()
    assert path.is_file() and path.stat().st_size <= 2_000_000  # "<= 2 MB"
    bundle = Bundle.load(path)
    meta = bundle.metadata
    assert meta.precision == "int8"
    assert meta.provenance["dataset"] and meta.provenance["method"]
    assert "accuracy" in meta.report
    assert Classifier.load(path).class_names == meta.class_names


def test_demo_short_with_the_shipped_model(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["demo", "--speed", "max", "--seconds", "2", "--material", "0", "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    s = doc["summary"]
    meta = Bundle.load(default_model_path()).metadata
    per = (1500 - meta.window.length) // meta.window.stride + 1
    assert s["frames"] == 1500 and s["windows"] == per
    # A gated bundle keeps idle / onset windows from the model: they are counted instead.
    assert s["predictions"] + s["no_contact"] == per and s["predictions"] == len(doc["predictions"])
    # These 1500 frames of material 0 (seeded) hold a steady contact the gate lets through.
    assert s["predictions"] >= 1
    preds = doc["predictions"]
    assert all(p["true"] == meta.class_names[0] for p in preds)
    assert s["accuracy"] == pytest.approx(sum(p["label"] == p["true"] for p in preds) / len(preds))
    assert s["latency_ms_p99"] >= s["latency_ms_p50"] > 0
    assert s["dropped_gap"] == 0 and s["lost_frames"] == 0
    lo, hi = s["accuracy_ci95"]
    assert lo <= s["accuracy"] <= hi and hi - lo > 0.1  # a handful of windows: a wide interval


@pytest.mark.parametrize(
    ("correct", "n", "lo", "hi"),
    # Wilson score intervals at z = 1.96, worked by hand from the formula: 0/10 has the
    # well-known upper bound z^2 / (n + z^2) = 0.2775.
    [(0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0), (7, 13, 0.2914, 0.7679)],
)
def test_the_demo_s_interval_is_wilson_s(correct: int, n: int, lo: float, hi: float) -> None:
    from tactedge.commands.demo import _wilson

    assert _wilson(correct, n) == pytest.approx((lo, hi), abs=1e-4)
    assert _wilson(0, 0) is None


def test_demo_human_output_with_a_tiny_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = write_bundle(tmp_path / "tiny.onnx", make_metadata(length=50, stride=25))
    rc = main(["demo", "--model", str(model), "--speed", "max", "--seconds", "0.2"])
    assert rc == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if "latency" in ln and "pred" in ln]
    # Three materials of a 3-class model, 150 frames each: (150 - 50) / 25 + 1 = 5 per material.
    assert len(lines) == 15
    assert "summary: 15 predictions" in out and "p99" in out


def test_demo_refuses_nonsense(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = write_bundle(tmp_path / "tiny.onnx")
    assert main(["demo", "--model", str(model), "--material", "9", "--speed", "max"]) == 1
    assert main(["demo", "--model", str(model), "--speed", "fast"]) == 1
    assert main(["demo", "--model", str(tmp_path / "missing.onnx")]) == 1
    err = capsys.readouterr().err
    assert "0..2" in err and "--speed" in err and "no bundle" in err


def test_info_human_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = write_bundle(tmp_path / "tiny.onnx")
    assert main(["info", str(model)]) == 0
    out = capsys.readouterr().out
    assert "material_0, material_1, material_2" in out and "4×4 taxels, 750 Hz" in out
    assert main(["info", str(model), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["class_names"] == ["material_0", "material_1", "material_2"]
    assert doc["provenance"]["method"] == "linear"
    assert main(["info"]) == 0  # the shipped model
    assert "provenance:" in capsys.readouterr().out


def test_demo_reports_windows_the_contact_gate_keeps_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A threshold above the normalizer's clip: no window can be in contact.
    gate = {"frame_threshold": 100.0, "min_fraction": 0.95, "statistic": "mean_normalized"}
    model = write_bundle(tmp_path / "gated.onnx", make_metadata(length=50, stride=25, contact=gate))
    assert main(["demo", "--model", str(model), "--speed", "max", "--seconds", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "contact gate: windows in which the skin touches nothing" in out
    assert "summary: 0 predictions" in out and "no contact (not classified) 15" in out
    rc = main(["demo", "--model", str(model), "--speed", "max", "--seconds", "0.2", "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)["summary"]
    assert (s["windows"], s["no_contact"], s["predictions"], s["accuracy"]) == (15, 15, 0, None)
    assert s["contact_gate"]["frame_threshold"] == 100.0


def test_shipped_model_metadata_names_no_path_of_the_build_machine() -> None:
    from runtime_bundles import bundle_document, machine_specific

    doc = bundle_document(default_model_path())
    assert machine_specific(doc) == []
    # the detector itself: what the build once wrote is caught
    assert machine_specific({"built_by": "x --work /tmp/lead/build --resume"})
    assert machine_specific({"source": "/home/u/synth.tedata:train"})
    assert machine_specific({"c": ["tactedge train --data $WORK/s.tds", "50/50", "a/b"]}) == []


def test_shipped_model_states_its_new_day_accuracy_first() -> None:
    """What the robot sees on a day the model never saw, measured on >= 3 recordings."""
    prov = Bundle.load(default_model_path()).metadata.provenance
    acc = prov["accuracy"]
    assert list(acc)[0] == "new_day" and "same_day" in acc
    recs = acc["new_day"]["recordings"]
    assert len(recs) >= 3 and len({r["seed"] for r in recs}) == len(recs)
    mean = sum(r["accuracy"] for r in recs) / len(recs)
    assert acc["new_day"]["accuracy"] == pytest.approx(mean, abs=1e-4)
    assert prov["sim_check"]["kind"].startswith("new-day")


def test_shipped_model_carries_tracking_and_its_class_memory() -> None:
    """The shipped model asks the runtime to track the skin's baseline, says what that is
    worth on the same new days, and carries its class memory (compact, to fit 2 MB) for
    `tactedge recalibrate --add`, one mean per class of its training split."""
    meta = Bundle.load(default_model_path()).metadata
    tracking = meta.baseline_tracking
    assert tracking is not None and tracking.taxels == meta.geometry.taxels
    mem = meta.class_memory
    assert mem is not None and mem.encoding == "compact"
    assert mem.class_names == meta.class_names and mem.tensor is not None
    assert sum(mem.count) == meta.provenance["training"]["split_sizes"]["train"]
    acc = meta.provenance["accuracy"]
    tracked, untracked = acc["new_day_tracked"], acc["new_day"]
    assert [r["seed"] for r in tracked["recordings"]] == [r["seed"]
                                                         for r in untracked["recordings"]]
    mean = sum(r["accuracy"] for r in tracked["recordings"]) / len(tracked["recordings"])
    assert tracked["accuracy"] == pytest.approx(mean, abs=1e-4)
