"""The corners of PROTOCOL.md §9 and §7 that two honest implementations could read differently:
each is settled in the text and pinned here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fakes_hw import FakeClock, FakeHidBus, FakeSkin

from tactedge.data import Dataset, save_dataset
from tactedge.errors import ConfigError, ProtocolError, SourceError
from tactedge.frame import FrameBatch
from tactedge.geometry import SensorGeometry
from tactedge.sources._firmware import SimFirmware
from tactedge.sources.hid import HidSource
from tactedge.sources.replay import ReplaySource
from tactedge.wire.crc import crc32
from tactedge.wire.decoder import (
    RELEARN_AFTER,
    Decoder,
    DeviceInfo,
    Flag,
    SampleFormat,
    encode_report,
    frame_bulk,
)
from tactedge.wire.layouts import CRC, HEADER

T = 16
P = 1333
_U32 = 1 << 32


def rep(seq: int, n: int = 2, boot: int = 7, t_us: int | None = None, flags: int = 0,
        taxels: int = T, pad: bool = True) -> bytes:
    x = np.full((n, taxels), seq % 200, np.uint8)
    return encode_report(seq % _U32, (seq * P if t_us is None else t_us) % _U32, x, boot_id=boot,
                         period_us=P, flags=flags, pad_to=64 if pad else None)


def raw(report: bytes, **fields: int) -> bytes:
    """``report`` (unpadded) with header fields overwritten and its CRC made valid again."""
    names = ("report_id", "version", "flags", "format", "frame_count", "reserved", "taxels",
             "boot_id", "period_us", "seq", "t_us")
    head = dict(zip(names, HEADER.unpack_from(report), strict=True))
    head.update(fields)
    body = HEADER.pack(*head.values()) + report[HEADER.size : -CRC.size]
    return body + CRC.pack(crc32(body))


def feed(dec: Decoder, reports: list[bytes]) -> FrameBatch:
    batches = [dec.feed_reports([r], 0.0) for r in reports]
    return FrameBatch.concat([b for b in batches if len(b)] or batches[-1:])


# -- §9: sequence numbers, resets, time -------------------------------------------------------


@pytest.mark.parametrize("how", ["boot_id", "restart", "boot_flag"])
def test_a_reset_starts_a_new_stream_and_counts_nothing_as_lost(how: str) -> None:
    dec = Decoder(T)
    feed(dec, [rep(s) for s in range(0, 2000, 2)])
    after = {"boot_id": rep(100, boot=8), "restart": rep(0),
             "boot_flag": rep(1990, flags=Flag.BOOT)}[how]
    b = dec.feed_reports([after, rep({"boot_id": 102, "restart": 2, "boot_flag": 1992}[how],
                                      boot=8 if how == "boot_id" else 7)], 0.0)
    c = dec.counters
    # frames 0..99 of the new boot were never lost: they were delivered by the old one, or
    # were sampled before the host listened; a reset is a discontinuity (lost_before 1)
    assert (c.resets, c.lost, c.gaps) == (1, 0, 1)
    assert b.lost_before.tolist() == [1, 0, 0, 0] and len(b) == 4


def test_the_first_report_of_a_stream_loses_nothing() -> None:
    dec = Decoder(T)
    b = dec.feed_reports([rep(5000), rep(5002)], 0.0)
    assert b.seq.tolist() == [5000, 5001, 5002, 5003] and not b.lost_before.any()
    assert (dec.counters.lost, dec.counters.gaps, dec.counters.resets) == (0, 0, 0)


def test_sequence_numbers_unwrap_to_64_bits_past_2_32() -> None:
    dec = Decoder(T)
    jump = (1 << 31) - 1  # the largest forward distance: a gap, not a reset
    seqs = [10 + k * jump for k in range(5)]  # 10 .. 8.6e9: crosses 2^32 twice
    b = feed(dec, [rep(s) for s in seqs])
    assert b.seq[::2].tolist() == seqs and b.seq[-1] > 2 * _U32
    assert dec.counters.lost == sum(jump - 2 for _ in range(4)) and dec.counters.resets == 0
    # a distance of exactly 2^31 reads as -2^31: far behind, so a reset
    dec.feed_reports([rep(seqs[-1] + 2 + (1 << 31))], 0.0)
    assert dec.counters.resets == 1


@pytest.mark.parametrize("gap_us", [(1 << 31) + 5_000_000, 3 * (1 << 31), 2 * _U32 + 12345 * P])
def test_device_time_is_exact_over_a_gap_longer_than_2_31_us(gap_us: int) -> None:
    dec = Decoder(T)
    t0 = 3_000_000_000
    frames = gap_us // P
    first = [rep(0, t_us=t0), rep(2, t_us=t0 + 2 * P)]
    later = [rep(2 + frames + 2 * k, t_us=t0 + (2 + frames + 2 * k) * P) for k in range(6)]
    a = feed(dec, first + later[:1])
    b = dec.feed_reports(later[1:], 0.0)  # contiguous: the vectorized path
    t = np.concatenate([a.t_device, b.t_device])
    seq = np.concatenate([a.seq, b.seq])
    assert t.tolist() == (t0 + seq * P).tolist()


def test_late_and_duplicate_frames_count_frames_and_flags_count_delivered_reports() -> None:
    dec = Decoder(T)
    flagged = rep(0, n=3, flags=Flag.OVERRUN | Flag.SATURATED, pad=False)
    b = feed(dec, [flagged, rep(3, n=3, pad=False), flagged, rep(5, n=3, pad=False)])
    c = dec.counters
    # the repeated report adds 3 duplicate frames, the overlapping one 1 (and delivers 2)
    assert b.seq.tolist() == list(range(8)) and c.duplicates == 4
    assert (c.reports, c.overruns, c.saturated) == (4, 1, 1)  # flags of a repeat: not again


@pytest.mark.parametrize("field, value", [("boot_id", 0), ("period_us", 0)])
def test_boot_id_0_and_period_0_are_malformed(field: str, value: int) -> None:
    bad = raw(rep(0, pad=False), **{field: value})
    dec = Decoder(T)
    assert len(dec.feed_reports([bad], 0.0)) == 0 and dec.counters.malformed == 1
    assert len(dec.feed_stream(frame_bulk(bad), 0.0)) == 0 and dec.counters.malformed == 2
    with pytest.raises(ConfigError):
        encode_report(0, 0, np.zeros((1, T), np.uint8), boot_id=0 if field == "boot_id" else 1,
                      period_us=0 if field == "period_us" else 1)


# -- §8: DEVICE_INFO that no report could carry ----------------------------------------------


@pytest.mark.parametrize("geometry, fpr, boot, reason", [
    (SensorGeometry(4, 4), 0, 9, "frames per report"),
    (SensorGeometry(128, 128, 750.0, 8), 1, 9, "16384"),  # one frame is 16 408 bytes
    (SensorGeometry(16, 16, 750.0, 16), 255, 9, "16384"),  # 255 frames do not fit
    (SensorGeometry(4, 4, 10.0, 8), 1, 9, "period"),  # 100 000 µs does not fit a u16
    (SensorGeometry(4, 4), 2, 0, "boot_id"),
])
def test_device_info_that_no_report_could_carry_is_refused(geometry: SensorGeometry, fpr: int,
                                                          boot: int, reason: str) -> None:
    with pytest.raises(ConfigError, match=reason):
        DeviceInfo("S", geometry, frames_per_report=fpr, boot_id=boot)
    # the same bytes from a device: refused with the reason
    ok = DeviceInfo("S", SensorGeometry(4, 4), frames_per_report=2, boot_id=9).encode()
    body = bytearray(ok[:-4])
    body[2], body[3] = geometry.rows, geometry.cols
    body[4:8] = round(geometry.rate_hz * 1000).to_bytes(4, "little")
    body[8], body[9] = geometry.adc_bits, int(SampleFormat.for_bits(geometry.adc_bits))
    body[10], body[12:14] = fpr, boot.to_bytes(2, "little")
    with pytest.raises(ProtocolError, match=reason):
        DeviceInfo.decode(bytes(body) + CRC.pack(crc32(bytes(body))))


# -- §9 layout: pinned from DEVICE_INFO, or learned and re-learned -----------------------------


def test_an_unpinned_decoder_relearns_after_consistent_reports_of_another_layout() -> None:
    dec = Decoder()
    stray = dec.feed_reports([rep(0, n=1, taxels=9, boot=3)], 0.0)
    assert stray.taxels.shape == (1, 9)  # nothing told it otherwise: the first report teaches
    b = feed(dec, [rep(s) for s in range(0, 40, 2)])
    c = dec.counters
    # the stray report taught a 9-taxel layout; RELEARN_AFTER real reports undo it
    assert dec.taxels == T and (c.wrong_layout, c.relearns) == (RELEARN_AFTER - 1, 1)
    first = 2 * (RELEARN_AFTER - 1)
    assert b.seq.tolist() == list(range(first, 40)) and b.lost_before[0] == 1
    assert c.lost == 0 and c.resets == 0


def test_a_stray_report_mid_stream_is_dropped_and_the_streak_restarts() -> None:
    dec = Decoder()
    stray = [rep(0, n=1, taxels=9, boot=3)] * (RELEARN_AFTER - 1)
    reports = [rep(0), *stray, rep(2), *stray, rep(4)]
    b = feed(dec, reports)
    c = dec.counters
    assert b.seq.tolist() == list(range(6)) and dec.taxels == T
    assert (c.wrong_layout, c.relearns) == (2 * (RELEARN_AFTER - 1), 0)


def test_a_pinned_decoder_never_relearns() -> None:
    for dec in (Decoder(T, SampleFormat.U8),
                Decoder.for_device(DeviceInfo("S", SensorGeometry(4, 4), 2, boot_id=7))):
        b = feed(dec, [rep(0, n=1, taxels=9)] * (3 * RELEARN_AFTER) + [rep(0)])
        assert b.seq.tolist() == [0, 1] and dec.counters.wrong_layout == 3 * RELEARN_AFTER
        assert dec.counters.relearns == 0


def test_a_hid_source_pins_the_layout_from_device_info() -> None:
    clock = FakeClock()
    bus = FakeHidBus(clock)
    fw = SimFirmware(SensorGeometry(), lambda n: np.zeros((n, T), np.uint8), seed=1)
    skin = FakeSkin(fw.info())
    skin.reports.append(encode_report(0, 0, np.zeros((1, 9), np.uint8), boot_id=fw.boot_id,
                                      period_us=P, pad_to=64))
    skin.reports.extend(fw.next_report() for _ in range(20))
    bus.skins.append(skin)
    src = HidSource(hidapi=bus, clock=clock, sleep=clock.sleep)
    b = FrameBatch.concat([src.read(0.1) for _ in range(5)])
    assert b.seq.tolist() == list(range(40))
    assert (src.counters.wrong_layout, src.counters.relearns) == (1, 0)


# -- §7: what the bulk reader counts --------------------------------------------------------


def _bulk(seq: int, **fields: int) -> bytes:
    return frame_bulk(raw(rep(seq, pad=False), **fields) if fields else rep(seq, pad=False))


def test_every_bulk_byte_is_a_frame_byte_garbage_or_still_buffered() -> None:
    rng = np.random.default_rng(5)
    dec = Decoder(T)
    stream, framed, seq = bytearray(), 0, 0
    for _ in range(300):
        kind = rng.integers(6)
        if kind == 0:
            stream += rng.integers(0, 256, int(rng.integers(1, 40)), np.uint8).tobytes()
        elif kind == 1:  # a corrupt frame
            bad = bytearray(_bulk(seq))
            bad[int(rng.integers(6, len(bad)))] ^= 0x41
            stream += bad
            seq += 2
        elif kind == 2:  # a CRC-valid frame of another layout: a frame, not garbage
            w = frame_bulk(rep(seq, n=1, taxels=9, pad=False))
            stream += w
            framed += len(w)
        elif kind == 3:  # version 2: malformed, and its bytes are garbage
            stream += _bulk(seq, version=2)
        else:
            w = _bulk(seq)
            stream += w
            framed += len(w)
            seq += 2
    cuts = np.sort(rng.integers(0, len(stream), 60))
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        dec.feed_stream(bytes(stream[a:b]), 0.0)
    c = dec.counters
    assert framed + c.garbage_bytes + dec.buffered_bytes == len(stream)


def test_version_2_on_bulk_is_malformed_like_on_hid() -> None:
    v2 = raw(rep(0, pad=False), version=2)
    hid, bulk = Decoder(T), Decoder(T)
    hid.feed_reports([v2], 0.0)
    bulk.feed_stream(frame_bulk(v2) + _bulk(2), 0.0)
    assert hid.counters.malformed == bulk.counters.malformed == 1
    assert bulk.counters.garbage_bytes == len(frame_bulk(v2)) and bulk.counters.frames == 2


def test_a_false_sync_counts_as_garbage_only() -> None:
    dec = Decoder(T)
    # check words that match, lengths no report can have (< 24, > 16384): not frame starts
    junk = b"\xa5\x5a\xff\xff\x00\x00" + b"\xa5\x5a\x05\x00\xfa\xff" + bytes(20)
    b = dec.feed_stream(junk + _bulk(0), 0.0)
    c = dec.counters
    assert len(b) == 2 and (c.malformed, c.crc_errors, c.garbage_bytes) == (0, 0, len(junk))


def test_back_to_back_corrupt_frames_count_one_each_and_a_torn_frame_once() -> None:
    dec = Decoder(T)
    bad = [bytearray(_bulk(s)) for s in (0, 2)]
    for w in bad:
        w[30] ^= 1
    torn = _bulk(4)[:40]
    b = dec.feed_stream(bytes(bad[0]) + bytes(bad[1]) + torn + _bulk(6), 0.0)
    assert b.seq.tolist() == [6, 7] and dec.counters.crc_errors == 3


def test_nested_false_frames_are_counted_once_per_span_and_bounded() -> None:
    # adversarial: frame starts every 26 bytes, each a plausible header whose CRC fails and
    # whose 62-byte span covers the next two; a reader that counted every candidate would
    # report one corrupt frame per 26 bytes
    head = _bulk(0)[: 6 + HEADER.size]
    stream = head * 3000 + bytes(40)
    dec = Decoder(T)
    dec.feed_stream(stream, 0.0)
    c = dec.counters
    assert c.crc_errors + c.malformed <= len(stream) // 30
    assert c.crc_errors == 1000 and c.frames == 0


def test_a_skin_no_report_could_carry_is_refused_at_open_with_the_reason() -> None:
    good = SimFirmware(SensorGeometry(), lambda n: np.zeros((n, T), np.uint8), seed=1)
    body = bytearray(good.info().encode()[:-4])
    body[10] = 0  # frames per report 0
    bad = bytes(body) + CRC.pack(crc32(bytes(body)))

    class Info:  # what the skin answers to GET_REPORT(DEVICE_INFO)
        serial = "S"

        def encode(self) -> bytes:
            return bad

    clock = FakeClock()
    bus = FakeHidBus(clock)
    bus.skins.append(FakeSkin(Info()))  # type: ignore[arg-type]
    with pytest.raises(SourceError, match="no report could carry: frames per report"):
        HidSource(hidapi=bus, clock=clock, sleep=clock.sleep)
    # the emulator refuses what a real skin would be refused for, before any frame
    with pytest.raises(ConfigError, match="period"):
        SimFirmware(SensorGeometry(4, 4, 10.0, 8), lambda n: np.zeros((n, T), np.uint8))


def test_replaying_a_dataset_no_report_could_carry_is_refused_at_open(tmp_path: Path) -> None:
    slow = SensorGeometry(4, 4, 10.0, 8)  # a 100 000 µs period: no period_us holds it
    ds = Dataset(samples=np.zeros((2, 8, 4, 4), np.uint8), labels=np.zeros(2, np.int64),
                 class_names=("a",), geometry=slow)
    save_dataset(ds, tmp_path / "slow.tds")
    with pytest.raises(SourceError, match="cannot carry this dataset's frames: .*period"):
        ReplaySource(tmp_path / "slow.tds", speed=None)


def test_an_unpinned_bulk_decoder_never_mixes_layouts_in_one_call() -> None:
    """§9.6 on a bulk stream: frames of the current layout (the vectorized run at the start
    of the call), a garbage byte, then RELEARN_AFTER valid frames of another layout, all in
    one feed_stream call. The call's batch holds the old layout; the relearn waits for the
    next call, whose first report of the new layout starts the new stream."""
    from tactedge.wire.vectorized import FAST_MIN as _FAST_MIN

    dec = Decoder()
    dec.feed_stream(b"".join(_bulk(s) for s in range(0, 4, 2)), 0.0)  # the layout is learnt
    old = [_bulk(s) for s in range(4, 4 + 2 * (_FAST_MIN + 2), 2)]
    new = [frame_bulk(rep(100 + i, n=1, taxels=6, pad=False)) for i in range(RELEARN_AFTER)]
    b = dec.feed_stream(b"".join(old) + b"\x00" + b"".join(new), 0.0)
    c = dec.counters
    assert b.taxels.shape[1] == T and len(b) == 2 * len(old)
    assert (c.relearns, c.wrong_layout, c.garbage_bytes) == (0, RELEARN_AFTER, 1)
    after = dec.feed_stream(frame_bulk(rep(100 + RELEARN_AFTER, n=1, taxels=6, pad=False)),
                            0.0)
    assert after.taxels.shape == (1, 6) and after.lost_before[0] == 1
    assert (c.relearns, c.wrong_layout) == (1, RELEARN_AFTER)
    assert c.frames == 4 + 2 * len(old) + 1  # delivered frames, each counted once
