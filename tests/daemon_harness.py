"""Run ``tactedge daemon`` as a real process, with a fake systemd notify socket.

Waiting is done on events, never on sleeps: the daemon's ``READY=1`` on the
notify socket says it listens; lines on the socket say what it does. Every wait
has a generous deadline that only guards against a hang.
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
from typing import Any

HANG_S = 60.0  # a hang guard, not a timing assertion

TINY_SIM = "sim://?material=1&seed=3&speed=max"


class NotifyListener:
    """A datagram socket standing in for systemd's ``$NOTIFY_SOCKET``, read in the
    background (as systemd does: the daemon never finds it full)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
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


class Daemon:
    """One ``tactedge daemon`` process."""

    def __init__(self, tmp: Path, *args: str, env: dict[str, str] | None = None,
                 wait_ready: bool = True, socket_path: Path | None = None,
                 watchdog_usec: int | None = 100_000, explicit_socket: bool = True) -> None:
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
        argv = [sys.executable, "-m", "tactedge", "daemon", *where, *args]
        self.proc = subprocess.Popen(argv, env=e, stdout=subprocess.DEVNULL, stderr=self._stderr)
        self.t_start = time.monotonic()
        if wait_ready:
            self.wait_ready()

    def wait_ready(self) -> None:
        end = time.monotonic() + HANG_S
        while True:
            try:
                self.notify.wait_for(lambda m: m.startswith("READY=1"), 0.5)
                return
            except AssertionError:
                pass
            if self.proc.poll() is not None:
                raise AssertionError(f"daemon exited {self.proc.returncode}: {self.log()}")
            if time.monotonic() > end:
                raise AssertionError(f"daemon not ready: {self.log()}")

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
