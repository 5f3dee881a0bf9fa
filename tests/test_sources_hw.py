"""hid:// and usb:// against fake hidapi / pyusb objects that fail the way the real ones do."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fakes_hw import FakeClock, FakeHidBus, FakeSkin, FakeUsbBus

from tactedge.errors import (
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceNotFoundError,
    DevicePermissionError,
    MissingDependencyError,
    SourceError,
)
from tactedge.frame import FrameBatch
from tactedge.geometry import SensorGeometry
from tactedge.sources import open_sensor
from tactedge.sources._firmware import SimFirmware
from tactedge.sources._os import holders
from tactedge.sources.hid import HidSource, enumerate_hid
from tactedge.sources.usb import UsbSource, enumerate_usb, usb_backend
from tactedge.wire.decoder import Command, encode_command

G = SensorGeometry()


def firmware(framing: str = "hid", seed: int = 0, serial: str = "SKIN-A") -> SimFirmware:
    k = {"n": 0}

    def gen(n: int) -> np.ndarray:
        v = (k["n"] + np.arange(n)) % 250
        k["n"] += n
        return np.repeat(v[:, None], 16, axis=1)

    return SimFirmware(G, gen, seed=seed, serial=serial, framing=framing)  # type: ignore[arg-type]


def plugged(fw: SimFirmware, reports: int = 20, path: bytes = b"/dev/hidraw7") -> FakeSkin:
    skin = FakeSkin(fw.info(), path=path)
    skin.reports.extend(fw.next_report() for _ in range(reports))
    return skin


def hid_source(bus: FakeHidBus, clock: FakeClock, **kw) -> HidSource:
    return HidSource(hidapi=bus, clock=clock, sleep=clock.sleep, **kw)


def drain(src, frames: int, timeout: float = 0.2, tries: int = 200) -> FrameBatch:
    got = [src.read(timeout) for _ in range(tries) if True]
    return FrameBatch.concat([b for b in got if len(b)][: max(1, frames)])


# -- hid:// ------------------------------------------------------------------------------


def test_hid_streams_real_reports_and_sends_start_and_stop() -> None:
    clock = FakeClock()
    bus = FakeHidBus(clock)
    fw = firmware()
    skin = plugged(fw)
    bus.skins.append(skin)
    src = hid_source(bus, clock)
    assert src.geometry == G and src.serial == "SKIN-A"
    assert skin.commands == [encode_command(Command.START)]
    b = src.read(0.1)
    assert b.seq.tolist() == list(range(40)) and not b.lost_before.any()
    assert len(src.read(0.1)) == 0 and src.counters.timeouts == 1  # hidapi read gave []
    src.command(Command.TARE)
    src.close()
    assert skin.commands[-1] == encode_command(Command.STOP) and src.closed


def test_hid_url_and_serial_selection() -> None:
    clock = FakeClock()
    bus = FakeHidBus(clock)
    bus.skins += [plugged(firmware(serial="A"), 2, b"/dev/hidraw1"),
                  plugged(firmware(serial="B"), 3, b"/dev/hidraw2")]
    with open_sensor("hid://1209:0001?serial=B", hidapi=bus, clock=clock,
                     sleep=clock.sleep) as src:
        assert isinstance(src, HidSource) and src.serial == "B" and len(src.read(0.1)) == 6
    assert [d["serial"] for d in enumerate_hid(hidapi=bus)] == ["A", "B"]
    assert enumerate_hid(0x1234, None, hidapi=bus) == []


def test_hid_unplug_is_reported_and_write_failure_does_not_raise() -> None:
    clock = FakeClock()
    bus = FakeHidBus(clock)
    skin = plugged(firmware())
    bus.skins.append(skin)
    src = hid_source(bus, clock)
    src.read(0.1)
    skin.plugged = False  # read now raises OSError, write returns -1
    with pytest.raises(DeviceDisconnectedError):
        src.read(0.1)
    with pytest.raises(SourceError, match="could not send TARE"):
        src.command(Command.TARE)
    src.close()  # STOP cannot be delivered: logged, not raised


def test_hid_reconnects_after_replug_and_accounts_the_gap() -> None:
    clock = FakeClock()
    bus = FakeHidBus(clock)
    fw = firmware()
    skin = plugged(fw, 5)
    bus.skins.append(skin)
    src = hid_source(bus, clock, reconnect=True)
    first = src.read(0.1)
    skin.plugged = False
    back = clock.now + 2.0

    def replug() -> None:
        fw.boot()  # bus power returns: the firmware boots again
        skin.info = fw.info()
        skin.reports.extend(fw.next_report() for _ in range(5))
        skin.plugged = True

    clock.at(back, replug)
    got: list[FrameBatch] = []
    while not got:
        b = src.read(0.5)
        if len(b):
            got.append(b)
    after = got[0]
    assert 0.0 <= after.t_host[0] - back <= 1.0
    assert after.lost_before[0] >= 1 and after.seq.tolist() == list(range(10))
    c = src.counters
    assert (c.disconnects, c.reconnects, c.resets, c.frames) == (1, 1, 1, len(first) + 10)
    assert skin.opened == 2


def test_a_source_closed_while_it_waits_for_a_replug_stops_and_never_restarts() -> None:
    # The daemon closes the source from its signal handler while the reader thread is in
    # the reconnect wait: read() must return, without reopening the skin or sending START.
    clock = FakeClock()
    bus = FakeHidBus(clock)
    fw = firmware()
    skin = plugged(fw, 5)
    bus.skins.append(skin)
    src = hid_source(bus, clock, reconnect=True)
    src.read(0.1)
    skin.plugged = False

    def close_then_replug() -> None:
        src.close()
        skin.plugged = True
        skin.reports.extend(fw.next_report() for _ in range(5))

    clock.at(clock.now + 0.2, close_then_replug)
    assert len(src.read(None)) == 0  # returns instead of waiting (or reconnecting) forever
    assert src.closed and skin.opened == 1
    assert skin.commands.count(encode_command(Command.START)) == 1
    assert src.counters.reconnects == 0
    with pytest.raises(SourceError, match="closed"):
        src.read(0.1)


def test_a_close_during_a_reconnect_releases_what_it_reopened() -> None:
    clock = FakeClock()
    bus = FakeHidBus(clock)
    skin = plugged(firmware(), 5)
    bus.skins.append(skin)
    src = hid_source(bus, clock, reconnect=True)
    src.read(0.1)
    skin.plugged = False
    with pytest.raises(DeviceDisconnectedError):
        src._read_raw(0.1)
    src._on_disconnect()
    skin.plugged = True
    reopen = src._reconnect

    def reconnect_racing_a_close() -> bool:
        src.close()  # another thread closes (nothing open yet) while the skin is reopened
        return reopen()

    src._reconnect = reconnect_racing_a_close  # type: ignore[method-assign]
    assert len(src.read(0.5)) == 0
    assert skin.commands[-1] == encode_command(Command.STOP)  # the reopened skin is stopped
    assert src._dev is None and src.counters.reconnects == 0


def test_hid_not_found_permission_and_busy(tmp_path: Path, monkeypatch) -> None:
    clock = FakeClock()
    bus = FakeHidBus(clock)
    with pytest.raises(DeviceNotFoundError, match="tactedge devices"):
        hid_source(bus, clock)
    node = tmp_path / "hidraw3"
    node.write_bytes(b"")
    skin = plugged(firmware(), 1, str(node).encode())
    skin.permission = False  # hidapi: OSError("open failed"), nothing more
    bus.skins.append(skin)
    monkeypatch.setattr("tactedge.sources.hid.os.access", lambda p, m: False)
    with pytest.raises(DevicePermissionError, match="udev"):
        hid_source(bus, clock)
    monkeypatch.undo()
    holder = subprocess.Popen(
        [sys.executable, "-c", f"f = open({str(node)!r}); import time; time.sleep(30)"]
    )
    try:
        for _ in range(100):  # wait until the child really holds the node
            if holders(node):
                break
            time.sleep(0.05)
        with pytest.raises(DeviceBusyError, match=str(holder.pid)):
            hid_source(bus, clock)
    finally:
        holder.kill()
        holder.wait()


def test_hid_device_that_does_not_speak_the_protocol(monkeypatch) -> None:
    clock = FakeClock()
    bus = FakeHidBus(clock)
    skin = plugged(firmware(), 1)
    bus.skins.append(skin)
    monkeypatch.setattr(type(skin.info), "encode", lambda self: b"\x02" + bytes(40))
    with pytest.raises(SourceError, match="DEVICE_INFO"):
        hid_source(bus, clock)


def test_missing_hidapi_names_the_extra(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "hidraw", None)
    monkeypatch.setitem(sys.modules, "hid", None)
    with pytest.raises(MissingDependencyError, match=r"tactedge\[hid\]"):
        HidSource()


# -- usb:// ------------------------------------------------------------------------------


def usb_source(bus: FakeUsbBus, clock: FakeClock, **kw) -> UsbSource:
    return UsbSource(usb_core=bus, usb_util=bus, backend=object(), clock=clock,
                     sleep=clock.sleep, chunk=100, **kw)


def test_usb_bulk_stream_in_ragged_chunks() -> None:
    clock = FakeClock()
    bus = FakeUsbBus(clock)
    skin = plugged(firmware("bulk"), 30)
    bus.skins.append(skin)
    src = usb_source(bus, clock)
    assert skin.commands == [encode_command(Command.START)] and src.serial == "SKIN-A"
    got = []
    for _ in range(40):
        got.append(src.read(0.1))
    b = FrameBatch.concat(got)
    assert b.seq.tolist() == list(range(60)) and src.counters.corrupt == 0
    assert src.counters.timeouts > 0  # USBTimeoutError became empty batches
    src.close()
    assert skin.commands[-1] == encode_command(Command.STOP)


def test_usb_unplug_replug_and_errors() -> None:
    clock = FakeClock()
    bus = FakeUsbBus(clock)
    fw = firmware("bulk")
    skin = plugged(fw, 4)
    bus.skins.append(skin)
    src = usb_source(bus, clock, reconnect=True)
    src.read(0.1)
    skin.plugged = False  # USBError errno 19

    def replug() -> None:
        fw.boot()
        skin.info = fw.info()
        skin.reports.extend(fw.next_report() for _ in range(4))
        bus.replug(skin)

    back = clock.now + 1.5
    clock.at(back, replug)
    after = None
    while after is None:
        b = src.read(0.5)
        if len(b):
            after = b
    assert 0.0 <= after.t_host[0] - back <= 1.0 and after.lost_before[0] >= 1
    assert src.counters.reconnects == 1 and src.counters.resets == 1
    src.close()

    skin.permission = False
    with pytest.raises(DevicePermissionError, match="udev"):
        usb_source(bus, clock)
    with pytest.raises(DevicePermissionError, match="cannot read the serial"):
        usb_source(bus, clock, serial="SKIN-A")
    skin.permission, skin.busy = True, True
    with pytest.raises(DeviceBusyError, match="/dev/bus/usb/001/007"):
        usb_source(bus, clock)
    skin.plugged = False
    with pytest.raises(DeviceNotFoundError):
        usb_source(bus, clock)


def test_usb_without_reconnect_raises_on_unplug() -> None:
    clock = FakeClock()
    bus = FakeUsbBus(clock)
    skin = plugged(firmware("bulk"), 2)
    bus.skins.append(skin)
    src = usb_source(bus, clock)
    skin.plugged = False
    with pytest.raises(DeviceDisconnectedError):
        src.read(0.1)
    assert [d["serial"] for d in enumerate_usb(usb_core=bus, usb_util=bus, backend=1)] == []


def test_real_pyusb_gets_a_backend_from_libusb_package() -> None:
    pytest.importorskip("usb")
    pytest.importorskip("libusb_package")
    assert usb_backend() is not None
    assert isinstance(enumerate_usb(), list)  # finds no skin here, but must not raise
