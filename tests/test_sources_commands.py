"""The devices, view and record commands, and replay:// of what record wrote."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tactedge.cli import main
from tactedge.data import load_dataset
from tactedge.sources import open_sensor
from tactedge.sources.tecap import CaptureWriter, read_capture

SIM = "sim://?material=2&seed=4&speed=max"


def _fake_buses(monkeypatch: pytest.MonkeyPatch, hid: list[dict], usb: list[dict]) -> list:  # type: ignore[type-arg]
    """Replace both enumerations, so the test sees the same buses on every machine."""
    import tactedge.sources.hid as hid_mod
    import tactedge.sources.usb as usb_mod

    asked: list[tuple[str, int | None, int | None]] = []

    def fake(bus: str, found: list[dict]):  # type: ignore[no-untyped-def,type-arg]
        def enumerate_bus(  # type: ignore[no-untyped-def]
            vid: int | None = None, pid: int | None = None, **_: object
        ):
            asked.append((bus, vid, pid))
            return [dict(d) for d in found]
        return enumerate_bus

    monkeypatch.setattr(hid_mod, "enumerate_hid", fake("hid", hid))
    monkeypatch.setattr(usb_mod, "enumerate_usb", fake("usb", usb))
    return asked


def test_devices_with_no_skin_plugged_in(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    asked = _fake_buses(monkeypatch, hid=[], usb=[])
    assert main(["devices", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc == {"devices": [], "problems": []}
    assert asked == [("hid", 0x1209, 0x0001), ("usb", 0x1209, 0x0001)]
    assert main(["devices"]) == 0
    assert "no skins with VID:PID 1209:0001" in capsys.readouterr().out


def test_devices_lists_a_plugged_in_skin_with_its_url(
    monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    skin = {"bus": "hid", "vid": 0x1209, "pid": 0x0001, "serial": "SK-7", "path": "/dev/hidraw3",
            "product": "tactile skin", "manufacturer": "", "interface": 0}
    _fake_buses(monkeypatch, hid=[skin], usb=[])
    assert main(["devices", "--json"]) == 0
    (dev,) = json.loads(capsys.readouterr().out)["devices"]
    assert dev["url"] == "hid://1209:0001?serial=SK-7" and dev["path"] == "/dev/hidraw3"
    assert main(["devices", "--bus", "hid"]) == 0
    out = capsys.readouterr().out
    assert "hid://1209:0001?serial=SK-7" in out and "no skins" not in out


def test_devices_reports_a_bus_that_fails_and_goes_on(
    monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    import tactedge.sources.usb as usb_mod

    _fake_buses(monkeypatch, hid=[], usb=[])

    def broken(*_: object, **__: object) -> list:  # type: ignore[type-arg]
        raise OSError("libusb: access denied")

    monkeypatch.setattr(usb_mod, "enumerate_usb", broken)
    assert main(["devices", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["devices"] == []
    assert doc["problems"] == ["usb: enumeration failed: libusb: access denied"]


def test_view_once_draws_the_grid_and_counters(capsys) -> None:
    assert main(["view", SIM + "&rows=3&cols=5&faults=corrupt@0", "--once"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and len(lines[0].split()) >= 5
    assert "crc" in lines[-1] and "frames" in lines[-1]
    assert main(["view", SIM, "--frames", "100", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames"] >= 100


def test_record_writes_a_dataset_and_a_capture_that_replays(tmp_path: Path, capsys) -> None:
    out, cap = tmp_path / "felt.tds", tmp_path / "felt.tecap"
    args = ["record", SIM + "&faults=drop@700", "--seconds", "2", "--label", "felt",
            "--out", str(out), "--length", "200", "--capture", str(cap), "--json"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    ds = load_dataset(out)
    assert ds.class_names == ("felt",) and ds.samples.shape[1:] == (200, 4, 4)
    assert summary["windows"] == len(ds) >= 5 and summary["lost"] == 2
    assert (ds.labels == 0).all() and ds.meta["counters"]["lost"] == 2
    # no window spans the dropped report
    t = ds.provenance["t_device_us"]
    assert (np.diff(t) > 0).all()
    assert main(args) == 1  # exists: refuses without --force
    header, records = read_capture(cap)
    assert header["geometry"]["rows"] == 4 and sum(1 for _ in records) > 0
    with open_sensor(f"replay://{cap}?speed=max") as src:
        frames = sum(len(b) for b in src)
        assert src.exhausted and frames == summary["frames"] and src.counters.lost == 2
    with open_sensor(f"replay://{out}?speed=max") as src:
        batches = list(src)
        assert sum(map(len, batches)) == len(ds) * 200
        assert src.counters.gaps == len(ds) - 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["felt.tds", "felt.tecap"]


def test_replay_keeps_the_original_timing_on_a_fake_clock(tmp_path: Path) -> None:
    from fakes_hw import FakeClock

    from tactedge.geometry import SensorGeometry
    from tactedge.wire.decoder import encode_report

    cap = CaptureWriter(tmp_path / "t.tecap", SensorGeometry(), "reports")
    for k in range(5):  # one report every 0.5 s
        cap(100.0 + 0.5 * k, [encode_report(2 * k, 0, np.zeros((2, 16), np.uint8), boot_id=1,
                                            period_us=1333)])
    cap.commit()
    clock = FakeClock()
    with open_sensor(f"replay://{tmp_path / 't.tecap'}", clock=clock, sleep=clock.sleep) as src:
        arrivals = [(clock.now, len(b)) for b in src]
    assert [n for _, n in arrivals] == [2] * 5
    assert np.allclose(np.diff([t for t, _ in arrivals]), 0.5)


def test_capture_abort_leaves_nothing(tmp_path: Path) -> None:
    from tactedge.geometry import SensorGeometry

    cap = CaptureWriter(tmp_path / "x.tecap", SensorGeometry(), "reports")
    cap(0.0, [b"abc"])
    cap.abort()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("content", [b"", b"TECAP\x00\x01\n\x05\x00\x00\x00{bad"])
def test_replay_refuses_what_is_not_a_recording(tmp_path: Path, content: bytes) -> None:
    from tactedge.errors import TactedgeError

    bad = tmp_path / "bad.tecap"
    bad.write_bytes(content)
    with pytest.raises(TactedgeError):
        open_sensor(f"replay://{bad}")
    with pytest.raises(TactedgeError, match="no such file"):
        open_sensor(f"replay://{tmp_path / 'missing'}")


def test_record_keeps_what_it_had_when_the_skin_goes_away(tmp_path: Path, capsys) -> None:
    out, cap = tmp_path / "cut.tds", tmp_path / "cut.tecap"
    rc = main(["record", SIM + "&faults=unplug@1200", "--seconds", "10", "--label", "x",
               "--out", str(out), "--length", "500", "--capture", str(cap)])
    assert rc == 1 and "stopped early" in capsys.readouterr().err
    ds = load_dataset(out)
    assert len(ds) == 4 and ds.meta["interrupted"]  # 2400 frames before the unplug
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.tds", "cut.tecap"]
