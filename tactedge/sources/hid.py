"""``hid://VID:PID[?serial=...]`` — a skin on USB HID, through hidapi's ``hidraw`` module.

The hidapi wheel ships two modules: ``hid`` (libusb backend, detaches the
kernel driver) and ``hidraw`` (the kernel's /dev/hidraw*, what a daemon next to
other HID users wants). This source uses ``hidraw``, and ``hid`` only where
there is no hidraw (macOS, Windows). hidapi reports failure in
three ways (an ``OSError`` for open and read, ``-1`` from write, ``[]`` on a read
timeout); each is translated here into :mod:`tactedge.errors`.
"""

from __future__ import annotations

import logging
import os
from typing import Any

from tactedge.errors import (
    DeviceBusyError,
    DeviceDisconnectedError,
    DevicePermissionError,
    ProtocolError,
    SourceError,
    require,
)
from tactedge.sources import SourceURL
from tactedge.sources._os import UDEV_HINT, busy_text
from tactedge.sources.base import RawChunk
from tactedge.sources.device import DeviceSource
from tactedge.wire.decoder import (
    HID_REPORT_BYTES,
    REPORT_INFO_BYTES,
    TEST_PID,
    TEST_VID,
    Command,
    DeviceInfo,
    encode_command,
    report_size,
)

__all__ = ["HidSource", "enumerate_hid"]

log = logging.getLogger(__name__)
_DRAIN = 64  # reports taken per read once one has arrived, to decode in batches


def _hidraw(module: Any = None) -> Any:
    if module is not None:
        return module
    try:
        import hidraw  # Linux: the kernel hidraw backend

        return hidraw
    except ImportError:
        # macOS/Windows wheels ship only `hid` (the platform's native HID API there)
        return require("hid", "hid", "hid:// skins")


def enumerate_hid(vid: int | None = TEST_VID, pid: int | None = TEST_PID,
                  hidapi: Any = None) -> list[dict[str, Any]]:
    """HID devices matching ``vid``/``pid`` (``None``: any), one dict per interface."""
    hid = _hidraw(hidapi)
    return [
        {"bus": "hid", "vid": d["vendor_id"], "pid": d["product_id"],
         "serial": d.get("serial_number") or "", "path": _text(d.get("path", b"")),
         "product": d.get("product_string") or "", "manufacturer": d.get("manufacturer_string")
         or "", "interface": d.get("interface_number", -1)}
        for d in hid.enumerate(vid or 0, pid or 0)
        if (vid is None or d["vendor_id"] == vid) and (pid is None or d["product_id"] == pid)
    ]


def _text(path: bytes | str) -> str:
    return path.decode(errors="replace") if isinstance(path, bytes) else str(path)


class HidSource(DeviceSource):
    """A skin on HID. ``serial`` picks one of several; after the first open the source is
    pinned to that serial, so a reconnect never picks up a different skin."""

    scheme = "hid"

    def __init__(self, vid: int = TEST_VID, pid: int = TEST_PID, serial: str | None = None,
                 *, hidapi: Any = None, **common: Any) -> None:
        self._hid = _hidraw(hidapi)
        super().__init__(vid, pid, serial, **common)
        size = report_size(self.info.sample_format, self.info.frames_per_report,
                           self.info.geometry.taxels)
        self._read_bytes = max(HID_REPORT_BYTES, size)

    @classmethod
    def from_url(cls, url: SourceURL, **options: Any) -> HidSource:
        url.check_keys({"serial", "reconnect"})
        vid, pid = url.vid_pid(TEST_VID, TEST_PID)
        kwargs: dict[str, Any] = {"serial": url.get("serial"),
                                  "reconnect": url.get_bool("reconnect", False)}
        kwargs.update(options)
        return cls(vid, pid, **kwargs)

    # -- connection ---------------------------------------------------------------------

    def _find(self) -> dict[str, Any] | None:
        for d in self._hid.enumerate(self.vid, self.pid):
            if self.serial is None or d.get("serial_number") == self.serial:
                return dict(d)
        return None

    def _open(self, found: dict[str, Any]) -> DeviceInfo:
        path = found["path"]
        dev = self._hid.device()
        try:
            dev.open_path(path)
        except OSError as exc:
            raise self._open_error(_text(path), exc) from exc
        try:
            dev.set_nonblocking(1)
            info = DeviceInfo.decode(dev.get_feature_report(0x02, REPORT_INFO_BYTES))
        except (OSError, ValueError, ProtocolError) as exc:
            dev.close()
            raise SourceError(
                f"{self.name} ({_text(path)}) did not answer DEVICE_INFO as protocol v1 "
                f"requires: {exc}"
            ) from exc
        if self.serial is None:
            self.serial = info.serial or found.get("serial_number") or None
        if dev.send_feature_report(encode_command(Command.START)) < 0:
            dev.close()
            raise SourceError(f"{self.name}: the skin refused the START command")
        self._dev = dev
        return info

    def _open_error(self, path: str, exc: OSError) -> SourceError:
        # hidapi says only "open failed"; the device node tells us why
        if os.path.exists(path) and not os.access(path, os.R_OK | os.W_OK):
            return DevicePermissionError(f"permission denied on {path} ({self.name}); "
                                         + UDEV_HINT)
        if os.path.exists(path):
            return DeviceBusyError(busy_text(path))
        return SourceError(f"could not open {self.name} at {path}: {exc}")

    def _release(self, dev: Any) -> None:
        try:
            dev.close()
        except (OSError, ValueError):
            pass

    # -- data ---------------------------------------------------------------------------

    def _read_raw(self, timeout: float | None) -> RawChunk:
        dev = self._handle()
        try:
            first = dev.read(self._read_bytes, self._poll_ms(timeout))
            if not first:
                return []
            out = [bytes(first)]
            for _ in range(_DRAIN):
                more = dev.read(self._read_bytes, 0)  # non-blocking: what is queued
                if not more:
                    break
                out.append(bytes(more))
            return out
        except (OSError, ValueError) as exc:
            # hidapi's only signal of an unplug is a failed read
            self._drop_handle()
            raise DeviceDisconnectedError(f"{self.name} disconnected: {exc}") from exc

    def command(self, command: Command, argument: int = 0) -> None:
        """Send START/STOP/SET_RATE/TARE; raises if the device refuses the feature report."""
        if self._dev is None or self._dev.send_feature_report(
            encode_command(command, argument)
        ) < 0:
            raise SourceError(f"{self.name}: could not send {command.name}")

    def _close_raw(self) -> None:
        if self._dev is not None and self._dev.send_feature_report(
            encode_command(Command.STOP)
        ) < 0:
            log.debug("%s: STOP not delivered (already gone)", self.name)
        self._drop_handle()
