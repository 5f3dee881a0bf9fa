"""The Unix socket server: many clients, none of which can wedge the daemon.

One I/O thread runs a ``selectors`` loop over non-blocking sockets. The serving
thread sends a line at once to a client with nothing queued (one non-blocking
``send``) and otherwise appends it to the client's bounded queue and wakes the
loop through a pipe (``publish``): it never waits on a client. A client that does
not read loses its oldest queued events (counted, and told as ``"dropped"`` in
the next event it gets) and is disconnected once nothing could be written to it
for ``stall_timeout`` seconds; one that vanishes mid-write (EPIPE, ECONNRESET)
is dropped. A client's requests are read only while fewer than
:data:`~tactedge.daemon.protocol.MAX_IN_FLIGHT` of them await their replies: one
that sends faster than it reads waits on its own socket (flow control), and is
never answered out of order or cut off for it. Memory is bounded by
``max_clients × (queue + 1 + MAX_IN_FLIGHT) × line size`` plus a request buffer of
:data:`~tactedge.daemon.protocol.MAX_REQUEST_BYTES` (and one read) each.
"""

from __future__ import annotations

import errno
import grp
import logging
import os
import resource
import select
import selectors
import socket
import stat
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tactedge.daemon import protocol
from tactedge.daemon.config import MAX_SOCKET_PATH, private_dir
from tactedge.daemon.scheduling import name_thread
from tactedge.errors import ConfigError, DaemonError

__all__ = ["Client", "ServerCounters", "SocketServer", "bind_socket", "check_descriptors"]

log = logging.getLogger(__name__)

_SELECT_S = 0.25  # how often the loop looks for stalled clients without other events
_RECV = 4096
_ACCEPT_RETRY_S = 0.5  # out of descriptors: accept again this soon, or when a client leaves
# Descriptors the daemon holds besides its clients' and those open at start: the listening
# socket, the wake pipe, a refused client's brief accept, a reload's bundle file, the notify
# socket, onnxruntime's second session during a reload.
FD_HEADROOM = 16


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


@dataclass
class ServerCounters:
    accepted: int = 0
    refused: int = 0  # over max_clients
    dropped_events: int = 0  # lines dropped from full queues, all clients
    stalled: int = 0  # clients disconnected for not reading
    vanished: int = 0  # clients gone mid-write (EPIPE / ECONNRESET)
    bad_requests: int = 0
    fd_exhausted: int = 0  # episodes of accept() failing for want of file descriptors


def bind_socket(path: Path, group: str | None, *, folder: str = "existing",
                backlog: int = 16) -> socket.socket:
    """A listening socket at ``path`` (mode 0660, ``group`` if given).

    ``folder``: ``"existing"`` (a path given by the user: its folder must exist),
    ``"create"`` (a default location: created 0700 if missing) or ``"private"``
    (the /tmp fallback: created 0700, and refused unless it is ours and closed).
    A socket file left by a daemon that was killed is detected (nothing accepts a
    connection on it: ECONNREFUSED) and replaced; a live one is refused, since two
    daemons must not share a path; any other file there is left alone and refused.

    The socket is bound under a temporary name beside ``path``, given its mode and
    group, set listening, and only then linked to ``path``: whoever sees the file can
    connect at once. ``link(2)`` never replaces a file, so a daemon that started at
    the same moment keeps its socket; on failure only what this call bound is removed.
    """
    if len(os.fsencode(path)) > MAX_SOCKET_PATH:
        raise ConfigError(f"socket path too long for AF_UNIX ({MAX_SOCKET_PATH} bytes): {path}")
    if folder == "private":
        private_dir(path.parent)
    elif folder == "create":
        try:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create {path.parent}: {exc.strerror}") from exc
    elif not path.parent.is_dir():
        raise ConfigError(f"the socket's folder {path.parent} does not exist")
    _clear_stale(path)
    gid = -1
    if group is not None:
        try:
            gid = grp.getgrnam(group).gr_gid
        except KeyError:
            raise ConfigError(f"--group {group!r}: no such group") from None
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    if len(os.fsencode(tmp)) > MAX_SOCKET_PATH:
        tmp = path.with_name(f".te{os.getpid()}")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    bound: tuple[int, int] | None = None
    linked = False
    try:
        if len(os.fsencode(tmp)) > MAX_SOCKET_PATH:
            raise ConfigError(f"no room beside {path} for the socket's temporary name "
                              f"(AF_UNIX allows {MAX_SOCKET_PATH} bytes); use a shorter path")
        try:
            os.unlink(tmp)  # one left by a killed daemon of this pid
        except FileNotFoundError:
            pass
        sock.bind(str(tmp))
        st = os.lstat(tmp)
        bound = (st.st_dev, st.st_ino)
        os.chmod(tmp, 0o660)
        if gid != -1 and st.st_gid != gid:  # a file is born with the process's group
            try:
                os.chown(tmp, -1, gid)
            except OSError as exc:
                raise ConfigError(
                    f"--group {group!r}: cannot give the socket to that group: "
                    f"{errno.errorcode.get(exc.errno or 0, exc.errno)} ({exc.strerror}); "
                    "the daemon's user must be a member of it, or run it with that group "
                    "(systemd: Group=)") from None
        sock.listen(max(backlog, 16))
        sock.setblocking(False)
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise DaemonError(
                f"another tactedge daemon took {path} while this one started; two daemons "
                "must not share a socket (stop that one, or give this one --socket)") from None
        linked = True
        os.unlink(tmp)
    except BaseException:
        sock.close()
        if bound is not None:
            for name in ((tmp, path) if linked else (tmp,)):
                _unlink_if(name, bound)
        raise
    return sock


def _unlink_if(path: Path, ident: tuple[int, int]) -> None:
    """Remove ``path`` only if it is the file ``ident`` (device, inode): ours."""
    try:
        st = os.lstat(path)
        if (st.st_dev, st.st_ino) == ident:
            os.unlink(path)
    except OSError:
        pass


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


def _clear_stale(path: Path) -> None:
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise ConfigError(f"{path} exists and is not a socket; refusing to replace it")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(2.0)
    try:
        probe.connect(str(path))
    except ConnectionRefusedError:
        log.warning("removing a stale socket at %s (its daemon is gone)", path)
        os.unlink(path)
        return
    except FileNotFoundError:
        return
    except OSError as exc:
        raise DaemonError(f"cannot probe the socket at {path}: {exc.strerror or exc}") from exc
    finally:
        probe.close()
    raise DaemonError(
        f"another tactedge daemon is serving on {path}; two daemons must not share a "
        "socket (stop that one, or give this one --socket)"
    )


class SocketServer:
    """Serves ``hello`` on connect, published events, and requests.

    ``on_request(client_id, request)`` is called from the I/O thread with each parsed
    request, or the encoded refusal of a malformed one, for the serving loop to answer
    in order with exactly one :meth:`send_to` each (and :meth:`subscribe`). At most
    MAX_IN_FLIGHT per client are unanswered at a time, so it never needs to refuse.
    """

    def __init__(
        self,
        sock: socket.socket,
        path: Path,
        hello: Callable[[], bytes],
        on_request: Callable[[int, protocol.Request | bytes], None],
        *,
        queue_max: int = 256,
        stall_timeout: float = 5.0,
        max_clients: int = 32,
    ) -> None:
        self.path = path
        st = os.stat(path)
        self._ident = (st.st_dev, st.st_ino)
        self._listen = sock
        self._hello = hello
        self._on_request = on_request
        self.queue_max = queue_max
        self.stall_timeout = stall_timeout
        self.max_clients = max_clients
        self.counters = ServerCounters()
        self._clients: dict[int, Client] = {}
        self._lock = threading.Lock()
        self._next_id = 1
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._wake_pending = False
        self._stop_at: float | None = None  # flushing until this time, then closing
        self._any_probs = False
        self._accept_paused_at: float | None = None  # out of descriptors since then
        self._hup_check_at = 0.0  # when half-closed clients were last looked at
        self._retry_accept_at = 0.0
        self.any_frames = False  # does some client want the raw frames (so the loop encodes them)?
        self._thread = threading.Thread(target=self._loop, name="tactedge-io", daemon=True)

    # -- serving thread side -----------------------------------------------------------

    def start(self) -> None:
        self._sel.register(self._listen, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread.start()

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
                    if not self._send_now(c, out):
                        self._push(c, out, time.monotonic(), keep=False)
                        wake = True
        if wake:
            self._wake()

    def _send_now(self, c: Client, line: bytes) -> bool:
        """Under ``_lock``: send ``line`` right away if nothing is queued before it.

        False: queue it. A partial send leaves the rest as the line being written, for
        the I/O thread (which the caller wakes). Errors are left to the I/O thread too,
        which closes and counts a vanished client on its next write."""
        if c.pending or not line:
            return False
        if c.dropped:
            line = protocol.with_dropped(line, c.dropped)
        try:
            n = c.sock.send(line)
        except OSError:  # EAGAIN: its buffer is full; EPIPE & co: gone (the I/O thread sees)
            return False
        c.dropped = 0
        c.progress_at = time.monotonic()  # after the send: nothing before it on this path
        if n < len(line):
            c.current = memoryview(line)[n:]
            self._wake()
        return True

    def send_to(self, cid: int, line: bytes) -> None:
        """Queue the reply to one of ``cid``'s requests (exactly one per request line)."""
        with self._lock:
            c = self._clients.get(cid)
            if c is not None and not c.closed:
                self._push(c, line, time.monotonic(), reply=True)
        self._wake()

    def stop(self, bye: bytes, flush_timeout: float = 0.5) -> None:
        """Say goodbye, flush what clients will take within ``flush_timeout``, close all,
        remove the socket file (if it is still ours)."""
        with self._lock:
            now = time.monotonic()
            for c in self._clients.values():
                self._push(c, bye, now)
            self._stop_at = now + flush_timeout
        self._wake()
        self._thread.join(flush_timeout + 1.0)
        self._remove_socket()

    # -- internals ---------------------------------------------------------------------

    def _push(self, c: Client, line: bytes, now: float, keep: bool = True,
              reply: bool = False) -> None:
        """Queue ``line``; over ``queue_max`` events, the oldest event goes (replies, hello
        and bye stay: at most MAX_IN_FLIGHT + 2 of them, by the flow control on requests)."""
        if not line:
            return
        if not c.pending:
            c.progress_at = now
        c.out.append([line, keep, c.dropped, reply])
        c.dropped = 0
        if keep:
            c.kept += 1
            return
        if len(c.out) - c.kept > self.queue_max:
            for i, entry in enumerate(c.out):
                if not entry[1]:
                    del c.out[i]
                    # the line after it tells of it (and of what was dropped before it)
                    c.out[i][2] += 1 + entry[2]  # i < len: the line just queued is after it
                    break
            c.dropped_total += 1
            self.counters.dropped_events += 1

    def _wake(self) -> None:
        if self._wake_pending:
            return
        self._wake_pending = True
        try:
            os.write(self._wake_w, b"\0")
        except BlockingIOError:
            pass

    def _remove_socket(self) -> None:
        _unlink_if(self.path, self._ident)

    def _loop(self) -> None:
        name_thread("tactedge-io")
        try:
            while True:
                if self._stop_at is not None and self._listen.fileno() != -1:
                    if self._registered_fd(self._listen):
                        self._sel.unregister(self._listen)
                    self._listen.close()
                for key, mask in self._sel.select(_SELECT_S):
                    if key.data == "listen":
                        self._accept()
                    elif key.data == "wake":
                        self._drain_wake()
                    else:
                        c: Client = key.data
                        if mask & selectors.EVENT_READ and not c.closed:
                            self._read(c)
                        if mask & selectors.EVENT_WRITE and not c.closed:
                            self._write(c)
                if self._housekeeping():
                    break
        except Exception:  # the I/O thread must never die silently
            log.exception("socket server loop failed")
        finally:
            self._accept_paused_at = None  # closing: nothing is accepted again
            for c in list(self._clients.values()):
                self._close(c)
            if self._listen.fileno() != -1:
                self._listen.close()
            self._sel.close()
            os.close(self._wake_r)
            os.close(self._wake_w)

    def _pause_accepting(self, exc: OSError) -> None:
        """Out of descriptors: the listening socket stays readable, so stop watching it
        until a client leaves (or a retry is due); say so once per episode."""
        if self._accept_paused_at is None:
            self._accept_paused_at = time.monotonic()
            self.counters.fd_exhausted += 1
            log.warning("out of file descriptors (%s): not accepting connections until one "
                        "frees; %d clients served", exc.strerror, len(self._clients))
        self._retry_accept_at = time.monotonic() + _ACCEPT_RETRY_S
        if self._registered_fd(self._listen):
            self._sel.unregister(self._listen)

    def _resume_accepting(self) -> None:
        if (self._accept_paused_at is not None and self._stop_at is None
                and self._listen.fileno() != -1 and not self._registered_fd(self._listen)):
            self._sel.register(self._listen, selectors.EVENT_READ, "listen")
            self._accept()

    def _drain_wake(self) -> None:
        self._wake_pending = False
        try:
            while os.read(self._wake_r, 512):
                pass
        except BlockingIOError:
            pass

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in (errno.EMFILE, errno.ENFILE):
                    self._pause_accepting(exc)
                else:  # ECONNABORTED and the like: that connection is gone, not the others
                    log.debug("accept failed: %s", exc)
                return
            if self._accept_paused_at is not None:
                log.info("accepting connections again after %.1f s without file "
                         "descriptors", time.monotonic() - self._accept_paused_at)
                self._accept_paused_at = None
            sock.setblocking(False)
            if len(self._clients) >= self.max_clients:
                self.counters.refused += 1
                try:
                    sock.send(protocol.encode({"event": "error", "error":
                                               f"too many clients ({self.max_clients})"}))
                except OSError:
                    pass
                sock.close()
                continue
            now = time.monotonic()
            with self._lock:
                c = Client(sock, self._next_id, now)
                self._next_id += 1
                self._clients[c.id] = c
                self._push(c, self._hello(), now)
                self.counters.accepted += 1
            self._sel.register(sock, selectors.EVENT_READ, c)
            self._write(c)

    def _read(self, c: Client) -> None:
        try:
            data = c.sock.recv(_RECV)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(c, vanished=True)
            return
        if not data:
            # Shut down for writing (e.g. `echo status | socat ...`): keep sending to it
            # until it closes; it can still read the replies to what it sent.
            c.eof = True
            self._interest(c)
            return
        c.inbuf += data
        self._take_requests(c)
        self._interest(c)

    def _take_requests(self, c: Client) -> None:
        """Hand the complete request lines in ``c.inbuf`` to the serving loop while fewer
        than MAX_IN_FLIGHT of its requests await replies; the rest wait in the buffer
        (and the socket is not read meanwhile: see :meth:`_interest`)."""
        while c.in_flight < protocol.MAX_IN_FLIGHT and not c.closed:
            nl = c.inbuf.find(b"\n")
            if nl < 0:
                if len(c.inbuf) > protocol.MAX_REQUEST_BYTES:
                    c.inbuf.clear()
                    if not c.discarding:
                        c.discarding = True
                        self._refuse(c, None, None, "request longer than "
                                     f"{protocol.MAX_REQUEST_BYTES} bytes")
                return
            line = bytes(c.inbuf[:nl])
            del c.inbuf[: nl + 1]
            if c.discarding:
                c.discarding = False  # the rest of the over-long line
                continue
            if len(line) > protocol.MAX_REQUEST_BYTES:
                self._refuse(c, None, None, f"request longer than {protocol.MAX_REQUEST_BYTES}"
                             " bytes")
                continue
            self._request(c, line)

    def _refuse(self, c: Client, request: str | None, rid: object, why: str) -> None:
        self.counters.bad_requests += 1
        c.in_flight += 1
        self._on_request(c.id, protocol.reply(request, rid, False, why))

    def _request(self, c: Client, line: bytes) -> None:
        # Parsed here, answered in order by the serving loop (one queue): a client gets
        # its replies in the order of its requests.
        try:
            req = protocol.parse_request(line)
        except protocol.RequestError as exc:
            self._refuse(c, exc.request, exc.id, str(exc))
            return
        c.in_flight += 1
        self._on_request(c.id, req)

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
            self._any_probs = any(x.probabilities for x in self._clients.values())
            self.any_frames = any("frames" in x.events for x in self._clients.values())
            return {"events": protocol.subscribed(c.events), "probabilities": c.probabilities}

    def _write(self, c: Client) -> None:
        # At most a queue's worth per call: a fast reader whose queue refills as fast as it
        # drains must not keep this thread from the other clients (and the stall checks).
        for _ in range(self.queue_max + 1):
            if c.current is None:
                with self._lock:
                    if not c.out:
                        break
                    line, kept, dropped, reply = c.out.popleft()
                    c.kept -= kept
                    c.in_flight -= reply
                    if dropped:
                        line = protocol.with_dropped(line, dropped)
                c.current = memoryview(line)
            try:
                n = c.sock.send(c.current)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # EPIPE, ECONNRESET: it went away mid-write
                log.debug("client %d gone mid-write: %s", c.id, exc)
                self._close(c, vanished=True)
                return
            c.progress_at = time.monotonic()
            c.current = c.current[n:] if n < len(c.current) else None
        if c.inbuf and c.in_flight < protocol.MAX_IN_FLIGHT:
            self._take_requests(c)  # what waited for its earlier requests' replies
        self._interest(c)

    def _interest(self, c: Client) -> None:
        want = c.pending
        # Not read while MAX_IN_FLIGHT of its requests await replies: what it sends next
        # waits in its socket (flow control), and is read once it takes its replies.
        readable = not c.eof and c.in_flight < protocol.MAX_IN_FLIGHT
        mask = (selectors.EVENT_READ if readable else 0) | (selectors.EVENT_WRITE if want else 0)
        if c.closed:
            return
        if mask == 0:
            if self._registered(c):
                self._sel.unregister(c.sock)
        elif self._registered(c):
            self._sel.modify(c.sock, mask, c)
        else:
            self._sel.register(c.sock, mask, c)
        c.want_write = want

    def _registered(self, c: Client) -> bool:
        return self._registered_fd(c.sock)

    def _registered_fd(self, sock: socket.socket) -> bool:
        try:
            self._sel.get_key(sock)
        except KeyError:
            return False
        return True

    def _closed_peers(self, now: float) -> None:
        """Close clients that have gone entirely. A client that shut down only its sending
        side (``echo 'subscribe ...' | socat``) still reads, and is served; one that
        closed its socket after its last reply, with nothing more to get (``subscribe
        {"events": []}``), would never be written to again, so no write would find it
        gone: it held a client slot for ever, and enough of them shut every client out.
        The kernel tells the two apart (POLLHUP: both directions shut), once a period."""
        if now < self._hup_check_at:
            return
        self._hup_check_at = now + _SELECT_S
        idle = {c.sock.fileno(): c for c in self._clients.values()
                if c.eof and not c.closed and not c.pending}
        if not idle:
            return
        poller = select.poll()
        for fd in idle:
            poller.register(fd, 0)  # POLLHUP and POLLERR are always reported
        for fd, _ in poller.poll(0):
            c = idle[fd]
            if not c.pending:
                self._close(c)

    def _housekeeping(self) -> bool:
        """Write to clients with new output, drop stalled ones; True when done stopping."""
        now = time.monotonic()
        self._closed_peers(now)
        for c in list(self._clients.values()):
            if c.closed:
                continue
            if c.pending and not c.want_write:
                self._write(c)
            if c.closed:
                continue
            if c.pending and now - c.progress_at > self.stall_timeout:
                log.warning("client %d stopped reading for %.1f s: disconnected (%d events "
                            "dropped)", c.id, now - c.progress_at, c.dropped_total)
                self.counters.stalled += 1
                self._close(c)
        if self._accept_paused_at is not None and now >= self._retry_accept_at:
            self._resume_accepting()
        if self._stop_at is None:
            return False
        return now >= self._stop_at or not any(c.pending for c in self._clients.values())

    def _close(self, c: Client, vanished: bool = False) -> None:
        if c.closed:
            return
        c.closed = True
        if vanished:
            self.counters.vanished += 1
        if self._registered(c):
            self._sel.unregister(c.sock)
        with self._lock:  # never while publish() sends on it (its fd could be reused)
            c.sock.close()
            self._clients.pop(c.id, None)
            self._any_probs = any(x.probabilities for x in self._clients.values())
            self.any_frames = any("frames" in x.events for x in self._clients.values())
        if self._accept_paused_at is not None:
            self._resume_accepting()  # a descriptor just freed

