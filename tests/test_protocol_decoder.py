"""The streaming decoder: sequence logic, resynchronisation, counters, sample formats, CRC."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tactedge.errors import ProtocolError
from tactedge.frame import FrameBatch
from tactedge.geometry import SensorGeometry
from tactedge.wire.crc import CRC32_CHECK, crc32, crc32_batch, crc32_bitwise
from tactedge.wire.decoder import (
    Command,
    Decoder,
    DeviceInfo,
    Flag,
    SampleFormat,
    Status,
    decode_status,
    encode_command,
    encode_report,
    encode_status,
    frame_bulk,
    frames_per_report,
    pack_samples,
    unpack_samples,
)

T = 16


def rep(seq: int, n: int = 2, boot: int = 7, t_us: int | None = None, flags: int = 0,
        fill: int | None = None) -> bytes:
    x = np.full((n, T), seq % 256 if fill is None else fill, np.uint8)
    return encode_report(seq, seq * 1333 if t_us is None else t_us, x, boot_id=boot,
                         period_us=1333, flags=flags, pad_to=64 if n <= 2 else None)


def test_crc_implementations_agree() -> None:
    assert crc32(b"123456789") == crc32_bitwise(b"123456789") == CRC32_CHECK
    rows = np.random.default_rng(0).integers(0, 256, (50, 37), np.uint8)
    assert crc32_batch(rows).tolist() == [crc32(r.tobytes()) for r in rows]
    with pytest.raises(ValueError):
        crc32_batch(np.zeros(3, np.uint8))


@pytest.mark.parametrize("fmt", list(SampleFormat))
@given(data=st.data())
def test_sample_packing_round_trips(fmt: SampleFormat, data: st.DataObject) -> None:
    top = {SampleFormat.U8: 255, SampleFormat.U12: 4095, SampleFormat.U16: 65535}[fmt]
    values = data.draw(st.lists(st.integers(0, top), min_size=1, max_size=40))
    x = np.array(values)
    assert unpack_samples(fmt, pack_samples(fmt, x), x.size).tolist() == values


def test_contiguous_stream_and_counters() -> None:
    dec = Decoder(T)
    b = dec.feed_reports([rep(0), rep(2), rep(4)], 1.5)
    assert b.seq.tolist() == list(range(6))
    assert b.t_device.tolist() == [i * 1333 for i in range(6)]
    assert not b.lost_before.any() and b.taxels.shape == (6, T) and b.taxels.dtype == np.uint8
    assert dec.counters.frames == 6 and dec.counters.reports == 3


def test_gap_is_counted_and_marked() -> None:
    dec = Decoder(T)
    b = dec.feed_reports([rep(0), rep(6)], 0.0)
    assert b.seq.tolist() == [0, 1, 6, 7] and b.lost_before.tolist() == [0, 0, 4, 0]
    assert dec.counters.lost == 4 and dec.counters.gaps == 1


def test_duplicates_and_late_frames_are_dropped_never_delivered_twice() -> None:
    dec = Decoder(T)
    b = dec.feed_reports([rep(0), rep(4), rep(4), rep(2), rep(0), rep(6)], 0.0)
    assert b.seq.tolist() == [0, 1, 4, 5, 6, 7]
    c = dec.counters
    assert (c.duplicates, c.late, c.lost) == (4, 2, 2)


def test_partially_overlapping_report_delivers_only_new_frames() -> None:
    dec = Decoder(T)
    b = dec.feed_reports([rep(0, n=3), rep(2, n=3)], 0.0)
    assert b.seq.tolist() == [0, 1, 2, 3, 4] and dec.counters.duplicates == 1


@pytest.mark.parametrize("how", ["boot_id", "restart", "boot_flag"])
def test_device_reset_is_detected(how: str) -> None:
    dec = Decoder(T)
    dec.feed_reports([rep(s) for s in range(0, 4000, 2)], 0.0)
    if how == "boot_id":
        after = rep(4, boot=8)
    elif how == "restart":
        after = rep(0)
    else:
        after = rep(3990, flags=Flag.BOOT)
    b = dec.feed_reports([after], 0.0)
    assert dec.counters.resets == 1 and b.lost_before[0] >= 1 and len(b) == 2


def test_sequence_and_time_wrap_around() -> None:
    dec = Decoder(T)
    top = (1 << 32) - 2
    b = dec.feed_reports(
        [rep(top, t_us=(1 << 32) - 1000), rep(0, t_us=1666), rep(2, t_us=4332)], 0.0
    )
    assert b.seq.tolist() == [top, top + 1, top + 2, top + 3, top + 4, top + 5]
    assert (np.diff(b.t_device) > 0).all() and dec.counters.lost == 0


def test_mark_gap_flags_the_next_frame_even_without_loss() -> None:
    dec = Decoder(T)
    dec.feed_reports([rep(0)], 0.0)
    dec.mark_gap()
    b = dec.feed_reports([rep(2)], 0.0)
    assert b.lost_before.tolist() == [1, 0] and dec.counters.lost == 0


def test_corrupt_and_foreign_reports_are_counted() -> None:
    dec = Decoder(T)
    bad = bytearray(rep(0))
    bad[25] ^= 0x10
    other = encode_report(0, 0, np.zeros((1, 9), np.uint8), boot_id=7, period_us=1)
    b = dec.feed_reports([bytes(bad), b"\x01\x01", other, rep(2)], 0.0)
    c = dec.counters
    assert (c.crc_errors, c.malformed, c.wrong_layout) == (1, 1, 1)
    assert b.seq.tolist() == [2, 3]


def test_flags_are_counted() -> None:
    dec = Decoder(T)
    dec.feed_reports([rep(0, flags=Flag.OVERRUN | Flag.SATURATED), rep(2, flags=Flag.SATURATED)],
                     0.0)
    assert (dec.counters.overruns, dec.counters.saturated) == (1, 2)


@given(st.lists(st.integers(1, 50), min_size=1, max_size=30), st.binary(max_size=30))
def test_bulk_decoding_is_independent_of_chunking(cuts: list[int], junk: bytes) -> None:
    stream = junk + b"".join(frame_bulk(rep(s)[:56]) for s in range(0, 20, 2))
    dec = Decoder(T)
    pos, seqs = 0, []
    for cut in cuts + [len(stream)]:
        seqs += dec.feed_stream(stream[pos : pos + cut], 0.0).seq.tolist()
        pos += cut
        if pos >= len(stream):
            break
    assert seqs == list(range(20))


def test_valid_frame_after_garbage_is_recovered_at_once() -> None:
    rng = np.random.default_rng(1)
    dec = Decoder(T)
    for s in range(0, 40, 2):
        junk = rng.integers(0, 256, int(rng.integers(0, 200)), np.uint8).tobytes()
        b = dec.feed_stream(junk + frame_bulk(rep(s)[:56]), 0.0)
        assert b.seq.tolist() == [s, s + 1]


@given(st.lists(st.binary(max_size=80), max_size=20))
def test_random_reports_never_raise(blobs: list[bytes]) -> None:
    dec = Decoder()
    dec.feed_reports(blobs, 0.0)
    dec.feed_stream(b"".join(blobs), 0.0)
    c = dec.counters
    assert c.frames == c.reports == 0  # random bytes never pass as frames
    assert c.malformed + c.crc_errors >= sum(1 for b in blobs)


def test_frames_per_report_for_full_speed_hid() -> None:
    assert frames_per_report(16, SampleFormat.U8) == 2
    assert frames_per_report(16, SampleFormat.U12) == 1
    assert frames_per_report(256, SampleFormat.U8) == 1


def test_device_info_command_and_status_round_trip() -> None:
    info = DeviceInfo("SKIN-0042", SensorGeometry(8, 6, 1000.0, 12), frames_per_report=1,
                      firmware=(1, 2, 3), boot_id=99, streaming=True, bulk=True)
    assert DeviceInfo.decode(info.encode()) == info
    broken = bytearray(info.encode())
    broken[5] ^= 1
    with pytest.raises(ProtocolError):
        DeviceInfo.decode(bytes(broken))
    with pytest.raises(ProtocolError):
        DeviceInfo.decode(b"\x02")
    wrong = bytearray(info.encode()[:-4])
    wrong[9] = int(SampleFormat.U16)  # 12-bit samples must travel as u12
    with pytest.raises(ProtocolError, match="smallest"):
        DeviceInfo.decode(bytes(wrong) + crc32(bytes(wrong)).to_bytes(4, "little"))
    assert len(encode_command(Command.SET_RATE, 750_000)) == 12
    assert decode_status(encode_status(Command.TARE, Status.OK, 5)) == (4, 0, 5)


@pytest.mark.parametrize("fmt, taxels", [(SampleFormat.U8, 16), (SampleFormat.U12, 9),
                                         (SampleFormat.U16, 4)])
@given(start=st.integers(0, 2**32 - 1), t0=st.integers(0, 2**32 - 1), k=st.integers(4, 20),
       n=st.integers(1, 3), flags=st.sampled_from([0, Flag.SATURATED, Flag.TARED]),
       bulk=st.booleans())
def test_vectorized_path_equals_the_careful_path(fmt: SampleFormat, taxels: int, start: int,
                                                 t0: int, k: int, n: int, flags: int,
                                                 bulk: bool) -> None:
    rng = np.random.default_rng(start)
    top = (256, 4096, 65536)[fmt]
    reps = [
        encode_report(start + i * n, t0 + i * n * 1000, rng.integers(0, top, (n, taxels)),
                      boot_id=5, period_us=1000, flags=flags, fmt=fmt)
        for i in range(k + 1)
    ]
    one, many = Decoder(taxels, fmt), Decoder(taxels, fmt)
    if bulk:
        wire = [frame_bulk(r) for r in reps]
        a = [one.feed_stream(w, 0.0) for w in wire]
        b = [many.feed_stream(wire[0], 0.0), many.feed_stream(b"".join(wire[1:]), 0.0)]
    else:
        a = [one.feed_reports([r], 0.0) for r in reps]
        b = [many.feed_reports(reps[:1], 0.0), many.feed_reports(reps[1:], 0.0)]  # fast path
    fa, fb = FrameBatch.concat(a), FrameBatch.concat(b)
    for field in ("seq", "t_device", "taxels", "lost_before"):
        assert np.array_equal(getattr(fa, field), getattr(fb, field)), field
    assert one.counters == many.counters


def test_a_repeated_boot_report_is_a_duplicate_not_another_reset() -> None:
    """§9.2: the first report of a boot (BOOT flag) sent twice is one boot, delivered once."""
    dec = Decoder(T)
    dec.feed_reports([rep(s) for s in range(0, 400, 2)], 0.0)
    boot = rep(0, boot=9, flags=Flag.BOOT)
    b = dec.feed_reports([boot, rep(2, boot=9), boot, rep(4, boot=9)], 0.0)
    c = dec.counters
    assert b.seq.tolist() == [0, 1, 2, 3, 4, 5] and b.lost_before.tolist() == [1, 0, 0, 0, 0, 0]
    assert (c.resets, c.duplicates, c.gaps) == (1, 2, 1)
    # in another call, and right after it: still the same boot
    dec2 = Decoder(T)
    assert len(dec2.feed_reports([boot], 0.0)) == 2
    assert len(dec2.feed_reports([boot], 0.0)) == 0 and dec2.counters.duplicates == 2
    # a BOOT report behind the stream that is not that report is a reboot, as before
    other = rep(0, boot=9, flags=Flag.BOOT, t_us=5)
    assert len(dec2.feed_reports([other], 0.0)) == 2 and dec2.counters.resets == 1
