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
Each client's queue, and the table the serving thread publishes to, live in
:mod:`~tactedge.daemon.clients`; here: the socket file and the I/O thread.
"""

from __future__ import annotations

import errno
import grp
import logging
import os
import select
import selectors
import socket
import stat
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from tactedge.daemon import protocol
from tactedge.daemon.clients import (
    TOO_LONG,
    Client,
    ClientTable,
    ServerCounters,
    check_descriptors,
)
from tactedge.daemon.config import MAX_SOCKET_PATH, private_dir
from tactedge.daemon.scheduling import io_thread
from tactedge.errors import ConfigError, DaemonError

__all__ = ["Client", "ServerCounters", "SocketServer", "bind_socket", "check_descriptors"]

log = logging.getLogger(__name__)

_SELECT_S = 0.25  # how often the loop looks for stalled clients without other events
_RECV = 4096
_ACCEPT_RETRY_S = 0.5  # out of descriptors: accept again this soon, or when a client leaves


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
    _socket_folder(path, folder)
    _clear_stale(path)
    gid = _group_id(group)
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
            _give_to_group(tmp, gid, group)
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


def _socket_folder(path: Path, folder: str) -> None:
    """The folder the socket goes in, as ``folder`` asks (see :func:`bind_socket`)."""
    if folder == "private":
        private_dir(path.parent)
    elif folder == "create":
        try:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create {path.parent}: {exc.strerror}") from exc
    elif not path.parent.is_dir():
        raise ConfigError(f"the socket's folder {path.parent} does not exist")


def _group_id(group: str | None) -> int:
    """``--group``'s id (-1: none given)."""
    if group is None:
        return -1
    try:
        return grp.getgrnam(group).gr_gid
    except KeyError:
        raise ConfigError(f"--group {group!r}: no such group") from None


def _give_to_group(tmp: Path, gid: int, group: str | None) -> None:
    try:
        os.chown(tmp, -1, gid)
    except OSError as exc:
        raise ConfigError(
            f"--group {group!r}: cannot give the socket to that group: "
            f"{errno.errorcode.get(exc.errno or 0, exc.errno)} ({exc.strerror}); "
            "the daemon's user must be a member of it, or run it with that group "
            "(systemd: Group=)") from None


def _unlink_if(path: Path, ident: tuple[int, int]) -> None:
    """Remove ``path`` only if it is the file ``ident`` (device, inode): ours."""
    try:
        st = os.lstat(path)
        if (st.st_dev, st.st_ino) == ident:
            os.unlink(path)
    except OSError:
        pass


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


class SocketServer(ClientTable):
    """Serves ``hello`` on connect, published events, and requests.

    ``on_request(client_id, request)`` is called from the I/O thread with each parsed
    request, or the encoded refusal of a malformed one, for the serving loop to answer
    in order with exactly one :meth:`send_to` each (and :meth:`subscribe`). At most
    MAX_IN_FLIGHT per client are unanswered at a time, so it never needs to refuse.
    What the serving thread calls is the :class:`~tactedge.daemon.clients.ClientTable`'s;
    this class adds the I/O thread: accepting, reading, writing, dropping.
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
        super().__init__(queue_max)
        self._listen = sock
        self._hello = hello
        self._on_request = on_request
        self.stall_timeout = stall_timeout
        self.max_clients = max_clients
        self._sel = selectors.DefaultSelector()
        self._stop_at: float | None = None  # flushing until this time, then closing
        self._accept_paused_at: float | None = None  # out of descriptors since then
        self._hup_check_at = 0.0  # when half-closed clients were last looked at
        self._retry_accept_at = 0.0
        self._thread = threading.Thread(target=self._loop, name="tactedge-io", daemon=True)

    # -- serving thread side -----------------------------------------------------------

    def start(self) -> None:
        self._sel.register(self._listen, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread.start()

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
        _unlink_if(self.path, self._ident)

    # -- the I/O thread ----------------------------------------------------------------

    def _loop(self) -> None:
        io_thread("tactedge-io")
        try:
            while True:
                if self._stop_at is not None and self._listen.fileno() != -1:
                    if _watched(self._sel, self._listen):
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
        if _watched(self._sel, self._listen):
            self._sel.unregister(self._listen)

    def _resume_accepting(self) -> None:
        if (self._accept_paused_at is not None and self._stop_at is None
                and self._listen.fileno() != -1 and not _watched(self._sel, self._listen)):
            self._sel.register(self._listen, selectors.EVENT_READ, "listen")
            self._accept()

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
                _turn_away(sock, f"too many clients ({self.max_clients})")
                continue
            c = self._add(sock, self._hello, time.monotonic())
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
            _interest(self._sel, c)
            return
        c.inbuf += data
        self._take_requests(c)
        _interest(self._sel, c)

    def _take_requests(self, c: Client) -> None:
        """Hand the complete request lines in ``c.inbuf`` to the serving loop while fewer
        than MAX_IN_FLIGHT of its requests await replies; the rest wait in the buffer
        (and the socket is not read meanwhile: see :func:`_interest`)."""
        while c.in_flight < protocol.MAX_IN_FLIGHT and not c.closed:
            line = c.next_request()
            if line is None:
                return
            if line == TOO_LONG:
                self._refuse(c, None, None, "request longer than "
                             f"{protocol.MAX_REQUEST_BYTES} bytes")
                continue
            # Parsed here, answered in order by the serving loop (one queue): a client
            # gets its replies in the order of its requests.
            try:
                req = protocol.parse_request(line)
            except protocol.RequestError as exc:
                self._refuse(c, exc.request, exc.id, str(exc))
                continue
            c.in_flight += 1
            self._on_request(c.id, req)

    def _refuse(self, c: Client, request: str | None, rid: object, why: str) -> None:
        self.counters.bad_requests += 1
        c.in_flight += 1
        self._on_request(c.id, protocol.reply(request, rid, False, why))

    def _write(self, c: Client) -> None:
        # At most a queue's worth per call: a fast reader whose queue refills as fast as it
        # drains must not keep this thread from the other clients (and the stall checks).
        for _ in range(self.queue_max + 1):
            if c.current is None:
                with self._lock:  # pending from the moment it leaves the queue (send_now)
                    if c.current is None:  # a partial direct send may have set it meanwhile
                        c.current = c.next_out()
                if c.current is None:
                    break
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
        _interest(self._sel, c)

    def _housekeeping(self) -> bool:
        """Write to clients with new output, drop stalled ones; True when done stopping."""
        now = time.monotonic()
        if now >= self._hup_check_at:
            self._hup_check_at = now + _SELECT_S
            for c in _hung_up(self._clients.values()):
                if not c.pending:
                    self._close(c)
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
        if _watched(self._sel, c.sock):
            self._sel.unregister(c.sock)
        self._forget(c)
        if self._accept_paused_at is not None:
            self._resume_accepting()  # a descriptor just freed


def _interest(sel: selectors.BaseSelector, c: Client) -> None:
    """Watch ``c`` for what it needs now: writing while it has output, reading unless
    it shut down its side or awaits MAX_IN_FLIGHT replies."""
    want = c.pending
    # Not read while MAX_IN_FLIGHT of its requests await replies: what it sends next
    # waits in its socket (flow control), and is read once it takes its replies.
    readable = not c.eof and c.in_flight < protocol.MAX_IN_FLIGHT
    mask = (selectors.EVENT_READ if readable else 0) | (selectors.EVENT_WRITE if want else 0)
    if c.closed:
        return
    if mask == 0:
        if _watched(sel, c.sock):
            sel.unregister(c.sock)
    elif _watched(sel, c.sock):
        sel.modify(c.sock, mask, c)
    else:
        sel.register(c.sock, mask, c)
    c.want_write = want


def _watched(sel: selectors.BaseSelector, sock: socket.socket) -> bool:
    try:
        sel.get_key(sock)
    except KeyError:
        return False
    return True


def _turn_away(sock: socket.socket, why: str) -> None:
    """Tell a connection the daemon cannot serve why, and close it."""
    try:
        sock.send(protocol.encode({"event": "error", "error": why}))
    except OSError:
        pass
    sock.close()


def _hung_up(clients: Iterable[Client]) -> list[Client]:
    """The clients that have gone entirely. A client that shut down only its sending
    side (``echo 'subscribe ...' | socat``) still reads, and is served; one that
    closed its socket after its last reply, with nothing more to get (``subscribe
    {"events": []}``), would never be written to again, so no write would find it
    gone: it held a client slot for ever, and enough of them shut every client out.
    The kernel tells the two apart (POLLHUP: both directions shut)."""
    idle = {c.sock.fileno(): c for c in clients if c.eof and not c.closed and not c.pending}
    if not idle:
        return []
    poller = select.poll()
    for fd in idle:
        poller.register(fd, 0)  # POLLHUP and POLLERR are always reported
    return [idle[fd] for fd, _ in poller.poll(0)]
