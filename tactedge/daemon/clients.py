"""The socket server's clients: each connection's queue, the table of them, how many fit.

A :class:`Client` is one connection: its outgoing lines (replies, hello and bye are
kept; events are dropped oldest first once ``queue_max`` of them wait), the line
being written, and its buffer of request bytes cut into lines. The
:class:`ClientTable` holds them under one lock and does what the serving thread does
to them: publish an event, queue a reply, change a subscription, wake the I/O thread
(:class:`~tactedge.daemon.server.SocketServer`, which is a table with that thread).
"""

from __future__ import annotations

import os
import resource
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

from tactedge.daemon import protocol
from tactedge.errors import ConfigError

__all__ = ["FD_HEADROOM", "TOO_LONG", "Client", "ClientTable", "ServerCounters",
           "check_descriptors"]

# Client.next_request: an over-long request (no request line can be a lone newline)
TOO_LONG: Final = b"\n"
# Descriptors the daemon holds besides its clients' and those open at start: the listening
# socket, the wake pipe, a refused client's brief accept, a reload's bundle file, the notify
# socket, onnxruntime's second session during a reload.
FD_HEADROOM = 16


def check_descriptors(max_clients: int) -> None:
    """Refuse a ``--max-clients`` the descriptor limit cannot carry (after raising the
    soft limit as far as the hard one allows, as a service manager expects)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    try:
        in_use = len(os.listdir("/proc/self/fd"))
    except OSError:
        in_use = 3
    need = in_use + max_clients + FD_HEADROOM
    if soft != resource.RLIM_INFINITY and soft < need:
        target = need if hard == resource.RLIM_INFINITY else min(hard, need)
        if target > soft:
            try:
                resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
                soft = target
            except (OSError, ValueError):
                pass
        if soft < need:
            raise ConfigError(
                f"--max-clients {max_clients} needs {need} file descriptors ({in_use} in use, "
                f"{FD_HEADROOM} spare), but the limit is {soft} (hard {hard}): lower "
                "--max-clients or raise the limit (ulimit -n; systemd: LimitNOFILE=)")


class Client:
    """One connection: its outgoing queue, its request buffer and its subscription."""

    def __init__(self, sock: socket.socket, cid: int, now: float) -> None:
        self.sock = sock
        self.id = cid
        # [line, kept, dropped before it]: replies, hello and bye are kept; only events drop
        self.out: deque[list[Any]] = deque()
        self.kept = 0  # kept lines in ``out``
        self.in_flight = 0  # requests handed to the serving loop whose replies are not sent
        self.current: memoryview | None = None  # the line being written (never cut)
        self.inbuf = bytearray()
        self.discarding = False  # inside an over-long request line
        self.dropped = 0  # events lost after the last queued line (told by the next one)
        self.dropped_total = 0
        self.progress_at = now  # last successful write, or when output became pending
        self.events: set[str] = set(protocol.DEFAULT_EVENTS)
        self.probabilities = False
        self.want_write = False
        self.eof = False
        self.closed = False

    @property
    def pending(self) -> bool:
        return self.current is not None or bool(self.out)

    def push(self, line: bytes, now: float, queue_max: int, keep: bool = True,
             reply: bool = False) -> bool:
        """Queue ``line``; over ``queue_max`` events, the oldest event goes (replies, hello
        and bye stay: at most MAX_IN_FLIGHT + 2 of them, by the flow control on requests).
        True when an event was dropped."""
        if not line:
            return False
        if not self.pending:
            self.progress_at = now
        self.out.append([line, keep, self.dropped, reply])
        self.dropped = 0
        if keep:
            self.kept += 1
            return False
        if len(self.out) - self.kept > queue_max:
            for i, entry in enumerate(self.out):
                if not entry[1]:
                    del self.out[i]
                    # the line after it tells of it (and of what was dropped before it)
                    self.out[i][2] += 1 + entry[2]  # i < len: the line just queued is after it
                    break
            self.dropped_total += 1
            return True
        return False

    def send_now(self, line: bytes) -> bool:
        """Send ``line`` right away if nothing is queued before it (under the table's lock).

        False: queue it. A partial send leaves the rest as the line being written, for
        the I/O thread (which the caller wakes). Errors are left to the I/O thread too,
        which closes and counts a vanished client on its next write."""
        if self.pending or not line:
            return False
        if self.dropped:
            line = protocol.with_dropped(line, self.dropped)
        try:
            n = self.sock.send(line)
        except OSError:  # EAGAIN: its buffer is full; EPIPE & co: gone (the I/O thread sees)
            return False
        self.dropped = 0
        self.progress_at = time.monotonic()  # after the send: nothing before it on this path
        if n < len(line):
            self.current = memoryview(line)[n:]
        return True

    def next_out(self) -> memoryview | None:
        """Take the next queued line to write (under the table's lock); None: nothing is
        queued."""
        if not self.out:
            return None
        line, kept, dropped, reply = self.out.popleft()
        self.kept -= kept
        self.in_flight -= reply
        if dropped:
            line = protocol.with_dropped(line, dropped)
        return memoryview(line)

    def next_request(self) -> bytes | None:
        """The next complete request line in the buffer, :data:`TOO_LONG` for one over
        MAX_REQUEST_BYTES (to refuse; the rest of it is skipped), None for none yet."""
        while True:
            nl = self.inbuf.find(b"\n")
            if nl < 0:
                if len(self.inbuf) > protocol.MAX_REQUEST_BYTES:
                    self.inbuf.clear()
                    if not self.discarding:
                        self.discarding = True
                        return TOO_LONG
                return None
            line = bytes(self.inbuf[:nl])
            del self.inbuf[: nl + 1]
            if self.discarding:
                self.discarding = False  # the rest of the over-long line
                continue
            if len(line) > protocol.MAX_REQUEST_BYTES:
                return TOO_LONG
            return line


@dataclass
class ServerCounters:
    accepted: int = 0
    refused: int = 0  # over max_clients
    dropped_events: int = 0  # lines dropped from full queues, all clients
    stalled: int = 0  # clients disconnected for not reading
    vanished: int = 0  # clients gone mid-write (EPIPE / ECONNRESET)
    bad_requests: int = 0
    fd_exhausted: int = 0  # episodes of accept() failing for want of file descriptors


class ClientTable:
    """The connected clients under one lock, and what the serving thread does to them.

    It never waits on a client: a line goes out at once to a client with nothing queued
    (one non-blocking ``send``), and otherwise into its bounded queue, for the I/O
    thread, which it wakes through a pipe."""

    def __init__(self, queue_max: int) -> None:
        self.queue_max = queue_max
        self.counters = ServerCounters()
        self._clients: dict[int, Client] = {}
        self._lock = threading.Lock()
        self._next_id = 1
        self._wake_r, self._wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._wake_pending = False
        self._any_probs = False
        self.any_frames = False  # does some client want the raw frames (so the loop encodes them)?

    @property
    def clients(self) -> int:
        return len(self._clients)

    @property
    def any_probabilities(self) -> bool:
        """Does some client want probabilities (so the serving loop encodes them)?"""
        return self._any_probs

    def publish(self, event: str, line: bytes, with_probs: bytes | None = None) -> None:
        """Give ``line`` to every client subscribed to ``event``; never blocks on them.

        A client with nothing queued gets it at once, by a non-blocking send from this
        (the serving) thread; the rest is queued for the I/O thread. Handing every line
        to the I/O thread costs a thread wake-up and a GIL hand-over per event, and
        right after an inference the serving thread has used its time slice, so on a
        busy machine the I/O thread waits for it to be scheduled again:
        ``tactedge bench daemon --seconds 60`` on 2 shared cores measured prediction →
        client p50 7.0 ms with the hand-over (load 9.4) and 1.6 ms without (load 12);
        the send itself takes a few tens of microseconds."""
        wake = False
        with self._lock:
            for c in self._clients.values():
                if event in c.events and not c.closed:
                    out = with_probs if with_probs and c.probabilities else line
                    if not c.send_now(out):
                        self._push(c, out, time.monotonic(), keep=False)
                        wake = True
                    elif c.current is not None:  # sent in part: the I/O thread writes the rest
                        self._wake()
        if wake:
            self._wake()

    def send_to(self, cid: int, line: bytes) -> None:
        """Queue the reply to one of ``cid``'s requests (exactly one per request line)."""
        with self._lock:
            c = self._clients.get(cid)
            if c is not None and not c.closed:
                self._push(c, line, time.monotonic(), reply=True)
        self._wake()

    def subscribe(self, cid: int, events: list[str] | None, probabilities: bool | None
                  ) -> dict[str, object] | None:
        """Change a client's subscription; its new state, or None if it is gone."""
        with self._lock:
            c = self._clients.get(cid)
            if c is None:
                return None
            if events is not None:
                c.events = set(events)
            if probabilities is not None:
                c.probabilities = probabilities
            self._subscriptions_changed()
            return {"events": protocol.subscribed(c.events), "probabilities": c.probabilities}

    # -- shared with the I/O thread ----------------------------------------------------

    def _push(self, c: Client, line: bytes, now: float, keep: bool = True,
              reply: bool = False) -> None:
        if c.push(line, now, self.queue_max, keep, reply):
            self.counters.dropped_events += 1

    def _subscriptions_changed(self) -> None:
        """Under ``_lock``: what the serving loop encodes follows what clients want."""
        self._any_probs = any(x.probabilities for x in self._clients.values())
        self.any_frames = any("frames" in x.events for x in self._clients.values())

    def _add(self, sock: socket.socket, hello: Callable[[], bytes], now: float) -> Client:
        """A new client, its hello queued (read under the lock: a model event published
        after it was read reaches the client)."""
        with self._lock:
            c = Client(sock, self._next_id, now)
            self._next_id += 1
            self._clients[c.id] = c
            self._push(c, hello(), now)
            self.counters.accepted += 1
        return c

    def _forget(self, c: Client) -> None:
        with self._lock:  # never while publish() sends on it (its fd could be reused)
            c.sock.close()
            self._clients.pop(c.id, None)
            self._subscriptions_changed()

    def _wake(self) -> None:
        if self._wake_pending:
            return
        self._wake_pending = True
        try:
            os.write(self._wake_w, b"\0")
        except BlockingIOError:
            pass

    def _drain_wake(self) -> None:
        self._wake_pending = False
        try:
            while os.read(self._wake_r, 512):
                pass
        except BlockingIOError:
            pass
