"""``tactedge recalibrate``: the command, its guarantees, and the robot-side install only."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from recal_fixtures import class_windows
from runtime_bundles import make_metadata, model_bytes

from tactedge.cli import main
from tactedge.data import Dataset, save_dataset
from tactedge.recalibrate import Shots
from tactedge.recalibrate.touches import Capture
from tactedge.runtime.bundle import Bundle

LABELS = ["oak", "felt", "steel"]


def _dataset(shots: Shots, path: Path) -> Path:
    names = tuple(dict.fromkeys(shots.labels))
    n, length, taxels = shots.raw.shape
    ds = Dataset(samples=shots.raw.reshape(n, length, 4, taxels // 4),
                 labels=np.array([names.index(s) for s in shots.labels], np.int64),
                 class_names=names)
    save_dataset(ds, path)
    return path


def _parent(tmp_path: Path) -> Path:
    p = tmp_path / "parent.onnx"
    meta = make_metadata(dim=8)
    meta = replace(meta, report={**meta.report, "quantization": {"portable": True}})
    p.write_bytes(model_bytes(meta))
    return p


def test_json_report_and_the_new_bundle_loads(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    parent = _parent(tmp_path)
    before = parent.read_bytes()
    data = _dataset(class_windows(LABELS, 4), tmp_path / "shots.tedata")
    out = tmp_path / "new.onnx"
    rc = main(["recalibrate", "--model", str(parent), "--out", str(out), "--data", str(data),
               "--json"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["classes"] == 3 and rep["held_out_accuracy"] is not None
    assert set(rep["per_class_accuracy"]) == set(LABELS)
    assert rep["changed"]["added"] == LABELS and rep["convergence"]["converged"]
    assert parent.read_bytes() == before  # the parent is never modified
    b = Bundle.load(out)
    lineage = b.metadata.provenance["lineage"]
    assert b.metadata.format_version == 2 and lineage["mode"] == "fresh"
    assert lineage["parent"]["sha256"] == __import__("hashlib").sha256(before).hexdigest()
    # The parent's graph still runs: its quantization stays for the runtime's saturation check.
    assert b.metadata.report["parent"]["quantization"] == {"portable": True}
    assert lineage["shots"]["sha256"] == Shots.from_dataset(
        __import__("tactedge.data", fromlist=["load_dataset"]).load_dataset(data)).digest()


def test_human_report_names_what_changed(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    parent = _parent(tmp_path)
    data = _dataset(class_windows(LABELS, 3), tmp_path / "shots.tedata")
    assert main(["recalibrate", "--model", str(parent), "--out", str(tmp_path / "n.onnx"),
                 "--data", str(data)]) == 0
    text = capsys.readouterr().out
    assert "leave-one-out" in text and "vs the parent" in text


def test_info_names_the_head_of_a_recalibrated_bundle(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    parent = _parent(tmp_path)
    data = _dataset(class_windows(LABELS, 3), tmp_path / "shots.tedata")
    out = tmp_path / "n.onnx"
    assert main(["recalibrate", "--model", str(parent), "--out", str(out), "--data",
                 str(data), "--json"]) == 0
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "v2" in text and "head        linear on embedding [8] → 3 classes" in text
    assert "lineage.mode" in text


def test_a_recorded_nan_is_refused_naming_the_sample_and_nothing_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    parent = _parent(tmp_path)
    shots = class_windows(LABELS, 3)
    raw = shots.raw.astype(np.float32)
    raw[4, 2, 9] = np.nan
    data = _dataset(Shots(raw, shots.labels), tmp_path / "shots.tedata")
    out = tmp_path / "n.onnx"
    rc = main(["recalibrate", "--model", str(parent), "--out", str(out), "--data", str(data)])
    assert rc == 1 and not out.exists()
    err = capsys.readouterr().err
    assert "sample 4 ('felt')" in err and "step 2, taxel 9" in err and len(err.splitlines()) == 1


def test_out_equal_to_parent_is_refused(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    parent = _parent(tmp_path)
    before = parent.read_bytes()
    data = _dataset(class_windows(LABELS, 3), tmp_path / "shots.tedata")
    rc = main(["recalibrate", "--model", str(parent), "--out", str(parent), "--data", str(data),
               "--force"])
    assert rc == 1 and "never modified" in capsys.readouterr().err
    assert parent.read_bytes() == before


def test_install_replaces_the_daemon_model_and_a_running_daemon_reloads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from daemon_harness import TINY_SIM, Daemon

    parent = _parent(tmp_path)
    installed = tmp_path / "daemon.onnx"
    installed.write_bytes(parent.read_bytes())
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(installed))
    try:
        data = _dataset(class_windows(LABELS, 3), tmp_path / "shots.tedata")
        conf = tmp_path / "daemon.toml"
        conf.write_text(f'model = "{installed}"\nsocket = "{d.socket}"\n')
        assert main(["recalibrate", "--model", str(installed), "--out",
                     str(tmp_path / "n.onnx"), "--data", str(data), "--install",
                     "--daemon-config", str(conf), "--json"]) == 0
        assert Bundle.load(installed).metadata.class_names == tuple(LABELS)
        # the daemon's model was the parent: its old bytes are kept beside it
        assert (tmp_path / "daemon.onnx.previous").read_bytes() == parent.read_bytes()
        reloaded = json.loads(capsys.readouterr().out)["daemon_reload"]
        assert reloaded["ok"] is True
        assert reloaded["model"]["class_names"] == LABELS
        assert reloaded["model"]["digest"] == Bundle.load(installed).digest
    finally:
        assert d.stop() == 0


def test_interactive_capture_waits_for_contact_and_redoes_bad_touches() -> None:
    from tactedge.frame import FrameBatch
    from tactedge.runtime.contact import ContactGate

    gate = ContactGate(frame_threshold=0.0, min_fraction=0.95).to_dict()
    meta = make_metadata(dim=8, contact=gate)  # offset 100, scale 50: contact above 100
    rng = np.random.default_rng(0)

    def frames(level: float, n: int) -> np.ndarray:
        return np.clip(level + rng.normal(0, 3, (n, 16)), 0, 255).astype(np.uint8)

    stream = [frames(20, 30), frames(150, 15),  # idle, then a touch too short for a window
              frames(20, 5), frames(150, 20),  # idle again, then a whole touch: shot 1
              frames(255, 20),  # a hard press: saturated, redone
              frames(160, 20)]  # shot 2
    batches = []
    for block in stream:
        n = len(block)
        batches.append(FrameBatch(seq=np.arange(n, dtype=np.int64),
                                  t_device=np.arange(n, dtype=np.int64),
                                  t_host=np.zeros(n), taxels=block,
                                  lost_before=np.zeros(n, np.int64)))
    said: list[str] = []
    cap = Capture(meta, batches, say=said.append, ask=None)
    shots = cap.collect(["oak"], 2)
    assert shots.raw.shape == (2, 20, 16) and cap.redone == 1
    assert shots.raw[0].mean() > 120 and shots.raw[1].mean() > 120
    assert any("saturated" in s for s in said)


def test_interactive_capture_of_a_tracking_bundle_sees_the_tracked_frames() -> None:
    """The skin idles 10 digits above the bundle's reference: once its tracker has
    followed the idle frames, the touches come out 10 digits lower than they were read."""
    from tactedge.frame import FrameBatch
    from tactedge.runtime.contact import ContactGate

    gate = ContactGate(frame_threshold=0.0, min_fraction=0.95).to_dict()
    fast = {"mode": "track", "reference": [20.0] * 16, "rate_digits_per_s": 200.0,
            "tau_s": 0.05}

    def capture(baseline: dict[str, Any] | None) -> np.ndarray:
        meta = make_metadata(dim=8, contact=gate, baseline=baseline)
        rng = np.random.default_rng(0)
        stream = [np.full((750, 16), 30, np.uint8),  # a second of idle skin, at 30
                  np.clip(150 + rng.normal(0, 3, (40, 16)), 0, 255).astype(np.uint8)]
        batches = [FrameBatch(seq=np.arange(len(b), dtype=np.int64),
                              t_device=np.arange(len(b), dtype=np.int64), t_host=np.zeros(len(b)),
                              taxels=b, lost_before=np.zeros(len(b), np.int64)) for b in stream]
        return Capture(meta, batches, say=lambda _: None, ask=None).collect(["oak"], 1).raw[0]

    raw, tracked = capture(None).astype(float), capture(fast).astype(float)
    assert abs((raw - tracked).mean() - 10.0) < 0.6


def _torch_free_script(tmp_path: Path, out: Path, data: Path, parent: Path) -> str:
    return (
        "import sys, json\n"
        "from tactedge.cli import main\n"
        f"rc = main(['recalibrate', '--model', {str(parent)!r}, '--out', {str(out)!r}, "
        f"'--data', {str(data)!r}, '--json'])\n"
        "print(json.dumps({'rc': rc, 'torch': 'torch' in sys.modules, "
        "'onnx': 'onnx' in sys.modules}), file=sys.stderr)\n"
    )


def test_the_command_never_imports_torch_or_onnx(tmp_path: Path) -> None:
    parent = _parent(tmp_path)
    data = _dataset(class_windows(LABELS, 3), tmp_path / "shots.tedata")
    out = tmp_path / "new.onnx"
    proc = subprocess.run([sys.executable, "-c", _torch_free_script(tmp_path, out, data, parent)],
                          capture_output=True, text=True, check=True)
    status = json.loads(proc.stderr.strip().splitlines()[-1])
    assert status == {"rc": 0, "torch": False, "onnx": False}
    assert Bundle.load(out).metadata.num_classes == 3


@pytest.mark.slow
def test_sigkill_at_random_points_leaves_parent_and_installed_model_intact(
    tmp_path: Path,
) -> None:
    from tactedge.runtime.bundle import default_model_path

    parent = tmp_path / "parent.onnx"
    parent.write_bytes(default_model_path().read_bytes())
    installed = tmp_path / "daemon.onnx"
    installed.write_bytes(parent.read_bytes())
    before = parent.read_bytes()
    from tactedge.data.synth import synthesize

    ds = synthesize(materials=6, per_class=3, seed=3)
    data = tmp_path / "shots.tedata"
    save_dataset(ds, data)
    cmd = [sys.executable, "-m", "tactedge", "recalibrate", "--model", str(parent),
           "--out", str(tmp_path / "new.onnx"), "--data", str(data), "--install", str(installed),
           "--force", "--json"]
    rng = np.random.default_rng(11)
    for delay in rng.uniform(0.2, 6.0, 6):
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(float(delay))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert parent.read_bytes() == before
        Bundle.load(parent)
        Bundle.load(installed)  # the old model or the new one, never half of one
        for p in (tmp_path / "new.onnx",):
            if p.exists():
                Bundle.load(p)
