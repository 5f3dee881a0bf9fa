"""Run ``tactedge daemon`` as a real process, with a fake systemd notify socket.

Waiting is done on events, never on sleeps: the daemon's ``READY=1`` on the
notify socket says it listens (:func:`wait_ready`, the one readiness signal every
daemon fixture waits on, for a process and for a :class:`ServiceThread` alike);
lines on the socket say what it does. Every wait has a generous deadline that only
guards against a hang.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tactedge.daemon.service import Service

HANG_S = 60.0  # a hang guard, not a timing assertion

TINY_SIM = "sim://?material=1&seed=3&speed=max"


class NotifyListener:
    """A datagram socket standing in for systemd's ``$NOTIFY_SOCKET``, read in the
    background (as systemd does: the daemon never finds it full)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        os.chmod(path, 0o666)  # a daemon run as another uid (setpriv) can send to it too
        self.sock.settimeout(0.2)
        self.messages: list[str] = []
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._closed:
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._cond:
                self.messages.append(data.decode())
                self._cond.notify_all()

    def wait_for(self, pred: Callable[[str], bool], deadline: float = HANG_S,
                 start: int = 0) -> int:
        """Index of the first message from ``start`` on that satisfies ``pred``."""
        end = time.monotonic() + deadline
        with self._cond:
            while True:
                for i in range(start, len(self.messages)):
                    if pred(self.messages[i]):
                        return i
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no such notify message; got {self.messages[-20:]}")
                self._cond.wait(min(left, 1.0))

    def close(self) -> None:
        self._closed = True
        self._thread.join(5)
        self.sock.close()


def until(pred: Callable[[], bool]) -> None:
    """Wait for ``pred()`` (state another thread changes; checked every 5 ms)."""
    end = time.monotonic() + HANG_S
    while not pred():
        assert time.monotonic() < end, "never happened"
        time.sleep(0.005)


def wait_ready(notify: NotifyListener, alive: Callable[[], bool],
               log: Callable[[], str] = lambda: "", start: int = 0) -> int:
    """Wait for ``READY=1`` from a daemon that is ``alive()``: the daemon sends it once
    its socket listens (the socket file appears only then), so a client may connect
    at once. Returns the message's index; fails at once if the daemon died first."""
    end = time.monotonic() + HANG_S
    while True:
        try:
            return notify.wait_for(lambda m: m.startswith("READY=1"), 0.5, start=start)
        except AssertionError:
            pass
        if not alive():
            raise AssertionError(f"daemon ended before READY=1: {log()}")
        if time.monotonic() > end:
            raise AssertionError(f"daemon not ready: {log()}")


class ServiceThread:
    """A :class:`~tactedge.daemon.service.Service` run in a thread of this process (its
    real loop, socket and skin), started and waited for like a daemon process."""

    def __init__(self, svc: Service, tmp: Path) -> None:
        from tactedge.daemon.notify import Notifier

        self.svc = svc
        self.notify = NotifyListener(tmp / f"notify-{time.monotonic_ns()}.sock")
        svc.notifier = Notifier(str(self.notify.path))
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="service-under-test")
        self.thread.start()
        wait_ready(self.notify, self.thread.is_alive, lambda: repr(self.error))

    def _run(self) -> None:
        try:
            self.svc._run()
        except BaseException as exc:  # noqa: BLE001 - reported by wait_ready / stop
            self.error = exc

    def stop(self) -> None:
        self.svc.request_stop()
        self.thread.join(HANG_S)
        self.notify.close()
        assert not self.thread.is_alive(), "the service did not stop"
        assert self.error is None, self.error


def connect_when_serving(path: Path, alive: Callable[[], bool], log: Callable[[], str]
                         = lambda: "") -> LineClient:
    """For a daemon without a notify socket: its ``hello`` line is the readiness signal.
    The socket file appears only once it listens, so this polls for the file alone."""
    end = time.monotonic() + HANG_S
    while not path.exists():
        assert alive(), f"daemon ended before it served: {log()}"
        assert time.monotonic() < end, f"daemon never served: {log()}"
        time.sleep(0.02)
    return LineClient(path)


class Daemon:
    """One ``tactedge daemon`` process."""

    def __init__(self, tmp: Path, *args: str, env: dict[str, str] | None = None,
                 wait_ready: bool = True, socket_path: Path | None = None,
                 watchdog_usec: int | None = 100_000, explicit_socket: bool = True,
                 prefix: tuple[str, ...] = (), preexec: Callable[[], None] | None = None
                 ) -> None:
        self.socket = socket_path or tmp / "d.sock"
        self.notify = NotifyListener(tmp / f"notify-{time.monotonic_ns()}.sock")
        e = dict(os.environ)
        e.update({"NOTIFY_SOCKET": str(self.notify.path), "PYTHONUNBUFFERED": "1"})
        e.pop("WATCHDOG_PID", None)
        if watchdog_usec is not None:
            e["WATCHDOG_USEC"] = str(watchdog_usec)
        e.update(env or {})
        self.stderr_path = tmp / f"daemon-{time.monotonic_ns()}.log"
        self._stderr = open(self.stderr_path, "wb")  # noqa: SIM115 - closed in wait()
        where = ["--socket", str(self.socket)] if explicit_socket else []
        # prefix: a wrapper the daemon is exec'd through (a syscall filter, another uid)
        argv = [*prefix, sys.executable, "-m", "tactedge", "daemon", *where, *args]
        self.proc = subprocess.Popen(argv, env=e, stdout=subprocess.DEVNULL, stderr=self._stderr,
                                     preexec_fn=preexec)
        self.t_start = time.monotonic()
        if wait_ready:
            self.wait_ready()

    def wait_ready(self) -> None:
        wait_ready(self.notify, lambda: self.proc.poll() is None,
                   lambda: f"exit {self.proc.returncode}: {self.log()}")

    def log(self) -> str:
        return self.stderr_path.read_text(errors="replace")[-3000:]

    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def wait(self, timeout: float = HANG_S) -> int:
        try:
            rc = self.proc.wait(timeout)
        finally:
            self._stderr.close()
            if self.proc.returncode is not None:
                self.notify.close()
        return rc

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.signal(signal.SIGTERM)
        return self.wait()

    def client(self, **kw: Any) -> LineClient:
        return LineClient(self.socket, **kw)


class LineClient:
    """A raw protocol client: send lines, read JSON lines (with a hang guard)."""

    def __init__(self, path: Path, rcvbuf: int | None = None, hello: bool = True) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(str(path))
        self.sock.settimeout(HANG_S)
        self.buf = b""
        self.hello = self.read() if hello else {}

    def send(self, line: bytes | str) -> None:
        data = line.encode() if isinstance(line, str) else line
        self.sock.sendall(data if data.endswith(b"\n") else data + b"\n")

    def read_line(self) -> bytes:
        while b"\n" not in self.buf:
            data = self.sock.recv(65536)
            if not data:
                raise EOFError("daemon closed the connection")
            self.buf += data
        line, _, self.buf = self.buf.partition(b"\n")
        return line

    def read(self) -> dict[str, Any]:
        doc: dict[str, Any] = json.loads(self.read_line())
        return doc

    def events(self) -> Iterator[dict[str, Any]]:
        while True:
            yield self.read()

    def until(self, pred: Callable[[dict[str, Any]], bool], deadline: float = HANG_S
              ) -> dict[str, Any]:
        end = time.monotonic() + deadline
        for ev in self.events():
            if pred(ev):
                return ev
            if time.monotonic() > end:
                raise AssertionError("no such event before the hang guard")
        raise AssertionError("unreachable")

    def reply(self, line: bytes | str) -> dict[str, Any]:
        self.send(line)
        return self.until(lambda e: e.get("event") == "reply")

    def close(self) -> None:
        self.sock.close()
