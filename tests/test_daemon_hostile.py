"""Clients and files that tried to stop, stall or starve the daemon, one test each.

Every test runs the daemon as a real process (or its real service in a thread, where
a fault must be injected) and checks that it answers, serves and goes on.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from daemon_harness import HANG_S, TINY_SIM, Daemon, LineClient, ServiceThread
from runtime_bundles import write_bundle

from tactedge.daemon import protocol, server
from tactedge.daemon.config import DaemonConfig
from tactedge.daemon.service import Service
from tactedge.errors import ConfigError, DaemonError

REAL_TIME = "sim://?material=1&seed=3"  # 150 windows a second with the tiny model


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    return write_bundle(tmp_path / "tiny.onnx")


@pytest.fixture
def models(tmp_path: Path) -> Path:
    m = tmp_path / "models"
    m.mkdir()
    write_bundle(m / "live.onnx")
    write_bundle(m / "other.onnx", seed=7)
    return m


def with_models(tmp: Path, models: Path) -> Daemon:
    """A real-time daemon serving live.onnx, reloads by name from ``models``."""
    return Daemon(tmp, "--source", REAL_TIME, "--model", str(models / "live.onnx"),
                  "--models-dir", str(models))


def replies(c: LineClient, n: int) -> list[dict[str, Any]]:
    return [c.until(lambda e: e["event"] == "reply") for _ in range(n)]


# -- 1. no request line stops the daemon -------------------------------------------------


@pytest.mark.parametrize("name", ["a" * 256, "\ud800", "é" * 200, "x\udfffy"])
def test_a_reload_name_no_file_can_have_is_refused_and_the_daemon_serves_on(
        tmp_path: Path, models: Path, name: str) -> None:
    d = with_models(tmp_path, models)
    try:
        watcher = d.client()
        asker = d.client()
        r = asker.reply(json.dumps({"request": "reload", "model": name, "id": 1}))
        assert (r["ok"], r["id"], r["request"]) == (False, 1, "reload") and r["error"]
        assert asker.reply('{"request": "status", "id": 2}')["ok"] is True
        seq = watcher.until(lambda e: e["event"] == "prediction")["seq"]
        assert watcher.until(lambda e: e["event"] == "prediction")["seq"] > seq
        assert d.proc.poll() is None
    finally:
        assert d.stop() == 0, d.log()


def test_an_unsearchable_models_folder_is_a_refusal_not_an_exit(tmp_path: Path) -> None:
    """A folder mode 000: root searches it anyway, so root runs the daemon without the
    capabilities that override file modes (setpriv), as the unit's account would be."""
    prefix: tuple[str, ...] = ()
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("running as root needs setpriv to drop CAP_DAC_OVERRIDE")
        prefix = ("setpriv", "--inh-caps=-all",
                  "--bounding-set=-dac_override,-dac_read_search")
    live = write_bundle(tmp_path / "live.onnx")
    models = tmp_path / "models"
    models.mkdir()
    write_bundle(models / "other.onnx")
    models.chmod(0o000)
    d = Daemon(tmp_path, "--source", REAL_TIME, "--model", str(live), "--models-dir",
               str(models), prefix=prefix)
    try:
        c = d.client()
        r = c.reply('{"request": "reload", "model": "other.onnx", "id": "x"}')
        assert r["ok"] is False and "Permission denied" in r["error"], r
        assert c.reply("status")["ok"] is True and d.proc.poll() is None
    finally:
        models.chmod(0o755)
        assert d.stop() == 0, d.log()


def test_a_request_handler_that_raises_is_that_requests_failure(tmp_path: Path,
                                                                 tiny: Path) -> None:
    svc = Service(DaemonConfig(source=REAL_TIME, model=str(tiny), socket=str(tmp_path / "s")))
    runner = ServiceThread(svc, tmp_path)
    try:
        broken = {"on": True}
        real = svc._status_body

        def status_body(now: float) -> dict[str, Any]:
            if broken["on"]:
                raise RuntimeError("a bug in a handler")
            return real(now)

        svc._status_body = status_body  # type: ignore[method-assign]
        c = LineClient(svc.server.path)
        c.send('{"request": "status", "id": 1}\n{"request": "subscribe", "id": 2}')
        first, second = replies(c, 2)
        assert (first["id"], first["ok"]) == (1, False) and "RuntimeError" in first["error"]
        assert (second["id"], second["ok"]) == (2, True)
        broken["on"] = False
        assert c.reply('{"request": "status", "id": 3}')["ok"] is True
        assert runner.thread.is_alive()
    finally:
        runner.stop()


# -- 4. a blocking file at the model path -------------------------------------------------


@pytest.mark.slow
def test_a_fifo_at_the_model_path_is_refused_and_reloads_go_on(tmp_path: Path) -> None:
    model = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(model))
    try:
        c = d.client()
        good = model.read_bytes()
        model.unlink()
        os.mkfifo(model)
        at = len(d.notify.messages)
        d.signal(signal.SIGHUP)
        i = d.notify.wait_for(lambda m: m.startswith("RELOADING=1"), start=at)
        d.notify.wait_for(lambda m: m.startswith("READY=1"), start=i)
        ev = c.until(lambda e: e["event"] == "model")
        assert ev["ok"] is False and "not a regular file" in ev["reason"]
        r = c.reply('{"request": "reload", "id": "again"}')  # still answered
        assert r["ok"] is False and "not a regular file" in r["error"]
        model.unlink()
        model.write_bytes(good)
        assert c.reply('{"request": "reload", "id": "fixed"}')["ok"] is True
    finally:
        assert d.stop() == 0, d.log()


def test_a_preparation_that_hangs_is_refused_when_its_time_is_up() -> None:
    from tactedge.daemon.reloader import Reloader

    gate = threading.Event()
    started: list[str] = []

    def prepare(path: Path) -> Any:
        if path.name == "hangs.onnx":
            assert gate.wait(HANG_S)
        return path.name

    r = Reloader(prepare, lambda job: started.append(job.path.name), min_interval=0.0,
                 timeout=0.05)
    r.request(None, "SIGHUP", Path("hangs.onnx"))
    done = None
    while done is None:  # the preparation never ends by itself: only the timeout can
        done = r.step(r._started_at + 1.0)
    assert done.prepared is None and "longer than 0.05 s" in (done.error or "")
    r.timeout = HANG_S  # the next one must not run out of time on a busy machine
    r.request(None, "SIGHUP", Path("fine.onnx"))
    while (done := r.step(r._next_start)) is None:
        pass
    assert done.prepared == "fine.onnx" and done.error is None
    gate.set()  # the abandoned thread ends; its result went nowhere
    assert started == ["hangs.onnx", "fine.onnx"] and not r.active


# -- 5. file descriptors ------------------------------------------------------------------


def _limit_fds(n: int) -> Any:
    def set_limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))
    return set_limit


def test_a_max_clients_the_descriptor_limit_cannot_carry_is_refused_at_start(
        tmp_path: Path, tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--max-clients", "300",
               wait_ready=False, preexec=_limit_fds(64))
    assert d.wait() == 1
    assert "--max-clients 300 needs" in d.log() and "the limit is 64" in d.log()
    assert "Traceback" not in d.log() and not d.socket.exists()


_EXHAUST = r"""
import errno, json, logging, os, socket, sys, threading, time
from pathlib import Path
from tactedge.daemon import server
from tactedge.daemon.server import SocketServer, bind_socket
warnings = []
class Count(logging.Handler):
    def emit(self, record):
        if record.levelno >= logging.WARNING:
            warnings.append(record.getMessage())
logging.getLogger("tactedge.daemon.server").addHandler(Count())
path = Path(sys.argv[1])
srv = SocketServer(bind_socket(path, None), path, lambda: b'{"event":"hello"}\n',
                   lambda cid, req: None, max_clients=64)
resumes = [0]
real = srv._resume_accepting
def counted():
    resumes[0] += 1
    real()
srv._resume_accepting = counted
srv.start()
hog = []
try:
    while True:
        hog.append(os.open("/dev/null", os.O_RDONLY))
except OSError as exc:
    assert exc.errno == errno.EMFILE
print("FULL", flush=True)
sys.stdin.readline()  # the test has connected its clients
deadline = time.monotonic() + 60
while resumes[0] < 4 and time.monotonic() < deadline:  # four retries while still out of fds
    time.sleep(0.01)
out = {"episodes": srv.counters.fd_exhausted, "warnings": len(warnings),
       "resumes": resumes[0], "accepted_while_full": srv.counters.accepted}
for fd in hog:
    os.close(fd)
while srv.counters.accepted < 5 and time.monotonic() < deadline:
    time.sleep(0.01)
out["accepted"] = srv.counters.accepted
print(json.dumps(out), flush=True)
sys.stdin.readline()
srv.stop(b'{"event":"bye"}\n')
"""


@pytest.mark.slow
def test_out_of_descriptors_the_server_waits_warns_once_and_accepts_again(
        tmp_path: Path) -> None:
    path = tmp_path / "s.sock"
    p = subprocess.Popen([sys.executable, "-c", _EXHAUST, str(path)], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=_limit_fds(128))
    assert p.stdin is not None and p.stdout is not None
    try:
        assert p.stdout.readline().strip() == "FULL", p.stderr.read() if p.stderr else ""
        clients = []
        for _ in range(5):  # they wait in the backlog while the daemon has no descriptor
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(HANG_S)
            s.connect(str(path))
            clients.append(s)
        p.stdin.write("go\n")
        p.stdin.flush()
        out = json.loads(p.stdout.readline())
        assert out["episodes"] == 1 and out["warnings"] == 1, out
        assert out["accepted_while_full"] == 0 and out["accepted"] == 5, out
        for s in clients:  # each got its hello once descriptors were free
            assert s.recv(100).startswith(b'{"event":"hello"}')
        p.stdin.write("stop\n")
        p.stdin.flush()
        assert p.wait(HANG_S) == 0, p.stderr.read() if p.stderr else ""
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


# -- 6. a failed start never removes a live daemon's socket -------------------------------


def test_a_start_that_loses_the_race_leaves_the_live_socket_alone(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "d.sock"
    live = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    live.bind(str(path))
    live.listen(4)
    ino = os.stat(path).st_ino
    # the other daemon bound after this one's stale check: the check saw nothing
    monkeypatch.setattr(server, "_clear_stale", lambda p: None)
    with pytest.raises((DaemonError, OSError)):
        server.bind_socket(path, None)
    assert os.stat(path).st_ino == ino  # still the live one's
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.connect(str(path))
    probe.close()
    assert [p.name for p in tmp_path.iterdir()] == ["d.sock"]  # nothing of ours left
    live.close()


def test_the_socket_path_appears_only_once_it_listens(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A client that connects as soon as it sees the file is never refused."""
    path = tmp_path / "d.sock"
    seen: list[bool] = []
    real_chmod, real_listen = os.chmod, socket.socket.listen

    def chmod(p: Any, mode: int, **kw: Any) -> None:
        seen.append(path.exists())
        real_chmod(p, mode, **kw)

    def listen(self: socket.socket, n: int = 16) -> None:
        seen.append(path.exists())
        real_listen(self, n)

    monkeypatch.setattr(os, "chmod", chmod)
    monkeypatch.setattr(socket.socket, "listen", listen)
    sock = server.bind_socket(path, None, backlog=40)
    try:
        assert seen == [False, False]  # mode set and listening before the path exists
        assert oct(os.stat(path).st_mode & 0o777) == "0o660"
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(path))
        c.close()
    finally:
        sock.close()


# -- 2. --group without chown, and the real errno -----------------------------------------


def test_group_already_the_processs_needs_no_chown(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import grp

    def refused(*a: Any, **kw: Any) -> None:  # SystemCallFilter=~@privileged, EPERM
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    monkeypatch.setattr(os, "chown", refused)
    own = grp.getgrgid(os.getegid()).gr_name
    sock = server.bind_socket(tmp_path / "a.sock", own)
    sock.close()
    assert os.stat(tmp_path / "a.sock").st_gid == os.getegid()
    other = next((g for g in grp.getgrall() if g.gr_gid != os.getegid()), None)
    if other is None:
        pytest.skip("no second group on this machine")
    with pytest.raises(ConfigError, match=r"EPERM \(Operation not permitted\)"):
        server.bind_socket(tmp_path / "b.sock", other.gr_name)
    assert not (tmp_path / "b.sock").exists() and sorted(
        p.name for p in tmp_path.iterdir()) == ["a.sock"]


# -- 7. the listen backlog ----------------------------------------------------------------


def test_the_listen_backlog_carries_max_clients_connects_at_once(tmp_path: Path,
                                                                 tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--max-clients", "200")
    socks: list[socket.socket] = []
    refused = 0
    try:
        d.signal(signal.SIGSTOP)  # it accepts nothing meanwhile: only the backlog holds them
        for _ in range(150):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.setblocking(False)
            try:
                s.connect(str(d.socket))
            except BlockingIOError:
                refused += 1
            socks.append(s)
        d.signal(signal.SIGCONT)
        assert refused == 0
        for s in socks[:: 30]:
            s.settimeout(HANG_S)
            assert s.recv(20).startswith(b'{"event":"hello"')
    finally:
        d.signal(signal.SIGCONT)
        for s in socks:
            s.close()
        assert d.stop() == 0, d.log()


# -- 8. one reply per request line, in order ----------------------------------------------


def test_requests_behind_a_reload_are_answered_after_it_in_order(
        tmp_path: Path, models: Path) -> None:
    d = with_models(tmp_path, models)
    try:
        c = d.client()
        assert c.reply('subscribe {"events": []}')["ok"]
        lines = ['{"request": "reload", "model": "other.onnx", "id": "r"}']
        lines += [f'{{"request": "status", "id": {i}}}' for i in range(100)]
        c.send("\n".join(lines))
        got = [c.read() for _ in range(101)]
        assert [e.get("id") for e in got] == ["r", *range(100)]
        assert all(e["event"] == "reply" and e["ok"] for e in got), [
            e.get("error") for e in got if not e.get("ok")]
    finally:
        assert d.stop() == 0, d.log()


@pytest.mark.slow
def test_two_thousand_pipelined_requests_from_a_reading_client(tmp_path: Path,
                                                                 tiny: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
    try:
        c = d.client()
        assert c.reply('subscribe {"events": []}')["ok"]
        data = "".join(f'{{"request": "status", "id": {i}}}\n' for i in range(2000)).encode()
        writer = threading.Thread(target=c.sock.sendall, args=(data,))
        writer.start()
        ids = [c.until(lambda e: e["event"] == "reply")["id"] for _ in range(2000)]
        writer.join(HANG_S)
        assert ids == list(range(2000))
        st = c.reply("status")["status"]["clients"]
        assert st["stalled"] == 0 and st["connected"] == 1
    finally:
        assert d.stop() == 0, d.log()


@pytest.mark.parametrize(("line", "kind"), [
    (b"status {", "status"), (b"reload 5", "reload"), (b"subscribe [1]", "subscribe"),
    (b'{"request": "status", "id": [1]}', "status"), (b'status {"request": "x"}', "status"),
    (b'{"request": "reload", "model": 3}', "reload"),
    (b'{"request": "status"', None), (b"bogus", None), (b'{"request": 7}', None),
])
def test_a_refusal_names_the_request_kind_whenever_it_could_be_read(
        line: bytes, kind: str | None) -> None:
    with pytest.raises(protocol.RequestError) as info:
        protocol.parse_request(line)
    assert info.value.request == kind


def test_a_readable_id_is_echoed_in_every_refusal() -> None:
    for line in (b'status {"request": "x", "id": 4}', b'{"request": "nope", "id": 4}',
                 b'{"request": "status", "x": 1, "id": 4}'):
        with pytest.raises(protocol.RequestError) as info:
            protocol.parse_request(line)
        assert info.value.id == 4, line


# -- 9. refused reloads cost their sender only its replies --------------------------------


def test_a_flood_of_refused_names_announces_nothing_and_logs_a_bounded_few(
        tmp_path: Path, models: Path) -> None:
    d = with_models(tmp_path, models)
    try:
        watcher = d.client()
        assert watcher.reply('subscribe {"events": ["model"]}')["ok"]
        flood = d.client()
        assert flood.reply('subscribe {"events": []}')["ok"]
        at = len(d.notify.messages)
        names = ["../etc/passwd", ".hidden", "missing.onnx", "a/b", "x" * 300]
        flood.send("\n".join(json.dumps({"request": "reload", "model": names[i % 5], "id": i})
                             for i in range(200)))
        got = replies(flood, 200)
        assert [r["id"] for r in got] == list(range(200)) and not any(r["ok"] for r in got)
        d.signal(signal.SIGHUP)  # one real reload: the watcher's first model event
        ev = watcher.until(lambda e: e["event"] == "model")
        assert ev["origin"] == "SIGHUP"
        kinds = [m.split("=")[0] for m in d.notify.messages[at:]]
        assert kinds.count("RELOADING") == 1  # the SIGHUP's alone
        warned = [line for line in d.log().splitlines() if "refused" in line]
        assert 1 <= len(warned) <= 6, warned
    finally:
        assert d.stop() == 0, d.log()


# -- found by the fuzzer: clients that close after their last reply ------------------------


def test_clients_that_close_after_their_replies_free_their_slots(tmp_path: Path,
                                                                 tiny: Path) -> None:
    """Subscribed to nothing, such a client is never written to again: only the kernel's
    word (both directions shut) frees its slot. Three times the limit of them, in turns."""
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--max-clients", "5")
    try:
        monitor = d.client()
        assert monitor.reply('subscribe {"events": []}')["ok"]
        for _ in range(3):
            for _ in range(4):
                c = d.client()
                assert c.hello["event"] == "hello", c.hello  # not "too many clients"
                assert c.reply('subscribe {"events": []}\nstatus')["ok"]
                c.close()
            until_connected(monitor, 1)
    finally:
        assert d.stop() == 0, d.log()


def until_connected(monitor: LineClient, n: int) -> None:
    def connected() -> int:
        return int(monitor.reply("status")["status"]["clients"]["connected"])
    from daemon_harness import until

    until(lambda: connected() == n)


@pytest.mark.slow
def test_a_client_that_sends_and_never_reads_is_held_back_then_disconnected(
        tmp_path: Path, tiny: Path) -> None:
    """Flow control: it is read no further than MAX_IN_FLIGHT unanswered requests, its
    replies wait for it, and it is disconnected as a stalled reader; others go on."""
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--stall-timeout", "0.5")
    try:
        other = d.client()
        assert other.reply('subscribe {"events": []}')["ok"]  # replies only: never stalls
        rude = d.client(rcvbuf=4096)
        assert rude.reply('subscribe {"events": []}')["ok"]
        rude.sock.setblocking(False)
        line = b'{"request": "status"}\n'
        sent = 0
        try:
            while sent < 100_000:  # until its socket is full: the daemon reads no more
                rude.sock.send(line)
                sent += 1
        except BlockingIOError:
            pass
        assert sent < 100_000
        from daemon_harness import until

        until(lambda: other.reply("status")["status"]["clients"]["stalled"] == 1)
        rude.sock.setblocking(True)
        rude.sock.settimeout(HANG_S)
        got = 0
        with pytest.raises((EOFError, ConnectionResetError)):
            while True:
                rude.read_line()  # what was queued for it, then the end
                got += 1
        # what was queued for it: replies to some of what it sent (hello among them)
        assert 0 < got <= sent
        assert other.reply("status")["status"]["clients"]["connected"] == 1
    finally:
        assert d.stop() == 0, d.log()
