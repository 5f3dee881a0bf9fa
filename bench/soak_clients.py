"""The clients of the daemon's soak (:mod:`tactedge.bench.soak_daemon`): one that reads
every prediction, ones that connect, subscribe and leave, one that stops reading, and a
flood of reload requests; each counts what it saw in a shared :class:`Tally`."""

from __future__ import annotations

import json
import random
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

FLOOD = 20  # reload requests in the flood

__all__ = ["FLOOD", "Conn", "Tally", "churn_client", "reload_flood", "stalling_client",
           "steady_client"]


class Conn:
    """A line-oriented client connection."""

    def __init__(self, path: Path, timeout: float = 10.0) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        self.sock.connect(str(path))
        self.buf = b""

    def send(self, line: str | bytes) -> None:
        data = line.encode() if isinstance(line, str) else line
        self.sock.sendall(data if data.endswith(b"\n") else data + b"\n")

    def line(self) -> dict[str, Any] | None:
        while b"\n" not in self.buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                return None
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        doc: dict[str, Any] = json.loads(line)
        return doc

    def until(self, pred: Any, timeout: float = 10.0) -> dict[str, Any] | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            ev = self.line()
            if ev is None:
                return None
            if pred(ev):
                return ev
        return None

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


@dataclass
class Tally:
    lock: threading.Lock = field(default_factory=threading.Lock)
    counts: dict[str, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    statuses: list[dict[str, Any]] = field(default_factory=list)
    models: list[dict[str, Any]] = field(default_factory=list)
    replies: list[dict[str, Any]] = field(default_factory=list)

    def add(self, key: str, n: int = 1) -> None:
        with self.lock:
            self.counts[key] = self.counts.get(key, 0) + n

    def error(self, msg: str) -> None:
        with self.lock:
            self.errors.append(msg)


def steady_client(path: Path, stop: threading.Event, tally: Tally) -> None:
    """Connected for the whole run; everything subscribed; checks every event parses."""
    c = Conn(path, timeout=15.0)
    try:
        hello = c.line()
        if not hello or hello.get("event") != "hello":
            tally.error(f"steady client: first line is not hello: {hello}")
            return
        c.send('{"request":"subscribe","events":["prediction","status","model"]}')
        while not stop.is_set():
            ev = c.line()
            if ev is None:
                tally.error("steady client: the daemon closed the connection")
                return
            kind = ev.get("event")
            tally.add(f"steady_{kind}")
            if kind == "status":
                with tally.lock:
                    tally.statuses.append(ev)
                    del tally.statuses[:-3]
            elif kind == "model":
                with tally.lock:
                    tally.models.append(ev)
            elif kind == "reply":
                with tally.lock:
                    tally.replies.append(ev)
            if "dropped" in ev:
                tally.add("steady_dropped_told", int(ev["dropped"]))
    except (OSError, ValueError) as exc:
        tally.error(f"steady client: {type(exc).__name__}: {exc}")
    finally:
        c.close()


def churn_client(path: Path, stop: threading.Event, tally: Tally, seed: int) -> None:
    """Join, do something rude or ordinary, leave; again and again."""
    rng = random.Random(seed)
    while not stop.is_set():
        mode = rng.choice(["read_some", "close_at_once", "vanish_unread", "bad_requests",
                           "status"])
        try:
            c = Conn(path)
            hello = c.line()
            if not hello or hello.get("event") != "hello":
                tally.error(f"churn client: no hello ({hello})")
            if mode == "read_some":
                c.send('{"request":"subscribe","events":["prediction"],"probabilities":true}')
                for _ in range(rng.randint(1, 20)):
                    if c.line() is None:
                        break
            elif mode == "vanish_unread":
                c.send('{"request":"subscribe","events":["prediction","status"],'
                       '"probabilities":true}')
                time.sleep(rng.uniform(0.1, 1.5))
                # unread data in our buffer: close with RST, mid-write for the daemon
                c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00"
                                  b"\x00\x00\x00\x00")
            elif mode == "bad_requests":
                for bad in (b"{not json", b'{"request":"format_disk"}', b"\xff\xfe",
                            b'{"request":"reload","model":"../../etc/passwd"}',
                            b'{"request":"subscribe","events":"all"}', b"x" * 10000):
                    c.send(bad)
                    rep = c.until(lambda e: e.get("event") == "reply", 5.0)
                    if rep is None or rep.get("ok") is not False:
                        tally.error(f"bad request {bad[:30]!r} got {rep}")
                    tally.add("bad_requests_refused")
            elif mode == "status":
                c.send('{"request":"status","id":7}')
                rep = c.until(lambda e: e.get("event") in ("reply", "status") and
                              e.get("id", 7) == 7, 5.0)
                if rep is None:
                    tally.error("status request: no answer")
            c.close()
            tally.add(f"churn_{mode}")
        except (OSError, ValueError) as exc:
            tally.add("churn_connection_errors")
            if not stop.is_set():
                tally.error(f"churn client ({mode}): {type(exc).__name__}: {exc}")
        stop.wait(rng.uniform(0.05, 0.6))


def stalling_client(path: Path, stop: threading.Event, tally: Tally) -> None:
    """Subscribe with probabilities, never read; expect to be cut off; come back."""
    while not stop.is_set():
        try:
            c = Conn(path)
            c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            c.send('{"request":"subscribe","events":["prediction","status"],'
                   '"probabilities":true}')
            t0 = time.monotonic()
            stop.wait(30.0)
            if stop.is_set():
                c.close()
                return
            # now drain: a disconnected stalled client sees the end of the stream
            c.sock.settimeout(2.0)
            ended = False
            try:
                while time.monotonic() - t0 < 45:
                    if not c.sock.recv(65536):
                        ended = True
                        break
            except (TimeoutError, ConnectionResetError):
                ended = isinstance(sys.exc_info()[1], ConnectionResetError)
            tally.add("stalled_cut_off" if ended else "stalled_not_cut_off")
            c.close()
        except OSError as exc:
            tally.error(f"stalling client: {type(exc).__name__}: {exc}")
            stop.wait(1.0)


# -- accounting ---------------------------------------------------------------------------


def reload_flood(sock: Path, bundles: dict[str, Path], tally: Tally) -> dict[str, Any]:
    """FLOOD reloads of a good bundle in one write; what it cost, from two status replies."""
    c = Conn(sock)
    try:
        c.line()  # hello
        c.send('{"request":"subscribe","events":[]}')
        c.until(lambda e: e.get("event") == "reply" and e.get("request") == "subscribe", 10.0)

        def status(rid: str) -> dict[str, Any]:
            c.send(json.dumps({"request": "status", "id": rid}))
            ev = c.until(lambda e: e.get("event") == "reply" and e.get("id") == rid, 10.0)
            return (ev or {}).get("status") or {}

        def counts(st: dict[str, Any]) -> tuple[int, int]:
            inj = st.get("source", {}).get("injected") or {}
            r = st.get("reloads") or {}
            # served reloads only: the churning clients' refused names count as failed
            return int(inj.get("overflow_frames", 0)), int(r.get("ok", 0))

        before = counts(status("flood-before"))
        t0 = time.monotonic()
        name = bundles["good"].name
        c.send(b"\n".join(json.dumps({"request": "reload", "model": name, "id": i}).encode()
                          for i in range(FLOOD)))
        got = [c.until(lambda e, i=i: e.get("event") == "reply" and e.get("id") == i, 30.0)
               for i in range(FLOOD)]
        seconds = time.monotonic() - t0
        after = counts(status("flood-after"))
        return {"answered": sum(bool(g and g.get("ok")) for g in got),
                "seconds": round(seconds, 3), "preparations": after[1] - before[1],
                "overflow_frames": after[0] - before[0]}
    except (OSError, ValueError) as exc:
        tally.error(f"reload flood: {type(exc).__name__}: {exc}")
        return {}
    finally:
        c.close()
