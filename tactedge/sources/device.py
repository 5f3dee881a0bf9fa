"""The connection core that ``hid://`` and ``usb://`` share: a skin on USB, found by
VID:PID and serial, opened, told to START, reopened after an unplug.

A backend implements four hooks over its library's handle: ``_find()`` (the device to
open, or ``None``), ``_open(found)`` (open it, read DEVICE_INFO, send START; set
``self._dev``; translate every library error), ``_release(dev)`` (let go of a handle,
quietly) and :meth:`~tactedge.sources.base.FrameSource._read_raw`. The rest is here:
the first connect, its refusal when nothing is there, the serial pinned after the
first open so a reconnect never picks up a different skin, the geometry check on the
way back, and the handle dropped exactly once.
"""

from __future__ import annotations

from typing import Any

from tactedge.errors import DeviceDisconnectedError, DeviceNotFoundError, SourceError
from tactedge.sources.base import FrameSource
from tactedge.wire.decoder import DeviceInfo

__all__ = ["POLL_MS", "DeviceSource"]

POLL_MS = 250  # a blocking read wakes up this often so close() and timeouts stay prompt


class DeviceSource(FrameSource):
    """A skin at ``scheme://VID:PID[?serial=...]``; ``serial`` picks one of several."""

    def __init__(self, vid: int, pid: int, serial: str | None, **common: Any) -> None:
        self.vid, self.pid, self.serial = vid, pid, serial
        self._dev: Any = None
        self.info = self._connect()
        super().__init__(self.info.geometry, **common)

    @property
    def name(self) -> str:
        serial = f"?serial={self.serial}" if self.serial else ""
        return f"{self.scheme}://{self.vid:04X}:{self.pid:04X}{serial}"

    # -- backend hooks ------------------------------------------------------------------

    def _find(self) -> Any:
        """The device to open (as the library describes it), or ``None``."""
        raise NotImplementedError

    def _open(self, found: Any) -> DeviceInfo:
        """Open ``found``, read its DEVICE_INFO, send START and keep the handle in
        ``self._dev``; on failure release what was opened and raise a tactedge error."""
        raise NotImplementedError

    def _release(self, dev: Any) -> None:
        """Let go of ``dev``; a device already gone is no error."""
        raise NotImplementedError

    # -- the shared lifecycle -----------------------------------------------------------

    def _connect(self) -> DeviceInfo:
        found = self._find()
        if found is None:
            raise DeviceNotFoundError(
                f"no skin at {self.name}; 'tactedge devices' lists the connected ones"
            )
        return self._open(found)

    def _reconnect(self) -> bool:
        self._drop_handle()
        try:
            if self._find() is None:
                return False
            info = self._connect()
        except DeviceDisconnectedError:
            return False  # it vanished again while we opened it
        if info.geometry != self.geometry:
            self._drop_handle()
            raise SourceError(
                f"{self.name} came back as a {info.geometry.rows}x{info.geometry.cols} skin, "
                f"not the {self.geometry.rows}x{self.geometry.cols} it was"
            )
        self.info = info
        return True

    def _drop_handle(self) -> None:
        if self._dev is not None:
            self._release(self._dev)
            self._dev = None

    def _handle(self) -> Any:
        """The open handle; :class:`DeviceDisconnectedError` when there is none."""
        if self._dev is None:
            raise DeviceDisconnectedError(f"{self.name} is not connected")
        return self._dev

    @staticmethod
    def _poll_ms(timeout: float | None) -> int:
        """A read's wait in ms: ``timeout``, but never longer than :data:`POLL_MS`."""
        return POLL_MS if timeout is None else max(1, min(POLL_MS, round(timeout * 1000)))
