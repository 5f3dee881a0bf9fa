"""``usb://VID:PID[?serial=...]`` — a skin's vendor bulk endpoint, through pyusb.

pyusb finds no libusb on most robots by itself (``NoBackendError``); the
``libusb-package`` wheel ships one, and this source always passes its backend.
pyusb's errors carry an ``errno``: 13 → permission (udev rule), 16 → busy (who
holds it), 19 → gone; a timeout is ``USBTimeoutError``. Bulk bytes use the
sync/length framing of PROTOCOL.md, so a read may start mid-frame.
"""

from __future__ import annotations

import errno
import logging
from typing import Any

from tactedge.errors import (
    DeviceBusyError,
    DeviceDisconnectedError,
    DevicePermissionError,
    MissingDependencyError,
    ProtocolError,
    SourceError,
    TactedgeError,
    require,
)
from tactedge.sources import SourceURL
from tactedge.sources._os import UDEV_HINT, busy_text
from tactedge.sources.base import RawChunk
from tactedge.sources.device import DeviceSource
from tactedge.wire.decoder import (
    REPORT_INFO,
    REPORT_INFO_BYTES,
    TEST_PID,
    TEST_VID,
    Command,
    DeviceInfo,
    encode_command,
)

__all__ = ["UsbSource", "enumerate_usb", "usb_backend"]

log = logging.getLogger(__name__)
_VENDOR_IN = 0xC1  # vendor request, interface recipient, device-to-host
_VENDOR_OUT = 0x41
_NO_DEVICE = -4  # LIBUSB_ERROR_NO_DEVICE, when pyusb leaves errno unset
_IO = -1  # LIBUSB_ERROR_IO


def usb_backend() -> Any:
    """The libusb-1.0 backend shipped by ``libusb-package``."""
    libusb_package = require("libusb_package", "usb", "usb:// skins")
    backend = libusb_package.get_libusb1_backend()  # type: ignore[attr-defined]
    if backend is None:
        raise MissingDependencyError("libusb_package", "usb", "a libusb backend for usb:// skins")
    return backend


def _modules(core: Any, util: Any) -> tuple[Any, Any]:
    if core is None:
        require("usb", "usb", "usb:// skins")
        import usb.core
        import usb.util

        return usb.core, usb.util
    return core, util


def _node(dev: Any) -> str:
    return f"/dev/bus/usb/{int(dev.bus):03d}/{int(dev.address):03d}"


def translate(core: Any, exc: BaseException, what: str, dev: Any = None) -> TactedgeError:
    """A pyusb error as a tactedge error with advice."""
    code = getattr(exc, "errno", None)
    backend_code = getattr(exc, "backend_error_code", None)
    if code == errno.EACCES:
        return DevicePermissionError(f"permission denied on {what}; " + UDEV_HINT)
    if code == errno.EBUSY:
        node = _node(dev) if dev is not None else what
        return DeviceBusyError(busy_text(node))
    # an unplug mid-transfer surfaces as NO_DEVICE, or on some host controllers as EIO
    if code in (errno.ENODEV, errno.EIO) or backend_code in (_NO_DEVICE, _IO):
        return DeviceDisconnectedError(f"{what} disconnected")
    if isinstance(exc, core.NoBackendError):
        return MissingDependencyError("libusb_package", "usb", "a libusb backend")
    return SourceError(f"{what}: {exc}")


def _serial(util: Any, dev: Any) -> str:
    try:
        return str(dev.serial_number or "")
    except (ValueError, OSError, NotImplementedError):  # no permission to read descriptors
        return ""


def enumerate_usb(vid: int | None = TEST_VID, pid: int | None = TEST_PID, *, usb_core: Any = None,
                  usb_util: Any = None, backend: Any = None) -> list[dict[str, Any]]:
    core, util = _modules(usb_core, usb_util)
    backend = backend if backend is not None else usb_backend()
    kwargs: dict[str, Any] = {}
    if vid is not None:
        kwargs["idVendor"] = vid
    if pid is not None:
        kwargs["idProduct"] = pid
    out = []
    for dev in core.find(find_all=True, backend=backend, **kwargs):
        out.append({"bus": "usb", "vid": int(dev.idVendor), "pid": int(dev.idProduct),
                    "serial": _serial(util, dev), "path": _node(dev),
                    "product": "", "manufacturer": "", "interface": 0})
    return out


class UsbSource(DeviceSource):
    """A skin's bulk IN ``endpoint`` on its vendor ``interface`` (PROTOCOL.md §3: interface 1,
    endpoint 0x82 on a composite HID + bulk skin; ``?interface=0&endpoint=0x81`` for a
    bulk-only one)."""

    scheme = "usb"
    framing = "stream"

    def __init__(self, vid: int = TEST_VID, pid: int = TEST_PID, serial: str | None = None, *,
                 interface: int = 1, endpoint: int = 0x82, chunk: int = 16384,
                 usb_core: Any = None, usb_util: Any = None, backend: Any = None,
                 **common: Any) -> None:
        self._core, self._util = _modules(usb_core, usb_util)
        self._backend = backend if backend is not None else usb_backend()
        self.interface, self.endpoint, self.chunk = interface, endpoint, chunk
        super().__init__(vid, pid, serial, **common)

    @classmethod
    def from_url(cls, url: SourceURL, **options: Any) -> UsbSource:
        url.check_keys({"serial", "interface", "endpoint", "reconnect"})
        vid, pid = url.vid_pid(TEST_VID, TEST_PID)
        kwargs: dict[str, Any] = {
            "serial": url.get("serial"), "interface": url.get_int("interface", 1),
            "endpoint": url.get_int("endpoint", 0x82),
            "reconnect": url.get_bool("reconnect", False),
        }
        kwargs.update(options)
        return cls(vid, pid, **kwargs)

    def _find(self) -> Any:
        try:
            found = list(self._core.find(find_all=True, backend=self._backend,
                                         idVendor=self.vid, idProduct=self.pid))
        except self._core.USBError as exc:
            raise translate(self._core, exc, self.name) from exc
        if self.serial is None:
            return found[0] if found else None
        unreadable = []
        for dev in found:
            serial = _serial(self._util, dev)
            if serial == self.serial:
                return dev
            if not serial:
                unreadable.append(_node(dev))
        if unreadable:  # reading a serial needs the device opened: no permission, no serial
            raise DevicePermissionError(
                f"cannot read the serial of {', '.join(unreadable)} to find {self.name}; "
                + UDEV_HINT
            )
        return None

    def _open(self, dev: Any) -> DeviceInfo:
        try:
            if dev.is_kernel_driver_active(self.interface):
                dev.detach_kernel_driver(self.interface)
            try:
                dev.get_active_configuration()
            except self._core.USBError:
                # unconfigured; setting it when configured would reset the HID interface
                dev.set_configuration()
            self._util.claim_interface(dev, self.interface)  # EBUSY: another process has it
            raw = dev.ctrl_transfer(_VENDOR_IN, REPORT_INFO, 0, self.interface, REPORT_INFO_BYTES)
            info = DeviceInfo.decode(bytes(raw))
            dev.ctrl_transfer(_VENDOR_OUT, 0x03, 0, self.interface, encode_command(Command.START))
        except self._core.USBError as exc:
            self._util.dispose_resources(dev)
            raise translate(self._core, exc, self.name, dev) from exc
        except ProtocolError as exc:
            self._util.dispose_resources(dev)
            raise SourceError(f"{self.name} did not answer DEVICE_INFO as protocol v1 requires: "
                              f"{exc}") from exc
        if self.serial is None:
            self.serial = info.serial or None
        self._dev = dev
        return info

    def _release(self, dev: Any) -> None:
        try:
            self._util.dispose_resources(dev)
        except self._core.USBError:
            pass

    def _read_raw(self, timeout: float | None) -> RawChunk:
        dev = self._handle()
        try:
            return bytes(dev.read(self.endpoint, self.chunk, self._poll_ms(timeout)))
        except self._core.USBTimeoutError:
            return b""
        except self._core.USBError as exc:
            err = translate(self._core, exc, self.name, dev)
            if isinstance(err, DeviceDisconnectedError):
                self._drop_handle()
            raise err from exc

    def command(self, command: Command, argument: int = 0) -> None:
        if self._dev is None:
            raise SourceError(f"{self.name}: not connected")
        try:
            self._dev.ctrl_transfer(_VENDOR_OUT, 0x03, 0, self.interface,
                                    encode_command(command, argument))
        except self._core.USBError as exc:
            raise translate(self._core, exc, self.name, self._dev) from exc

    def _close_raw(self) -> None:
        if self._dev is not None:
            try:
                self.command(Command.STOP)
            except SourceError:
                log.debug("%s: STOP not delivered (already gone)", self.name)
        self._drop_handle()
