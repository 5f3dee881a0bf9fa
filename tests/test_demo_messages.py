"""``tactedge demo`` says what happened: no window, no contact, and Ctrl-C with the real counts."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from runtime_bundles import make_metadata, write_bundle

from tactedge.cli import main


def test_no_window_formed_is_said_with_the_numbers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = write_bundle(tmp_path / "tiny.onnx", make_metadata(length=50, stride=25))
    # 0.05 s at 750 Hz is 38 frames per material; a window needs 50.
    assert main(["demo", "--model", str(model), "--speed", "max", "--seconds", "0.05"]) == 0
    out = capsys.readouterr().out
    assert "38 frames each: 0 windows of 50 frames (stride 25) per material" in out
    assert "no window formed: the skin sent 114 frames, 38 per material at most" in out
    assert "a window needs 50 frames" in out
    assert "the model's classes are not the simulated materials" not in out


def test_no_window_in_contact_is_said_and_the_gate_is_explained(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gate = {"frame_threshold": 100.0, "min_fraction": 0.95, "statistic": "mean_normalized"}
    model = write_bundle(tmp_path / "gated.onnx", make_metadata(length=50, stride=25, contact=gate))
    assert main(["demo", "--model", str(model), "--speed", "max", "--seconds", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "no window was in contact: the contact gate set all 15 aside" in out
    assert "windows in which the skin touches nothing" in out and "not classified" in out
    assert "the model's classes are not the simulated materials" not in out
    # a model that does classify, but not these materials: that is the reason then
    plain = write_bundle(tmp_path / "plain.onnx", make_metadata(length=50, stride=25))
    assert main(["demo", "--model", str(plain), "--speed", "max", "--seconds", "0.2",
                 "--json"]) == 0
    s = json.loads(capsys.readouterr().out)["summary"]
    assert (s["windows_per_material"], s["frames_per_material"], s["predictions"]) == (5, 150, 15)
    assert s["interrupted"] is False and s["accuracy"] is None


def test_a_skin_faster_than_the_reader_is_said_to_overflow(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # At a million times real time the simulated skin's buffer (256 reports, fewer frames
    # than a 1000-frame window) overflows before every read: each window spans lost frames.
    model = write_bundle(tmp_path / "tiny.onnx", make_metadata(length=1000, stride=250))
    assert main(["demo", "--model", str(model), "--speed", "1000000", "--seconds", "2",
                 "--material", "0"]) == 0
    out = capsys.readouterr().out
    assert "every window that formed spanned frames the skin lost" in out
    assert "its buffer overflowed" in out and "--speed max" in out
    assert "no window was in contact" not in out


def test_ctrl_c_exits_130_with_the_counts_so_far(tmp_path: Path) -> None:
    model = write_bundle(tmp_path / "tiny.onnx", make_metadata(length=50, stride=25))
    proc = subprocess.Popen(
        [sys.executable, "-m", "tactedge", "demo", "--model", str(model), "--speed", "1",
         "--seconds", "600"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    seen: list[str] = []
    deadline = time.monotonic() + 120  # ends a hung test only; nothing asserts a time
    while len(seen) < 3:
        line = proc.stdout.readline()
        assert line and time.monotonic() < deadline, proc.communicate()
        if " pred " in line:
            seen.append(line)
    proc.send_signal(signal.SIGINT)
    rest, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    lines = [ln for ln in rest.splitlines() if " pred " in ln]
    printed = len(seen) + len(lines)
    m = re.search(r"summary: (\d+) predictions", rest)
    assert m is not None and int(m.group(1)) == printed >= 3
    frames = re.search(r"frames (\d+), lost 0, windows (\d+)", rest)
    assert frames is not None
    assert int(frames.group(1)) >= 50 + 25 * (printed - 1) and int(frames.group(2)) >= printed
    assert "interrupted" in rest
