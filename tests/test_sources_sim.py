"""sim://: the firmware emulator through the real decoder, with every fault kind."""

from __future__ import annotations

import numpy as np
import pytest
from fakes_hw import FakeClock

import tactedge as te
from tactedge.errors import ConfigError, DeviceDisconnectedError, SourceError
from tactedge.frame import FrameBatch
from tactedge.geometry import SensorGeometry
from tactedge.sources import SourceURL, open_sensor
from tactedge.sources.sim import FaultPlan, SimSource


def ramp(taxels: int = 16, top: int = 200):
    """A deterministic frame generator: frame k holds k mod top in every taxel."""
    state = {"k": 0}

    def gen(n: int) -> np.ndarray:
        k = state["k"] + np.arange(n)
        state["k"] += n
        return np.repeat((k % top)[:, None], taxels, axis=1).astype(np.uint8)

    return gen


def sim(faults: str = "", clock: FakeClock | None = None, **kw) -> SimSource:
    clock = clock or FakeClock()
    kw.setdefault("speed", None)
    return SimSource(generator=ramp(), faults=faults, clock=clock, sleep=clock.sleep, **kw)


def take(src, frames: int) -> FrameBatch:
    got, n = [], 0
    while n < frames:
        b = src.read(1.0)
        got.append(b)
        n += len(b)
    return FrameBatch.concat(got)


def test_clean_stream_is_contiguous_with_real_protocol_bytes() -> None:
    with sim() as s:
        b = take(s, 200)
        assert b.seq.tolist() == list(range(len(b)))
        assert (np.diff(b.t_device) > 0).all() and not b.lost_before.any()
        assert (b.taxels[:, 0] == b.seq % 200).all()
        assert s.counters.reports == len(b) // 2 and s.counters.corrupt == 0


@pytest.mark.parametrize("kind, check", [
    ("drop", lambda c: c.lost == 2 and c.gaps == 1),
    ("corrupt", lambda c: c.corrupt == 1 and c.lost == 2),
    ("dup", lambda c: c.duplicates == 2 and c.lost == 0),
    ("reorder", lambda c: c.late == 2 and c.lost == 2),
    ("saturate", lambda c: c.saturated >= 25 and c.lost == 0),
    ("reset", lambda c: c.resets == 1 and c.gaps == 1),
])
def test_each_fault_is_seen_and_counted(kind: str, check) -> None:
    with sim(f"{kind}@10") as s:
        b = take(s, 200)
        c = s.counters
        assert check(c), c
        if kind == "saturate":
            assert (b.taxels == 255).any()
        if kind in ("drop", "corrupt", "reset"):
            assert b.lost_before.sum() >= 1


@pytest.mark.parametrize("framing", ["hid", "bulk"])
def test_a_duplicated_boot_report_is_one_reset_and_its_frames_come_once(framing: str) -> None:
    with sim("reset@10,dup@10,reset@40,dup@40", framing=framing) as s:
        b = take(s, 200)
        c, inj = s.counters, s.injected
        assert (inj.resets, inj.duplicated) == (2, 2)
        assert (c.resets, c.duplicates) == (2, 4), c
        assert c.frames == len(b) and int(b.lost_before.astype(bool).sum()) == 2
        boots = np.split(b.seq, np.flatnonzero(b.lost_before))
        assert all((np.diff(part) == 1).all() for part in boots)  # nothing twice


def test_garbage_on_the_bulk_wire_is_skipped_without_loss() -> None:
    with sim("garbage:0.3,corrupt@5", framing="bulk") as s:
        b = take(s, 300)
        c = s.counters
        assert c.garbage_bytes > 0 and c.lost == 2 and c.resets == 0
        assert np.all(np.diff(b.seq) >= 1)


def test_every_frame_is_accounted_under_random_faults() -> None:
    with sim("drop:0.05,corrupt:0.05,dup:0.05,reorder:0.05,saturate:0.01", seed=3) as s:
        b = take(s, 3000)
        c = s.counters
        # nothing delivered twice, in order, and delivered + lost covers every sequence number
        assert (np.diff(b.seq) > 0).all()
        assert c.frames + c.lost == int(b.seq[-1]) + 1
        assert c.corrupt > 0 and c.duplicates > 0 and c.late > 0


def test_unplug_without_reconnect_raises() -> None:
    with sim("unplug@5") as s, pytest.raises(DeviceDisconnectedError, match="reconnect=True"):
        take(s, 100)


def test_replug_resumes_within_a_second_with_the_gap_and_no_repeat() -> None:
    clock = FakeClock()
    with sim("unplug@20", clock=clock, speed=1.0, downtime=3.0, reconnect=True) as s:
        batches: list[FrameBatch] = []
        while s.counters.reconnects == 0 or sum(len(b) for b in batches) < 60:
            batches.append(s.read(0.5))
        every = FrameBatch.concat(batches)
        gap = int(np.flatnonzero(every.lost_before)[0])
        before, after = every.seq[:gap], every.seq[gap:]
        back_at = s._up_at  # when the emulated device returned
        assert 0.0 <= every.t_host[gap] - back_at <= 1.0  # fake clock: event order, not wall time
        assert every.t_host[gap - 1] < s._up_at - s.downtime  # the gap spans the unplug
        assert np.count_nonzero(every.lost_before) == 1
        c = s.counters
        assert (c.disconnects, c.reconnects, c.resets) == (1, 1, 1)
        # frames up to the unplug, then the rebooted device from seq 0: nothing twice
        assert before.tolist() == list(range(40)) and after.tolist() == list(range(len(after)))
        assert len(every) == c.frames


def test_reconnect_timeout_gives_up() -> None:
    with sim("unplug@3", downtime=60.0, reconnect=True, reconnect_timeout=5.0) as s:
        with pytest.raises(DeviceDisconnectedError, match="did not come back"):
            for _ in range(100):
                s.read(1.0)


def test_real_time_pacing_and_overrun_on_a_fake_clock() -> None:
    clock = FakeClock()
    with sim(clock=clock, speed=1.0) as s:
        assert len(s.read(0.001)) == 0  # nothing due yet: timeout gives an empty batch
        clock.now += 0.1
        assert 70 <= len(s.read(0.0)) <= 76  # 750 Hz for 0.1 s
        clock.now += 5.0  # the reader stalled: the emulated device buffer overflows
        b = s.read(0.0)
        c = s.counters
        # 256 reports of backlog are kept, the rest were dropped, flagged and accounted
        assert len(b) == 512 and c.overruns == 1 and c.lost == (3825 - 74) // 2 * 2 - 512
        assert b.lost_before.sum() == c.lost and c.timeouts == 1


@pytest.mark.parametrize("rows, cols, bits, dtype", [(3, 5, 8, np.uint8), (8, 8, 12, np.uint16),
                                                      (2, 2, 16, np.uint16)])
def test_other_geometries(rows: int, cols: int, bits: int, dtype) -> None:
    g = SensorGeometry(rows, cols, 500.0, bits)
    gen = np.random.default_rng(0)

    def frames(n: int) -> np.ndarray:
        return gen.integers(0, 1 << bits, (n, rows * cols))

    clock = FakeClock()
    with SimSource(geometry=g, generator=frames, speed=None, clock=clock, sleep=clock.sleep,
                   faults="corrupt@2") as s:
        b = take(s, 20)
        assert b.taxels.shape[1] == rows * cols and b.taxels.dtype == dtype
        assert s.geometry == g and s.counters.corrupt == 1
        assert int(b.taxels.max()) < (1 << bits)


def test_open_sensor_url_with_the_synthetic_skin() -> None:
    with te.open_sensor("sim://?material=3&seed=1&speed=max&rows=3&cols=3") as s:
        b = s.read(1.0)
        assert len(b) > 0 and b.taxels.shape[1] == 9 and s.geometry.rows == 3
        assert repr(s).startswith("<SimSource 3x3")
    with pytest.raises(SourceError, match="closed"):
        s.read(0.0)


def test_iteration_and_options_override_the_url() -> None:
    clock = FakeClock()
    src = open_sensor("sim://?speed=1.0", generator=ramp(), speed=None, clock=clock,
                      sleep=clock.sleep)
    n = 0
    for batch in src:
        n += len(batch)
        if n > 100:
            src.close()
    assert n > 100 and src.closed


@pytest.mark.parametrize("url, match", [
    ("sim://?bogus=1", "does not know bogus"),
    ("sim://?faults=melt:0.1", "KIND"),
    ("sim://?faults=drop:2", "bad number"),
    ("sim://?speed=-1", "speed"),
    ("sim://?rows=0", "1×1"),
    ("nosuch://x", "no source for nosuch"),
    ("just-a-path", "not a source URL"),
    ("sim://?seed=1&seed=2", "twice"),
])
def test_bad_urls_are_refused_clearly(url: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        open_sensor(url, generator=ramp())


def test_url_parsing() -> None:
    u = SourceURL.parse("hid://1209:0001?serial=AB%2012")
    assert (u.scheme, u.target, u.get("serial")) == ("hid", "1209:0001", "AB 12")
    assert u.vid_pid(0, 0) == (0x1209, 0x0001)
    assert SourceURL.parse("replay:///tmp/a b.tecap?speed=max").target == "/tmp/a b.tecap"
    assert SourceURL.parse("replay://x?speed=max").get_speed() is None
    with pytest.raises(ConfigError):
        SourceURL.parse("hid://12:zz").vid_pid(0, 0)
    assert not FaultPlan.parse("") and FaultPlan.parse("drop:0.5,reset@3,reset@9").at["reset"] == {
        3, 9}


def test_backends_are_imported_lazily_and_entry_points_add_schemes(monkeypatch) -> None:
    import subprocess
    import sys
    from types import SimpleNamespace

    code = ("import sys, tactedge as te\n"
            "s = te.open_sensor('sim://?speed=max'); s.read(1.0); s.close()\n"
            "print(sorted(m for m in ('hid', 'hidraw', 'usb', 'tactedge.sources.hid',"
            " 'tactedge.sources.usb') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"

    import tactedge.sources as sources

    ep = SimpleNamespace(name="fake", value="tactedge.sources.sim:SimSource")
    monkeypatch.setattr(sources, "entry_points", lambda group: [ep] if group else [])
    with open_sensor("fake://?speed=max", generator=ramp()) as s:
        assert len(s.read(1.0)) > 0
    bad = SimpleNamespace(name="bad", value="tactedge.frame:FrameBatch")
    monkeypatch.setattr(sources, "entry_points", lambda group: [bad])
    with pytest.raises(ConfigError, match="not a FrameSource"):
        open_sensor("bad://")


@pytest.mark.parametrize("framing, extra", [("hid", ""), ("bulk", ",garbage:0.02")])
def test_injected_counters_account_for_every_numbered_frame(framing: str, extra: str) -> None:
    """sim.frames = decoded + dropped + corrupted + overflow, under the soak's fault mix.

    With ``dup`` (a duplicated first report of a boot is a duplicate, not one more
    reboot); not with ``reorder``, whose late report the decoder may, after an
    overflow, take for a restart."""
    faults = "drop:0.02,corrupt:0.02,dup:0.02,reset:0.005,unplug:0.004,saturate:0.01" + extra
    clock = FakeClock()
    with sim(faults, clock=clock, speed=1.0, downtime=0.2, reconnect=True, seed=3,
             framing=framing) as s:
        delivered = reads = 0
        while s.injected.reports < 6000:
            delivered += len(s.read(0.5))
            reads += 1
            if reads % 500 == 0:
                clock.now += 1.0  # the reader stalls: the device buffer overflows
        c, inj = s.counters, s.injected
        assert min(inj.dropped, inj.corrupted, inj.resets, inj.unplugs, inj.overflow_frames) > 0
        assert delivered == c.frames
        if framing == "hid":  # on a bulk stream a corrupt frame may resync as garbage bytes
            assert c.crc_errors + c.malformed == inj.corrupted
        assert inj.frames == (c.frames + inj.dropped_frames + inj.corrupted_frames
                              + inj.overflow_frames)
        assert inj.reports * s.firmware.fpr + inj.overflow_frames == inj.frames


def test_a_corrupted_report_always_differs_from_what_was_sent() -> None:
    """Two flips of one byte can cancel (about 1 report in 40,000 with 1-3 independent
    flips); the report then arrived intact though counted corrupt, and `injected` no
    longer matched the decoder's counts. The draws of that case, forced: two flips, both
    of byte 5 with 0x41."""

    class Draws:
        def __init__(self, values: list[int]) -> None:
            self.values = values

        def integers(self, *args: int) -> int:
            return self.values.pop(0)

    with sim("corrupt:1.0") as src:
        report = src.firmware.next_report()
        src._rng = Draws([2, 5, 0x41, 5, 0x41])  # type: ignore[assignment]
        assert src._corrupt(report) != report
        src._rng = Draws([3, 5, 0x41, 5, 0x41, 5, 0x00 + 1])  # type: ignore[assignment]
        assert src._corrupt(report) != report
        src._rng = np.random.default_rng(4)  # and any draws at all
        assert all(src._corrupt(report) != report for _ in range(5000))


@pytest.mark.slow
def test_the_books_balance_exactly_under_heavy_corruption() -> None:
    with sim("corrupt:0.3", seed=11) as src:
        while src.injected.reports < 40_000:
            src.read(1.0)
        c, inj = src.counters, src.injected
        assert c.crc_errors + c.malformed == inj.corrupted  # each one refused, none intact
        assert inj.frames == (c.frames + inj.dropped_frames + inj.corrupted_frames
                              + inj.overflow_frames)
