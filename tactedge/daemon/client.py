"""The SDK side of the daemon: :class:`DaemonClient`, in the standard library only.

::

    import tactedge as te

    with te.DaemonClient() as daemon:            # the default socket, or DaemonClient(path)
        print(daemon.hello["model"]["class_names"])
        for pred in daemon:                      # prediction events, as dicts
            print(pred["label"], pred["confidence"])

It reconnects (with backoff) when the daemon restarts, and re-sends the
subscription; ``hello`` then describes the new daemon. A request whose reply the
old daemon never sent is sent again to the new one.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from tactedge.daemon.config import check_private_dir, default_socket_path, fallback_socket_path
from tactedge.errors import DaemonError

__all__ = ["DaemonClient"]

log = logging.getLogger(__name__)

Event = dict[str, Any]
_MAX_LINE = 1 << 20  # a daemon line is a few KiB at most; more means the peer is not one


def _check_fallback(path: Path) -> None:
    """Refuse the /tmp fallback folder unless it is ours and closed (never retried:
    a folder someone else made does not become ours by waiting)."""
    why = check_private_dir(path.parent)
    if why is not None:
        raise DaemonError(f"not connecting to {path}: {why}; another user could "
                          "serve fake predictions there (set TACTEDGE_SOCKET or "
                          "XDG_RUNTIME_DIR)")


def _hello_refusal(path: Path, hello: Event) -> str | None:
    """Why the daemon's first line is not a hello this client can talk to (None: it is)."""
    if hello.get("event") == "error":  # e.g. over its --max-clients
        return f"the daemon at {path} refused the connection: {hello.get('error')}"
    if hello.get("event") != "hello":
        return f"{path}: expected hello, got {hello.get('event')!r}"
    if hello.get("protocol") != 1:
        return f"{path}: daemon speaks protocol {hello.get('protocol')!r}, this client 1"
    return None


class _Lines:
    """One connection to the daemon at ``path``, read a protocol line at a time."""

    def __init__(self, sock: socket.socket, path: Path) -> None:
        self._sock = sock
        self._path = path
        self._buf = bytearray()

    @classmethod
    def open(cls, path: Path, timeout: float | None) -> _Lines:
        """Connect (waiting ``timeout``, else 10 s, for the daemon to accept)."""
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            sock.settimeout(timeout if timeout is not None else 10.0)
            sock.connect(str(path))
            sock.settimeout(timeout)
        except OSError:
            sock.close()
            raise
        return cls(sock, path)

    def read(self) -> Event:
        """The next line, decoded; ConnectionResetError when the daemon closed it,
        TimeoutError when it said nothing for the socket's timeout."""
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl])
                del self._buf[: nl + 1]
                try:
                    doc = json.loads(line)
                except ValueError as exc:
                    raise DaemonError(f"{self._path}: not a protocol line: {line[:80]!r}"
                                      ) from exc
                if not isinstance(doc, dict):
                    raise DaemonError(f"{self._path}: not a protocol line: {line[:80]!r}")
                return doc
            if len(self._buf) > _MAX_LINE:
                raise DaemonError(f"{self._path}: line longer than {_MAX_LINE} bytes")
            data = self._sock.recv(65536)
            if not data:
                raise ConnectionResetError("the daemon closed the connection")
            self._buf += data

    def send(self, doc: Event) -> None:
        self._sock.sendall(json.dumps(doc).encode() + b"\n")

    def close(self) -> None:
        self._sock.close()


class DaemonClient:
    """A connection to ``tactedge daemon``.

    ``path``: the socket (default: ``$TACTEDGE_SOCKET``, the system service's, else
    the per-user one the daemon picks). ``reconnect``: when the daemon goes away
    (restart, ``bye``), wait for it with exponential backoff from ``backoff`` to
    ``backoff_max`` seconds and go on; ``reconnect_timeout`` gives up (DaemonError).
    ``events`` / ``probabilities``: the subscription (sent on every connect).
    ``timeout``: how long one read may wait for the daemon before DaemonError
    (None: forever; the daemon sends status at least once a period).
    ``on_wait(path, reason)``: called when a connect fails and the client starts waiting
    for the daemon (once per wait), e.g. to tell a user what it waits for.

    The per-user fallback socket in /tmp (no ``$TACTEDGE_SOCKET``, no
    ``$XDG_RUNTIME_DIR``) is used only in a folder that is this user's and closed to
    others, as the daemon requires: anyone can create that folder first.
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | None = None,
        *,
        reconnect: bool = True,
        reconnect_timeout: float | None = None,
        backoff: float = 0.1,
        backoff_max: float = 2.0,
        events: Sequence[str] | None = None,
        probabilities: bool = False,
        timeout: float | None = None,
        on_wait: Callable[[Path, str], None] | None = None,
    ) -> None:
        self.path = Path(path) if path is not None else default_socket_path(for_client=True)
        self._private = path is None and self.path == fallback_socket_path()
        self._on_wait = on_wait
        self.reconnect = reconnect
        self.reconnect_timeout = reconnect_timeout
        self._backoff = (backoff, backoff_max)
        self._events = list(events) if events is not None else None
        self._probabilities = probabilities
        self.timeout = timeout
        self._conn: _Lines | None = None
        self._pending: deque[Event] = deque()
        self._next_id = 1
        self.hello: Event = {}
        self.connects = 0
        self.dropped = 0  # events the daemon dropped for this client (its queue was full)
        self._connect_first()

    # -- connection --------------------------------------------------------------------

    def _connect_first(self) -> None:
        try:
            self._connect()
        except (OSError, DaemonError) as exc:
            if not self.reconnect:
                raise DaemonError(f"cannot reach the daemon at {self.path}: {exc}") from exc
            self._reconnect(exc)

    def _trusted(self) -> None:
        if self._private:
            _check_fallback(self.path)

    def _connect(self) -> None:
        self._trusted()
        self._conn = _Lines.open(self.path, self.timeout)
        self._pending.clear()
        hello = self._read_event()
        why = _hello_refusal(self.path, hello)
        if why is not None:
            self.close()
            raise DaemonError(why)
        self.hello = hello
        self.connects += 1
        if self._events is not None or self._probabilities:
            # what came before the subscription applied is not what was asked for: dropped
            self._request("subscribe", self._subscription(), keep=False, resend=False)

    def _subscription(self) -> dict[str, Any]:
        args: dict[str, Any] = {"probabilities": self._probabilities}
        if self._events is not None:
            args["events"] = self._events
        return args

    def _reconnect(self, why: BaseException | None = None) -> None:
        self.close()
        delay, start = self._backoff[0], time.monotonic()
        told = False
        while True:
            if why is not None and not told:
                told = True
                reason = str(why) or type(why).__name__
                log.info("waiting for the daemon at %s: %s", self.path, reason)
                if self._on_wait is not None:
                    self._on_wait(self.path, reason)
            if (self.reconnect_timeout is not None
                    and time.monotonic() - start > self.reconnect_timeout):
                raise DaemonError(f"the daemon at {self.path} did not come back within "
                                  f"{self.reconnect_timeout:g} s"
                                  + (f" (last: {why})" if why is not None else ""))
            self._trusted()
            try:
                self._connect()
                log.info("connected to the daemon at %s", self.path)
                return
            except (OSError, DaemonError) as exc:
                log.debug("daemon not reachable yet: %s", exc)
                why = exc
                self.close()
            time.sleep(delay)
            delay = min(delay * 2, self._backoff[1])

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- reading -----------------------------------------------------------------------

    def _read_event(self) -> Event:
        if self._conn is None:
            raise DaemonError("not connected")
        try:
            doc = self._conn.read()
        except TimeoutError as exc:
            raise DaemonError(f"no word from the daemon for {self.timeout} s") from exc
        self.dropped += int(doc.get("dropped", 0))
        return doc

    def _next(self) -> Event:
        """The next event; reconnects (if allowed) when the daemon goes away."""
        while True:
            if self._pending:
                return self._pending.popleft()
            try:
                if self._conn is None:
                    raise ConnectionResetError("not connected")
                ev = self._read_event()
            except OSError:
                if not self.reconnect:
                    self.close()
                    raise DaemonError(f"lost the daemon at {self.path}") from None
                self._reconnect(ConnectionResetError("the daemon went away"))
                continue
            if ev.get("event") == "bye":
                self.close()  # the daemon is stopping; the next read waits for the next one
            return ev

    def events(self) -> Iterator[Event]:
        """Every event (prediction, status, model, bye, hello after a reconnect...)."""
        last = self.connects
        while True:
            ev = self._next()
            if self.connects != last:  # a new daemon: tell the caller with its hello
                last = self.connects
                yield self.hello
            yield ev

    def predictions(self) -> Iterator[Event]:
        """Only the prediction events."""
        return (ev for ev in self.events() if ev.get("event") == "prediction")

    def __iter__(self) -> Iterator[Event]:
        return self.predictions()

    # -- requests ----------------------------------------------------------------------

    def _request(self, kind: str, args: dict[str, Any] | None = None, keep: bool = True,
                 resend: bool = True) -> Event:
        """Send one request and wait for its reply. With reconnect on (and ``resend``), a
        daemon that goes away first (restart, ``bye``) is waited for as :meth:`events`
        does, and the request sent again to the next one."""
        while True:
            if self._conn is None:
                if not (self.reconnect and resend):
                    raise ConnectionResetError("not connected to the daemon")
                self._reconnect(ConnectionResetError("not connected"))
            try:
                ev = self._exchange(kind, args, keep)
            except OSError:
                self.close()
                if not (self.reconnect and resend):
                    raise
                continue
            if ev is not None:
                return ev

    def _exchange(self, kind: str, args: dict[str, Any] | None, keep: bool) -> Event | None:
        """One request on the current connection: its reply, or None if the daemon said
        ``bye`` first (it is stopping; the reply will not come)."""
        assert self._conn is not None
        rid = self._next_id
        self._next_id += 1
        self._conn.send({"request": kind, "id": rid, **(args or {})})
        held: list[Event] = []
        while True:
            ev = self._read_event()
            if ev.get("event") == "reply" and ev.get("id") == rid:
                if keep:
                    self._pending.extend(held)  # events that came meanwhile, for iteration
                return ev
            if ev.get("event") == "bye":
                self.close()
                if keep:
                    self._pending.extend(held)
                    self._pending.append(ev)
                return None
            held.append(ev)
            if len(held) > 10_000:
                raise DaemonError(f"no reply to {kind!r} from the daemon")

    def _checked(self, kind: str, args: dict[str, Any] | None = None) -> Event:
        try:
            ev = self._request(kind, args)
        except OSError as exc:
            raise DaemonError(f"lost the daemon at {self.path} during {kind!r}") from exc
        if not ev.get("ok"):
            raise DaemonError(f"the daemon refused {kind!r}: {ev.get('error')}")
        return ev

    def status(self) -> Event:
        """The daemon's current status (the body of a status event)."""
        body: Event = self._checked("status")["status"]
        return body

    def reload(self, name: str | None = None) -> Event:
        """Reload the configured model, or ``name`` from the daemon's --models-dir.
        Returns the model now served; DaemonError (with the reason) if refused."""
        model: Event = self._checked("reload", {} if name is None else {"model": name})["model"]
        return model

    def subscribe(self, events: Sequence[str] | None = None,
                  probabilities: bool | None = None) -> Event:
        """Change which events come (``prediction``, ``status``, ``model``) and whether
        predictions carry probabilities; kept across reconnects."""
        if events is not None:
            self._events = list(events)
        if probabilities is not None:
            self._probabilities = probabilities
        sub: Event = self._checked("subscribe", self._subscription())["subscription"]
        return sub
