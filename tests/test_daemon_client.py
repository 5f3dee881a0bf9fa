"""The SDK side against a real daemon: DaemonClient and `tactedge watch`."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from daemon_harness import HANG_S, TINY_SIM, Daemon
from runtime_bundles import write_bundle

import tactedge
from tactedge.errors import DaemonError


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    return write_bundle(tmp_path / "tiny.onnx")


def test_client_hello_predictions_status_reload_subscribe(tmp_path: Path, tiny: Path) -> None:
    models = tmp_path / "models"
    models.mkdir()
    write_bundle(models / "b.onnx", seed=4)
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--models-dir",
               str(models), "--status-period", "0.2")
    try:
        with tactedge.DaemonClient(d.socket, reconnect=False, timeout=HANG_S) as client:
            assert client.hello["protocol"] == 1
            preds = []
            for p in client:
                preds.append(p)
                if len(preds) == 5:
                    break
            assert all(p["event"] == "prediction" for p in preds)
            status = client.status()
            assert status["clients"]["connected"] == 1 and status["source"]["connected"]
            with pytest.raises(DaemonError, match="plain file name"):
                client.reload("../tiny.onnx")
            model = client.reload("b.onnx")
            assert model["path"] == str(models / "b.onnx")
            assert client.subscribe(["status"], probabilities=True) == {
                "events": ["status"], "probabilities": True}
            ev = next(client.events())
            # Events that arrived while waiting for a reply are kept, in order.
            assert ev["event"] in ("prediction", "model", "status")
            assert any(e["event"] == "status" for e in client.events())
    finally:
        assert d.stop() == 0


def test_client_without_a_daemon_says_so(tmp_path: Path) -> None:
    with pytest.raises(DaemonError, match="cannot reach the daemon"):
        tactedge.DaemonClient(tmp_path / "none.sock", reconnect=False)
    with pytest.raises(DaemonError, match="did not come back"):
        tactedge.DaemonClient(tmp_path / "none.sock", reconnect_timeout=0.3, backoff=0.05)


@pytest.mark.slow
def test_client_reconnects_when_the_daemon_restarts(tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
    client = tactedge.DaemonClient(d.socket, events=["prediction"], backoff=0.05,
                                   backoff_max=0.2, timeout=HANG_S, reconnect_timeout=HANG_S)
    first_pid = client.hello["pid"]
    events = client.events()
    assert next(events)["event"] == "prediction"
    d.signal(signal.SIGTERM)
    assert d.wait() == 0
    box: dict[str, Daemon] = {}
    starter = threading.Thread(target=lambda: box.update(d=Daemon(
        tmp_path, "--source", TINY_SIM, "--model", str(tiny))))
    starter.start()
    try:
        hello = next(e for e in events if e["event"] == "hello")
        assert hello["pid"] != first_pid and client.connects == 2
        nxt = next(events)
        assert nxt["event"] == "prediction"  # the subscription came along
    finally:
        starter.join(HANG_S)
        client.close()
        assert box["d"].stop() == 0


@pytest.mark.slow
def test_watch_json_and_screen(tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--status-period", "0.1")
    try:
        cmd = [sys.executable, "-m", "tactedge", "watch", str(d.socket), "--no-reconnect"]
        out = subprocess.run([*cmd, "--json", "--count", "3", "--probabilities"],
                             capture_output=True, text=True, timeout=HANG_S, check=True)
        lines = [json.loads(x) for x in out.stdout.splitlines()]
        assert lines[0]["event"] == "hello"
        preds = [x for x in lines if x["event"] == "prediction"]
        assert len(preds) == 3 and all(len(p["probabilities"]) == 3 for p in preds)
        # into a pipe (or a file): plain lines, the header once, no terminal codes
        out = subprocess.run([*cmd, "--count", "40"], capture_output=True, text=True,
                             timeout=HANG_S, check=True)
        plain = out.stdout.splitlines()
        assert "\x1b" not in out.stdout and plain[0].startswith("tactedge daemon ")
        assert d.client().hello["model"]["digest"][:12] in plain[0]
        assert sum(ln.startswith("label: material_") for ln in plain) == 40
        # a status line comes only when a status period ends inside the 40 windows
        assert all(ln.startswith(("label: ", "status: skin: ")) for ln in plain[1:])
        # on a terminal: the screen, redrawn in place
        screen = _on_a_terminal([*cmd, "--count", "40"]).split("\x1b[H\x1b[J")[-1]
        assert "label: material_" in screen and "confidence" in screen
        assert d.client().hello["model"]["digest"][:12] in screen
    finally:
        assert d.stop() == 0


def _on_a_terminal(cmd: list[str]) -> str:
    """What ``cmd`` writes when its stdout is a terminal (a pseudo-terminal read to the end)."""
    import pty

    master, slave = pty.openpty()
    proc = subprocess.Popen(cmd, stdout=slave, stderr=subprocess.DEVNULL)
    os.close(slave)
    chunks = []
    try:
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the terminal's last writer has gone
                break
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        os.close(master)
        assert proc.wait(timeout=HANG_S) == 0
    return b"".join(chunks).decode("utf-8", "replace")


def test_watch_screen_shows_the_models_warnings() -> None:
    from tactedge.commands.watch import _screen

    model: dict[str, Any] = {"digest": "ab" * 32, "class_names": ["a", "b"], "warnings": []}
    hello: dict[str, Any] = {"daemon": "x", "pid": 1, "stride": 75, "fuse": 1, "model": model}
    assert "MODEL WARNING" not in _screen(hello, None, None)
    model["warnings"] = ["this CPU's int8 kernels saturate " + "x" * 200]
    lines = _screen(hello, None, None).splitlines()
    warning = [ln for ln in lines if ln.startswith("MODEL WARNING: this CPU's int8 kernels")]
    assert len(warning) == 1 and len(warning[0]) <= 130 and warning[0].endswith("…")


EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.mark.slow
def test_the_subscriber_example(tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
    try:
        out = subprocess.run([sys.executable, str(EXAMPLES / "daemon_subscriber.py"),
                              str(d.socket), "--count", "5", "--min-confidence", "0"],
                             capture_output=True, text=True, timeout=HANG_S, check=True)
        lines = out.stdout.splitlines()
        assert lines[0].startswith("daemon ") and "3 materials" in lines[0]
        assert sum(ln.startswith("#") for ln in lines) == 5
        assert lines[-1].startswith("5 predictions")
    finally:
        assert d.stop() == 0


@pytest.mark.skipif(shutil.which("socat") is None or shutil.which("jq") is None,
                    reason="the shell example needs socat and jq")
@pytest.mark.slow
def test_the_shell_example(tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
    try:
        proc = subprocess.Popen(["sh", str(EXAMPLES / "daemon_shell.sh"), str(d.socket)],
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout is not None
        status = json.loads(proc.stdout.readline())
        assert status["connected"] is True and len(status["model"]) == 64
        seq, label, confidence = proc.stdout.readline().split()
        assert int(seq) >= 1 and label.startswith("material_") and 0 <= float(confidence) <= 1
        proc.terminate()
        proc.wait(HANG_S)
    finally:
        assert d.stop() == 0


# -- issue: the client trusts only a socket folder that is its user's -----------------------


FAKE_UID = 4_242_424  # a uid nobody has: its /tmp fallback folder is this test's alone


class FakeDaemon:
    """What another local user could put at the fallback path: it says hello."""

    def __init__(self, path: Path) -> None:
        import socket as so

        self.sock = so.socket(so.AF_UNIX, so.SOCK_STREAM)
        self.sock.bind(str(path))
        self.sock.listen(4)
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            c.sendall(b'{"event":"hello","protocol":1,"pid":1,"model":{}}\n')

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def fallback(monkeypatch: pytest.MonkeyPatch) -> Any:
    import os

    if Path("/run/tactedge/tactedge.sock").exists():
        pytest.skip("a system daemon's socket exists: the client would use it first")
    for var in ("TACTEDGE_SOCKET", "XDG_RUNTIME_DIR", "RUNTIME_DIRECTORY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(os, "getuid", lambda: FAKE_UID)
    folder = Path(f"/tmp/tactedge-{FAKE_UID}")
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(mode=0o700)
    fake = FakeDaemon(folder / "tactedge.sock")
    try:
        yield folder
    finally:
        fake.close()
        shutil.rmtree(folder, ignore_errors=True)


def test_the_client_refuses_a_fallback_folder_someone_else_made(fallback: Path) -> None:
    import os

    assert os.stat(fallback).st_uid != FAKE_UID  # made by "another user"
    with pytest.raises(DaemonError, match=f"belongs to uid {os.stat(fallback).st_uid}"):
        tactedge.DaemonClient(reconnect=False)
    with pytest.raises(DaemonError, match="belongs to uid"):  # waiting would not help
        tactedge.DaemonClient(reconnect=True, reconnect_timeout=HANG_S)


def test_the_client_refuses_a_fallback_folder_open_to_others(fallback: Path) -> None:
    import os

    if os.geteuid() != 0:
        pytest.skip("giving the folder to the test's fake uid needs root")
    os.chown(fallback, FAKE_UID, -1)
    fallback.chmod(0o755)
    with pytest.raises(DaemonError, match="open to others"):
        tactedge.DaemonClient(reconnect=False)
    fallback.chmod(0o700)  # now it is "ours" and closed: the client connects
    with tactedge.DaemonClient(reconnect=False) as client:
        assert client.hello["pid"] == 1


# -- requests reconnect too; a refusal over the limit says why ------------------------------


@pytest.mark.slow
def test_a_request_after_a_daemon_restart_reconnects(tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
    client = tactedge.DaemonClient(d.socket, backoff=0.05, backoff_max=0.2, timeout=HANG_S,
                                   reconnect_timeout=HANG_S)
    try:
        assert client.status()["clients"]["connected"] == 1
        assert d.stop() == 0
        again = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
        try:
            body = client.status()  # no events() iterated: the request itself reconnects
            assert client.hello["pid"] == again.proc.pid and client.connects == 2
            assert body["clients"]["accepted"] == 1
        finally:
            assert again.stop() == 0
    finally:
        client.close()


def test_a_client_over_the_limit_is_told_the_daemons_reason(tmp_path: Path,
                                                            tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--max-clients", "1")
    try:
        first = d.client()
        with pytest.raises(DaemonError, match=r"refused the connection: too many clients \(1\)"):
            tactedge.DaemonClient(d.socket, reconnect=False)
        first.close()
    finally:
        assert d.stop() == 0


def test_watch_says_what_it_waits_for(tmp_path: Path) -> None:
    import select

    absent = tmp_path / "absent.sock"
    proc = subprocess.Popen([sys.executable, "-m", "tactedge", "watch", str(absent)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        ready, _, _ = select.select([proc.stderr], [], [], HANG_S)
        assert ready, "watch said nothing while it waited"
        line = proc.stderr.readline()
        assert f"waiting for the daemon at {absent}" in line, line
        assert proc.poll() is None  # and goes on waiting
    finally:
        proc.terminate()
        proc.wait(HANG_S)
