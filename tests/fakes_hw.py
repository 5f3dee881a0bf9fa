"""Fake hidapi (``hidraw``) and pyusb objects that behave like the real libraries at their API
boundary, and a fake clock, so the hid:// and usb:// sources are tested without hardware.

What the real libraries do, and these fakes copy:
- ``hidraw.device().open(vid, pid, serial)`` raises ``OSError('open failed')`` when nothing
  matches *and* when permission is denied (hidapi cannot tell them apart);
  ``read(n, timeout_ms)`` returns ``[]`` on timeout and raises ``OSError('read error')`` after
  an unplug; ``write`` and ``send_feature_report`` return -1 instead of raising;
  ``get_feature_report`` raises ``OSError`` on failure; methods on a closed device raise
  ``ValueError('not open')``.
- pyusb: ``usb.core.find`` returns ``None`` / an empty iterator when nothing matches; a bulk
  ``read`` raises ``usb.core.USBTimeoutError`` on timeout and ``usb.core.USBError`` with
  ``errno`` 19 (ENODEV) after an unplug; opening a device without permission raises
  ``USBError`` errno 13; a claimed interface raises errno 16 (EBUSY).
"""

from __future__ import annotations

import errno
from collections import deque
from typing import Any

from tactedge.wire.decoder import DeviceInfo


class FakeClock:
    """``time.monotonic`` and ``time.sleep`` in one: sleeping advances it instantly."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start
        self.slept = 0.0
        self.events: list[tuple[float, Any]] = []

    def __call__(self) -> float:
        return self.now

    def at(self, t: float, action: Any) -> None:
        """Run ``action()`` once the clock passes ``t`` (a replug, say)."""
        self.events.append((t, action))
        self.events.sort(key=lambda e: e[0])

    def sleep(self, dt: float) -> None:
        self.now += max(0.0, dt)
        self.slept += max(0.0, dt)
        while self.events and self.events[0][0] <= self.now:
            self.events.pop(0)[1]()


class FakeSkin:
    """A plugged-in skin on a fake bus: a queue of input reports plus its DEVICE_INFO."""

    def __init__(self, info: DeviceInfo, vid: int = 0x1209, pid: int = 0x0001,
                 path: bytes = b"/dev/hidraw7") -> None:
        self.info = info
        self.vid, self.pid, self.path = vid, pid, path
        self.reports: deque[bytes] = deque()
        self.plugged = True
        self.permission = True
        self.busy = False
        self.commands: list[bytes] = []
        self.opened = 0


class FakeHidBus:
    """Stands in for the ``hidraw`` module: ``enumerate()`` and ``device``."""

    def __init__(self, clock: FakeClock | None = None) -> None:
        self.skins: list[FakeSkin] = []
        self.clock = clock
        bus = self

        class device:  # noqa: N801 - the real class is lower-case too
            def __init__(self) -> None:
                self._skin: FakeSkin | None = None

            def open(self, vendor_id: int = 0, product_id: int = 0,
                     serial_number: str | None = None) -> None:
                for s in bus.skins:
                    if (s.plugged and s.vid == vendor_id and s.pid == product_id
                            and (serial_number is None or s.info.serial == serial_number)
                            and s.permission):
                        s.opened += 1
                        self._skin = s
                        return
                raise OSError("open failed")

            def open_path(self, path: bytes) -> None:
                for s in bus.skins:
                    if s.plugged and s.path == path and s.permission:
                        s.opened += 1
                        self._skin = s
                        return
                raise OSError("open failed")

            def _live(self) -> FakeSkin:
                if self._skin is None:
                    raise ValueError("not open")
                return self._skin

            def read(self, max_length: int, timeout_ms: int = 0) -> list[int]:
                s = self._live()
                if not s.plugged:
                    raise OSError("read error")
                if s.reports:
                    return list(s.reports.popleft()[:max_length])
                if bus.clock is not None and timeout_ms > 0:
                    bus.clock.sleep(timeout_ms / 1000.0)
                return []

            def write(self, buff: Any) -> int:
                s = self._live()
                if not s.plugged:
                    return -1
                s.commands.append(bytes(buff))
                return len(bytes(buff))

            def send_feature_report(self, buff: Any) -> int:
                return self.write(buff)

            def get_feature_report(self, report_num: int, max_length: int) -> list[int]:
                s = self._live()
                if not s.plugged or report_num != 0x02:
                    raise OSError("get_feature_report failed")
                return list(s.info.encode()[:max_length])

            def set_nonblocking(self, v: int) -> int:
                self._live()
                return 0

            def get_serial_number_string(self) -> str:
                return self._live().info.serial

            def close(self) -> None:
                self._skin = None

        self.device = device

    def enumerate(self, vendor_id: int = 0, product_id: int = 0) -> list[dict[str, Any]]:
        return [
            {"path": s.path, "vendor_id": s.vid, "product_id": s.pid,
             "serial_number": s.info.serial, "release_number": 0x0100,
             "manufacturer_string": "tactedge", "product_string": "tactile skin",
             "usage_page": 0xFF00, "usage": 1, "interface_number": 0}
            for s in self.skins
            if s.plugged and vendor_id in (0, s.vid) and product_id in (0, s.pid)
        ]


class USBError(OSError):
    def __init__(self, strerror: str, error_code: int | None = None,
                 errno_: int | None = None) -> None:
        super().__init__(errno_, strerror)
        self.backend_error_code = error_code


class USBTimeoutError(USBError):
    pass


class NoBackendError(ValueError):
    pass


class FakeUsbDevice:
    def __init__(self, skin: FakeSkin, bus: FakeUsbBus) -> None:
        self.skin = skin
        self._bus = bus
        self.idVendor, self.idProduct = skin.vid, skin.pid
        self.bus, self.address = 1, 7  # pyusb: bus number and device address
        self.stream = bytearray()  # what the bulk IN endpoint will deliver
        self.configured = False

    @property
    def serial_number(self) -> str:
        # pyusb opens the device to read string descriptors; without permission it raises
        if not self.skin.permission:
            raise ValueError("The device has no langid (permission issue, no string "
                             "descriptors supported or device error)")
        return self.skin.info.serial

    def _check(self) -> None:
        if not self.skin.plugged:
            raise USBError("No such device (it may have been disconnected)", -4, errno.ENODEV)
        if not self.skin.permission:
            raise USBError("Access denied (insufficient permissions)", -3, errno.EACCES)

    def is_kernel_driver_active(self, interface: int) -> bool:
        self._check()
        return False

    def detach_kernel_driver(self, interface: int) -> None:
        self._check()

    def get_active_configuration(self) -> object:
        self._check()
        if not self.configured:
            raise USBError("Configuration not set", -5, errno.ENOENT)
        return object()

    def set_configuration(self, configuration: int | None = None) -> None:
        self._check()
        self.configured = True

    def ctrl_transfer(self, bmRequestType: int, bRequest: int, wValue: int = 0,  # noqa: N803
                      wIndex: int = 0, data_or_wLength: Any = None,  # noqa: N803
                      timeout: int | None = None) -> Any:
        self._check()
        if bmRequestType & 0x80:
            if bRequest != 0x02:
                raise USBError("Pipe error", -9, errno.EPIPE)
            return bytearray(self.skin.info.encode())
        self.skin.commands.append(bytes(data_or_wLength))
        return len(bytes(data_or_wLength))

    def read(self, endpoint: int, size_or_buffer: int, timeout: int | None = None) -> Any:
        self._check()
        if not self.stream and self.skin.reports:
            self.stream += b"".join(self.skin.reports)
            self.skin.reports.clear()
        if not self.stream:
            if self._bus.clock is not None and timeout:
                self._bus.clock.sleep(timeout / 1000.0)
            raise USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
        chunk = bytes(self.stream[:size_or_buffer])
        del self.stream[:size_or_buffer]
        return bytearray(chunk)


class FakeUsbBus:
    """Stands in for ``usb.core`` (``find`` + the error classes) and ``usb.util``."""

    USBError = USBError
    USBTimeoutError = USBTimeoutError
    NoBackendError = NoBackendError

    def __init__(self, clock: FakeClock | None = None, backend: bool = True) -> None:
        self.skins: list[FakeSkin] = []
        self.clock = clock
        self.backend = backend
        self.devices: dict[int, FakeUsbDevice] = {}
        self.released: list[int] = []

    def find(self, find_all: bool = False, backend: Any = None, idVendor: int | None = None,  # noqa: N803
             idProduct: int | None = None, custom_match: Any = None, **kw: Any) -> Any:  # noqa: N803
        if not self.backend or backend is None:
            raise NoBackendError("No backend available")
        found = []
        for s in self.skins:
            if not s.plugged or (idVendor is not None and s.vid != idVendor):
                continue
            if idProduct is not None and s.pid != idProduct:
                continue
            dev = self.devices.setdefault(id(s), FakeUsbDevice(s, self))
            if dev.skin is not s or not s.plugged:
                continue
            if custom_match is not None and not custom_match(dev):
                continue
            found.append(dev)
        if find_all:
            return iter(found)
        return found[0] if found else None

    def replug(self, skin: FakeSkin) -> None:
        """A replugged device is a new pyusb object (new address), with an empty pipe."""
        self.devices.pop(id(skin), None)
        skin.plugged = True

    # usb.util
    def claim_interface(self, dev: Any, interface: int) -> None:
        dev._check()
        if dev.skin.busy:
            raise USBError("Resource busy", -6, errno.EBUSY)

    def dispose_resources(self, dev: Any) -> None:
        self.released.append(id(dev))

    def get_string(self, dev: Any, index: int) -> str:
        return str(dev.serial_number)
