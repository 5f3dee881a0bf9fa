"""The daemon as a real process: protocol round trips, bad requests, slow and vanishing
clients, the socket file (mode, group, stale, live)."""

from __future__ import annotations

import grp
import os
import socket
import stat
import struct
from pathlib import Path

import pytest
from daemon_harness import TINY_SIM, Daemon, LineClient
from runtime_bundles import make_metadata, write_bundle

from tactedge.runtime.baseline import BaselineTracking


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    return write_bundle(tmp_path / "tiny.onnx")


def test_hello_predictions_status_and_subscribe(tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--status-period", "0.2")
    try:
        c = d.client()
        h = c.hello
        assert h["event"] == "hello" and h["protocol"] == 1 and h["pid"] == d.proc.pid
        assert h["model"]["class_names"] == ["material_0", "material_1", "material_2"]
        assert h["model"]["window"] == {"length": 20, "stride": 5}
        assert h["model"]["geometry"]["rows"] == 4 and len(h["model"]["digest"]) == 64
        p = c.until(lambda e: e["event"] == "prediction")
        assert p["model"] == h["model"]["digest"] and p["label"] in h["model"]["class_names"]
        assert "probabilities" not in p and p["fused"] == 1
        s = c.until(lambda e: e["event"] == "status")
        assert s["source"]["connected"] is True and s["source"]["counters"]["frames"] > 0
        assert s["clients"]["connected"] == 1 and s["model"] == h["model"]["digest"]
        for key in ("frame_rate_hz", "prediction_rate_hz", "uptime_s", "stream"):
            assert key in s
        assert set(s["latency_ms"]) == {"inference", "end_to_end", "windows"}
        r = c.reply('{"request": "subscribe", "events": ["prediction"], "probabilities": true,'
                    ' "id": "s1"}')
        assert r == {"event": "reply", "request": "subscribe", "ok": True, "id": "s1",
                     "subscription": {"events": ["prediction"], "probabilities": True}}
        p = c.read()  # from here on: only predictions, with probabilities
        assert p["event"] == "prediction" and len(p["probabilities"]) == 3
        assert abs(sum(p["probabilities"]) - 1.0) < 1e-3
        r = c.reply("status")  # the word form, as a shell client sends it
        assert r["ok"] and r["request"] == "status" and r["status"]["clients"]["connected"] == 1
    finally:
        assert d.stop() == 0


def test_bad_requests_get_an_error_and_harm_nobody(tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--status-period", "0.2")
    try:
        bystander = d.client()
        bystander.send('{"request": "subscribe", "events": ["status"]}')
        c = d.client()
        c.send('subscribe {"events": []}')  # this one hears replies only
        assert c.until(lambda e: e["event"] == "reply")["ok"]
        cases = {
            b"not json at all": "unknown request",
            b"{bad json": "malformed JSON",
            b"[1, 2]": "JSON object",
            b'{"request": "explode"}': "unknown request",
            b'{"request": "status", "verbose": 1}': "unknown argument",
            b'{"request": "subscribe", "events": ["everything"]}': "events",
            b'{"request": "reload", "model": 3}': "file name",
            b"\xff\xfe": "UTF-8",
            b"[" * 4000: "malformed JSON",
            b"x" * 5000: "longer than 4096",
        }
        for line, why in cases.items():
            r = c.reply(line)
            assert r["ok"] is False and why in r["error"], (line[:20], r)
        r = c.reply('{"request": "nope", "id": 42}')
        assert r["id"] == 42 and not r["ok"]
        # A line far beyond the cap, in pieces, without a newline for a while.
        c.sock.sendall(b"y" * 20000)
        r = c.until(lambda e: e["event"] == "reply")
        assert "longer than" in r["error"]
        c.send("")  # ends the over-long line; nothing more is said about it
        assert c.reply("status")["ok"]  # the same client is still served
        s = bystander.until(lambda e: e["event"] == "status" and e["clients"]["bad_requests"] >= 12)
        assert s["clients"]["connected"] == 2
    finally:
        assert d.stop() == 0


def test_a_client_that_reads_late_is_told_how_many_events_it_lost(
    tmp_path: Path, tiny: Path
) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--status-period", "0.2",
               "--client-queue", "8", "--stall-timeout", "600")
    try:
        watcher = d.client()
        watcher.send('subscribe {"events": ["status"]}')
        slow = d.client(rcvbuf=4096)
        slow.send('subscribe {"events": ["prediction"]}')
        # Not reading: the kernel buffer fills, then the 8-line queue overflows.
        watcher.until(lambda e: e["event"] == "status" and e["clients"]["dropped_events"] > 50)
        slow.send("status")  # its reply waits in the full queue, and is never dropped
        watcher.until(lambda e: e["event"] == "status" and e["clients"]["dropped_events"] > 500)
        seqs: list[int] = []
        told = 0
        replies = []
        unaccounted = 0  # drops told by lines since the last prediction
        for ev in slow.events():
            unaccounted += ev.get("dropped", 0)
            told += ev.get("dropped", 0)
            if ev["event"] == "reply":
                replies.append(ev)
            if ev["event"] != "prediction":
                continue
            if seqs:  # exactly the lost ones are told, by the line right after them
                assert ev["seq"] - seqs[-1] - 1 == unaccounted
            else:
                assert unaccounted == 0, "nothing can be lost before the first line"
            unaccounted = 0
            seqs.append(ev["seq"])
            if told and len(replies) == 2 and len(seqs) > 200:
                break
        assert told > 50
        assert [r["request"] for r in replies] == ["subscribe", "status"]
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_a_client_that_never_reads_is_disconnected_and_others_go_on(
    tmp_path: Path, tiny: Path
) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--status-period", "0.2",
               "--client-queue", "8", "--stall-timeout", "1")
    try:
        watcher = d.client()
        watcher.send('subscribe {"events": ["status"]}')
        stuck = d.client(rcvbuf=4096)
        s = watcher.until(lambda e: e["event"] == "status" and e["clients"]["stalled"] == 1)
        assert s["clients"]["connected"] == 1 and s["clients"]["dropped_events"] > 0
        with pytest.raises(EOFError):  # what the kernel still held, then the end
            while True:
                stuck.read_line()
        # The others were never slowed: the watcher lost nothing and predictions go on.
        later = watcher.until(lambda e: e["event"] == "status"
                              and e["stream"]["predictions"] > s["stream"]["predictions"])
        assert "dropped" not in later
    finally:
        assert d.stop() == 0


def test_a_client_vanishing_mid_write_is_dropped_cleanly(tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--status-period", "0.2")
    try:
        watcher = d.client()
        watcher.send('subscribe {"events": ["status"]}')
        for _ in range(3):
            c = d.client(rcvbuf=4096)
            c.send('subscribe {"probabilities": true}')
            c.read_line()
            # RST on close (SO_LINGER 0) with unread data: ECONNRESET / EPIPE for the daemon
            c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            c.close()
        s = watcher.until(lambda e: e["event"] == "status" and e["clients"]["vanished"] >= 3
                          and e["clients"]["connected"] == 1)
        assert s["source"]["connected"]
        assert watcher.reply("status")["ok"]
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_socket_mode_and_group(tmp_path: Path, tiny: Path) -> None:
    group = grp.getgrgid(os.getgid()).gr_name
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--group", group)
    try:
        st = os.stat(d.socket)
        assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o660
        assert st.st_gid == os.getgid()
    finally:
        assert d.stop() == 0
    assert not d.socket.exists()
    bad = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--group",
                 "no-such-group-xyz", wait_ready=False)
    assert bad.wait() == 1 and "no such group" in bad.log()


@pytest.mark.slow
def test_a_stale_socket_is_replaced_and_a_live_one_refused(tmp_path: Path, tiny: Path) -> None:
    path = tmp_path / "d.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(path))  # what a killed daemon leaves: a socket file nobody listens on
    dead.close()
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
    try:
        assert "stale socket" in d.log()
        second = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), wait_ready=False)
        assert second.wait() == 1
        assert "another tactedge daemon is serving" in second.log()
        assert d.client().hello["pid"] == d.proc.pid  # the first one still serves
    finally:
        assert d.stop() == 0
    path.write_text("not a socket")
    third = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), wait_ready=False)
    assert third.wait() == 1 and "not a socket" in third.log()
    assert path.read_text() == "not a socket"


@pytest.mark.slow
def test_a_killed_daemon_leaves_a_socket_the_next_one_takes(tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
    d.proc.kill()
    d.wait()
    assert d.socket.exists()
    again = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
    try:
        assert LineClient(again.socket).hello["pid"] == again.proc.pid
    finally:
        assert again.stop() == 0


def test_the_daemon_never_imports_torch_or_onnx(tmp_path: Path, tiny: Path) -> None:
    """Seen from outside, once it is READY and has classified: the extension modules a
    process has imported are mapped in it (torch's libtorch, onnx's onnx_cpp2py_export;
    onnxruntime's pybind module proves the check sees imports at all)."""
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
    try:
        d.client().until(lambda e: e["event"] == "prediction")
        maps = Path(f"/proc/{d.proc.pid}/maps").read_text()
    finally:
        assert d.stop() == 0
    libs = {Path(line.split()[-1]).name for line in maps.splitlines() if ".so" in line}
    assert any(n.startswith("onnxruntime_pybind11_state") for n in libs)
    bad = sorted(n for n in libs if n.startswith(("libtorch", "onnx_cpp2py_export", "_C.")))
    assert bad == []


def test_fuse_publishes_fused_decisions(tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--fuse", "3")
    try:
        c = d.client()
        assert c.hello["fuse"] == 3
        c.send('subscribe {"events": ["prediction"], "probabilities": true}')
        fused = [c.until(lambda e: e["event"] == "prediction" and "probabilities" in e)
                 for _ in range(30)]
        counts = [p["fused"] for p in fused]
        assert max(counts) == 3 and min(counts) >= 1
        for p in fused:  # the published decision is the fused distribution's argmax
            probs = p["probabilities"]
            assert p["index"] == probs.index(max(probs)) and p["confidence"] == max(probs)
    finally:
        assert d.stop() == 0
    bad = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--fuse", "0",
                 wait_ready=False)
    assert bad.wait() == 2 and "--fuse: must be >= 1, got 0" in bad.log()  # bad usage


@pytest.mark.slow
def test_default_socket_paths_and_a_missing_folder(tmp_path: Path, tiny: Path) -> None:
    runtime = tmp_path / "xdg"
    runtime.mkdir()
    env = {"XDG_RUNTIME_DIR": str(runtime), "RUNTIME_DIRECTORY": ""}
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), env=env,
               socket_path=runtime / "tactedge" / "tactedge.sock", explicit_socket=False)
    try:
        assert stat.S_IMODE(os.stat(runtime / "tactedge").st_mode) == 0o700
        assert d.client().hello["pid"] == d.proc.pid
    finally:
        assert d.stop() == 0
    systemd = tmp_path / "run-tactedge"
    systemd.mkdir()
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny),
               env={"RUNTIME_DIRECTORY": str(systemd)}, socket_path=systemd / "tactedge.sock",
               explicit_socket=False)
    assert d.client().hello["pid"] == d.proc.pid and d.stop() == 0
    missing = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), wait_ready=False,
                     socket_path=tmp_path / "no" / "such" / "d.sock")
    assert missing.wait() == 1 and "does not exist" in missing.log()
    assert not (tmp_path / "no").exists()


def test_status_shows_the_tracked_drift_of_each_taxel(tmp_path: Path, tiny: Path) -> None:
    # the simulated skin reads ~18 digits between touches; a reference of 10 digits makes
    # the tracker move up at its bounded rate while the gate (50 digits) says no contact
    gate = {"frame_threshold": -1.0, "min_fraction": 0.95, "statistic": "mean_normalized"}
    meta = make_metadata(contact=gate, baseline=BaselineTracking.from_levels([10.0] * 16)
                         .to_dict())
    tracked = write_bundle(tmp_path / "tracked.onnx", meta)
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tracked), "--status-period", "0.2")
    try:
        c = d.client()
        s = c.until(lambda e: e["event"] == "status" and e["baseline"]["updates"] >= 25)
        b = s["baseline"]
        assert len(b["drift"]) == 16 and b["state"] in ("tracking", "contact", "hold")
        assert b["resets"] == 0 and b["blocks"] >= b["updates"]
        assert b["calibrating"] is False  # a bundle without the start-up calibration
        assert max(b["drift"]) > 0.2  # 25 updates at 0.5 digits/s: up to 0.5 digits
        assert max(b["drift"]) <= 0.5 * b["updates"] / 25 + 1e-3  # never faster than the bound
        assert c.reply("status")["status"]["baseline"]["blocks"] >= b["blocks"]
    finally:
        d.stop()
    (tmp_path / "u").mkdir()
    untracked = Daemon(tmp_path / "u", "--source", TINY_SIM, "--model", str(tiny),
                       "--status-period", "0.2")
    try:
        assert untracked.client().reply("status")["status"]["baseline"] is None
    finally:
        untracked.stop()
