"""Evaluation: the report's arithmetic, the plot, and a bundle scored through the runtime."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tactedge.errors import ConfigError
from tactedge.runtime.scoring import classification_report


def test_report_counts_and_normalizes() -> None:
    names = ("felt", "oak", "steel")
    rep = classification_report([0, 0, 1, 1, 1, 2], [0, 1, 1, 1, 2, 2], names)
    assert rep["n"] == 6 and rep["accuracy"] == pytest.approx(4 / 6)
    assert rep["confusion"] == [[1, 1, 0], [0, 2, 1], [0, 0, 1]]
    assert rep["per_class_accuracy"] == pytest.approx({"felt": 0.5, "oak": 2 / 3, "steel": 1.0})
    assert np.allclose(np.asarray(rep["confusion_normalized"]).sum(axis=1), 1.0)
    json.dumps(rep)  # plain JSON all the way down


def test_absent_class_has_no_accuracy_and_bad_labels_are_refused() -> None:
    rep = classification_report([0, 0], [0, 1], ("a", "b", "c"))
    assert rep["per_class_accuracy"]["c"] is None and rep["confusion_normalized"][2] == [0, 0, 0]
    with pytest.raises(ConfigError):
        classification_report([0, 3], [0, 1], ("a", "b"))
    with pytest.raises(ConfigError):
        classification_report([0, 1], [0], ("a", "b"))


def test_plot_writes_a_png(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from tactedge.runtime.scoring import plot_confusion

    rep = classification_report([0, 1, 1], [0, 1, 0], ("a", "b"))
    plot_confusion(rep, ("a", "b"), tmp_path / "cm.png")
    assert (tmp_path / "cm.png").read_bytes()[:4] == b"\x89PNG"
    assert [p.name for p in tmp_path.iterdir()] == ["cm.png"]  # no temp file left behind


@pytest.mark.slow
def test_bundle_is_scored_through_the_runtime(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Train (smoke) → export fp32 → eval the bundle; it agrees with eval of the run."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from tactedge.cli import main
    from tactedge.data import save_dataset
    from tactedge.data.synth import synthesize
    from tactedge.geometry import SensorGeometry

    data = tmp_path / "d.tds"
    save_dataset(synthesize(materials=3, per_class=14, geometry=SensorGeometry(2, 3), length=60),
                 data)
    run_dir, bundle = tmp_path / "run", tmp_path / "m.onnx"
    assert main(["train", "--data", str(data), "--out", str(run_dir), "--profile", "smoke",
                 "--quiet", "--seed", "1"]) == 0
    assert main(["export", str(run_dir), "--out", str(bundle), "--precision", "fp32"]) == 0
    capsys.readouterr()
    assert main(["eval", str(run_dir), "--data", str(data), "--json"]) == 0
    of_run = json.loads(capsys.readouterr().out)
    assert main(["eval", str(bundle), "--data", str(data), "--json"]) == 0
    of_bundle = json.loads(capsys.readouterr().out)
    assert of_bundle["kind"] == "bundle" and of_bundle["split"] == "full"
    assert of_bundle["n"] == of_run["n"] == 30
    # fp32 ONNX and torch may differ on a borderline window or two, never more.
    agree = np.trace(np.asarray(of_bundle["confusion"])) - np.trace(np.asarray(of_run["confusion"]))
    assert abs(int(agree)) <= 2
