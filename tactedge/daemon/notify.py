"""The systemd notify protocol (``sd_notify(3)``), spoken directly on the stdlib socket.

Why by hand and not a library: the protocol is one datagram of ``KEY=VALUE``
lines to the ``AF_UNIX`` socket named by ``$NOTIFY_SOCKET`` (a path, or an
abstract socket when it starts with ``@``); this is about forty lines, adds no
dependency to the robot-side install, and handles the abstract namespace that
some small wrappers get wrong. Without ``$NOTIFY_SOCKET`` every call is silent,
so the daemon runs unchanged outside systemd. A failed send is logged once and
never raised: the service must not die because its manager went away.
"""

from __future__ import annotations

import logging
import os
import socket
import time

__all__ = ["Notifier"]

log = logging.getLogger(__name__)


class Notifier:
    """``READY=1``, ``RELOADING=1``, ``STOPPING=1``, ``WATCHDOG=1`` and ``STATUS=``."""

    def __init__(self, address: str | None, watchdog_usec: int | None = None) -> None:
        self._address: str | None = None
        self._sock: socket.socket | None = None
        self._warned = False
        if address:
            # "@name" is Linux's abstract namespace: a leading NUL byte in sun_path
            self._address = "\0" + address[1:] if address.startswith("@") else address
            # Non-blocking: a manager that does not read (its queue full) must never stall
            # the serving loop; such a message is dropped (and logged once) instead.
            self._sock = socket.socket(
                socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
            )
        self.watchdog_usec = watchdog_usec if self._sock is not None else None

    @classmethod
    def from_env(cls) -> Notifier:
        """From ``$NOTIFY_SOCKET`` and ``$WATCHDOG_USEC`` (honoured only when
        ``$WATCHDOG_PID`` is unset or names this process, as sd_watchdog_enabled does)."""
        usec: int | None = None
        pid = os.environ.get("WATCHDOG_PID")
        try:
            if pid is None or int(pid) == os.getpid():
                value = int(os.environ.get("WATCHDOG_USEC", "0"))
                usec = value if value > 0 else None
        except ValueError:
            log.warning("ignoring a malformed WATCHDOG_USEC / WATCHDOG_PID")
        return cls(os.environ.get("NOTIFY_SOCKET"), usec)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    @property
    def watchdog_interval(self) -> float | None:
        """How often to send ``WATCHDOG=1`` (half the timeout, as systemd advises), or None."""
        return None if self.watchdog_usec is None else self.watchdog_usec / 2e6

    def send(self, *fields: str) -> None:
        if self._sock is None or self._address is None:
            return
        message = "\n".join(f.replace("\n", " ") for f in fields).encode()
        try:
            self._sock.sendto(message, self._address)
        except OSError as exc:
            if not self._warned:
                self._warned = True
                log.warning("cannot notify the service manager at %r: %s",
                            self._address.replace("\0", "@"), exc)

    def ready(self, status: str | None = None) -> None:
        self.send("READY=1", *([f"STATUS={status}"] if status else []))

    def reloading(self) -> None:
        # MONOTONIC_USEC lets Type=notify-reload units match the reload to this message
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        self.send("RELOADING=1", f"MONOTONIC_USEC={usec}")

    def stopping(self) -> None:
        self.send("STOPPING=1")

    def watchdog(self) -> None:
        if self.watchdog_usec is not None:
            self.send("WATCHDOG=1")

    def status(self, text: str) -> None:
        self.send(f"STATUS={text}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
