"""The SDK examples run as an integrator would run them (tiny model, tiny data)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from runtime_bundles import write_bundle

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _run(*args: str) -> str:
    out = subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, timeout=120, check=True
    )
    return out.stdout


def test_stream_predictions_example(tmp_path: Path) -> None:
    model = write_bundle(tmp_path / "tiny.onnx")
    url = "sim://?material=1&seed=1&speed=max&faults=drop@30"
    out = _run(str(EXAMPLES / "stream_predictions.py"), url, "--model", str(model), "--count", "40")
    lines = out.splitlines()
    assert sum("latency" in ln for ln in lines) == 40
    assert lines[-1].startswith("40 predictions") and "2 lost" in lines[-1]


def test_classify_dataset_example(tmp_path: Path) -> None:
    from tactedge.data import save_dataset
    from tactedge.data.synth import synthesize

    data = tmp_path / "tiny.tedata"
    save_dataset(synthesize(materials=3, per_class=2, length=20, seed=0), data)
    model = write_bundle(tmp_path / "tiny.onnx")
    out = _run(str(EXAMPLES / "classify_dataset.py"), str(data), "--model", str(model))
    assert out.startswith("accuracy ") and "on 6 labelled samples" in out
    counts = [int(ln.split()[-1]) for ln in out.splitlines()[1:]]
    assert sum(counts) == 6


def test_fused_decisions_example(tmp_path: Path) -> None:
    model = write_bundle(tmp_path / "tiny.onnx")  # 4x4 at 750 Hz, window 20, no contact gate
    url = "sim://?material=1&seed=1&speed=max&faults=drop@30"
    out = _run(str(EXAMPLES / "fused_decisions.py"), url, "--model", str(model),
               "--fuse", "3", "--stride", "5", "--count", "30")
    lines = out.splitlines()
    fused = [int(ln.split("fused(")[1].split(")")[0]) for ln in lines if "fused(" in ln]
    assert len(fused) == 30 and max(fused) == 3
    # the drop at report 30 is a gap: the episode starts again from one window
    assert fused.index(3) < len(fused) - 1 and 1 in fused[fused.index(3):]
    assert lines[-1].startswith("2 contact episodes")
