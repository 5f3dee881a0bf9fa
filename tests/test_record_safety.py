"""``tactedge record`` never loses a session: outputs checked first, SIGTERM, SIGKILL, recover."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tactedge.cli import main
from tactedge.data import load_dataset
from tactedge.sources import open_sensor
from tactedge.sources.replay import ReplaySource

SIM = "sim://?material=2&seed=4&speed=max"
LIVE = "sim://?material=2&seed=4&speed=4"  # paced: still recording when the signal comes


@pytest.mark.parametrize(
    ("out", "extra", "says"),
    [
        ("/proc/felt.tds", [], "cannot create a file in /proc"),
        ("{tmp}", [], "is a directory"),
        ("{tmp}", ["--force"], "is a directory"),
        ("{tmp}/no/such/felt.tds", [], "does not exist"),
        ("{tmp}/felt.tds", ["--capture", "/proc/felt.tecap"], "--capture /proc/felt.tecap"),
        ("{tmp}/felt.tds", ["--capture", "{tmp}"], "--capture"),
        ("{tmp}/felt.tds", ["--capture", "{tmp}/felt.tds"], "the same file"),
        ("/dev/null", ["--force"], "not a regular file"),
        ("{tmp}/old.tds", [], "exists; pass --force"),
    ],
)
def test_outputs_are_checked_before_the_source_is_opened(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], out: str, extra: list[str], says: str
) -> None:
    (tmp_path / "old.tds").write_bytes(b"a good old file")
    before = sorted(tmp_path.iterdir())
    # A source that cannot open: had the paths been checked after it, the error would be its.
    url = f"replay://{tmp_path}/not-there.tecap"
    args = [a.format(tmp=tmp_path) for a in ["--out", out, *extra]]
    rc = main(["record", url, "--seconds", "2", "--label", "felt", *args])
    err = capsys.readouterr().err
    assert rc == 1 and says in err and "not-there" not in err
    assert len(err.strip().splitlines()) == 1
    assert sorted(tmp_path.iterdir()) == before
    assert (tmp_path / "old.tds").read_bytes() == b"a good old file"


def test_what_cannot_make_a_window_is_refused_with_the_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "x.tds"
    assert main(["record", SIM, "--seconds", "2", "--label", "x", "--out", str(out),
                 "--stride", "0"]) == 2  # a number out of range is bad usage
    assert "argument --stride: must be >= 1, got 0" in capsys.readouterr().err
    assert main(["record", SIM, "--seconds", "0.5", "--label", "x", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "375 frames" in err and "--length 1000" in err and "1.33 s" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []
    # A source that ends before one window: nothing written, exit 1, the reason said.
    cap = tmp_path / "short.tecap"
    assert main(["record", SIM, "--seconds", "0.2", "--length", "100", "--label", "x",
                 "--out", str(tmp_path / "short.tds"), "--capture", str(cap), "--json"]) == 0
    frames = json.loads(capsys.readouterr().out)["frames"]
    assert 100 <= frames < 200
    rc = main(["record", f"replay://{cap}?speed=max", "--seconds", "10", "--length", "200",
               "--label", "x", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and f"no complete window: {frames} frames arrived" in err
    assert not out.exists()


def _start(args: list[str], cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "tactedge", "record", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _frames_in(capture: Path) -> int:
    try:
        with ReplaySource(capture, speed=None) as src:
            return sum(len(b) for b in src)
    except Exception:  # not there yet, or its header is still being written
        return 0


def _wait_for_frames(proc: subprocess.Popen[str], folder: Path, pattern: str,
                     frames: int) -> None:
    """Poll until a capture in progress in ``folder`` (a glob: whatever its name) holds
    ``frames`` frames. Nothing here asserts a time; the deadline only ends a hung test."""
    deadline = time.monotonic() + 120
    while max((_frames_in(p) for p in folder.glob(pattern)), default=0) < frames:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the recorder wrote nothing"
        time.sleep(0.05)


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_the_recording_and_keeps_it(tmp_path: Path, sig: int,
                                                   status: int) -> None:
    proc = _start([LIVE, "--seconds", "600", "--length", "100", "--label", "felt",
                   "--out", "felt.tds", "--capture", "felt.tecap", "--json"], tmp_path)
    _wait_for_frames(proc, tmp_path, "*felt.tecap*", 400)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == status, err
    assert "Traceback" not in err
    ds = load_dataset(tmp_path / "felt.tds")
    assert len(ds) >= 4 and ds.meta["interrupted"] is True
    # Everything is under its real name: no .partial, no hidden temporary file.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["felt.tds", "felt.tecap"]
    with open_sensor(f"replay://{tmp_path / 'felt.tecap'}?speed=max") as src:
        assert sum(len(b) for b in src) >= len(ds) * 100


def test_after_sigkill_the_recording_is_named_and_recovered(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    proc = _start([LIVE, "--seconds", "600", "--length", "100", "--label", "felt",
                   "--out", "felt.tds", "--capture", "felt.tecap"], tmp_path)
    journal = tmp_path / "felt.tecap.partial"
    _wait_for_frames(proc, tmp_path, journal.name, 400)
    proc.kill()
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert sorted(p.name for p in tmp_path.iterdir()) == ["felt.tecap.partial"]
    frames = _frames_in(journal)
    assert frames >= 400

    # A later recording to the same place says what is there and how to get it back.
    monkeypatch.chdir(tmp_path)
    rc = main(["record", SIM, "--seconds", "2", "--label", "felt", "--out", "felt.tds",
               "--capture", "felt.tecap"])
    err = capsys.readouterr().err
    assert rc == 1 and "felt.tecap.partial" in err
    assert "tactedge record --recover felt.tecap.partial" in err

    assert main(["record", "--recover", str(journal)]) == 0
    assert "recovered" in capsys.readouterr().out
    ds = load_dataset(tmp_path / "felt.tds")
    assert len(ds) == frames // 100 and ds.class_names == ("felt",)
    assert ds.meta["recovered_from"] == "felt.tecap.partial"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["felt.tds", "felt.tecap"]
    assert _frames_in(tmp_path / "felt.tecap") == frames


def test_recover_without_capture_leaves_only_the_dataset(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    proc = _start([LIVE, "--seconds", "600", "--length", "100", "--label", "cork",
                   "--out", "cork.tds"], tmp_path)
    journal = tmp_path / "cork.tds.partial"
    _wait_for_frames(proc, tmp_path, journal.name, 200)
    proc.kill()
    proc.communicate(timeout=60)
    out = tmp_path / "elsewhere.tds"
    assert main(["record", "--recover", str(journal), "--out", str(out), "--json"]) == 0
    assert '"windows"' in capsys.readouterr().out
    assert load_dataset(out).class_names == ("cork",)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["elsewhere.tds"]
