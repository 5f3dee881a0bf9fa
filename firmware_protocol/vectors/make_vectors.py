"""Write the golden vectors of wire protocol v1 (run from the repository root).

    python firmware_protocol/vectors/make_vectors.py

Every vector is one binary file plus an entry in ``index.json`` (for Python)
and a line in ``index.txt`` (for the C test, which has no JSON parser). A test
regenerates them and fails if the committed files differ, so the Python
encoder, the decoder and ``tactile_frame.h`` stay on the same bytes.

The expected counters and frames are written here from PROTOCOL.md's rules,
never taken from a decoder's output. ``hid_stream`` vectors (a sequence of
reports, each after a u16 length) pin the stream rules of §9; they are in
``index.json`` only, since the C header keeps no stream state.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from tactedge.geometry import SensorGeometry
from tactedge.wire.crc import crc32
from tactedge.wire.decoder import (
    HID_REPORT_BYTES,
    Command,
    DeviceInfo,
    Flag,
    SampleFormat,
    Status,
    encode_command,
    encode_report,
    encode_status,
    frame_bulk,
    report_size,
)
from tactedge.wire.layouts import CRC, HEADER

HERE = Path(__file__).resolve().parent
COUNTERS = ("reports", "frames", "crc_errors", "malformed", "wrong_layout", "relearns", "lost",
            "gaps", "duplicates", "late", "resets", "overruns", "saturated", "garbage_bytes")
_FIELDS = ("report_id", "version", "flags", "format", "frame_count", "reserved", "taxels",
           "boot_id", "period_us", "seq", "t_us")


def _counters(**nonzero: int) -> dict[str, int]:
    return {k: nonzero.pop(k, 0) for k in COUNTERS} | nonzero


def _with(report: bytes, **fields: int) -> bytes:
    """An unpadded report with header fields overwritten and a CRC that holds again (so the
    field is the only fault)."""
    head = dict(zip(_FIELDS, HEADER.unpack_from(report), strict=True)) | fields
    body = HEADER.pack(*head.values()) + report[HEADER.size : -CRC.size]
    return body + CRC.pack(crc32(body))


TOP = {SampleFormat.U8: 255, SampleFormat.U12: 4095, SampleFormat.U16: 65535}


def _frames(rng: np.random.Generator, n: int, t: int, fmt: SampleFormat,
            extremes: bool = True) -> np.ndarray:
    top = TOP[fmt]
    x = rng.integers(0, top + 1 if extremes else top, (n, t))
    if extremes:  # the format's extremes in most vectors
        x[0, 0] = top
        x[-1, -1] = 0
    return x


def _saturated(x: np.ndarray, fmt: SampleFormat) -> int:
    """PROTOCOL.md §6: SATURATED is set exactly when a sample sits at 2^adc_bits - 1. Every
    vector uses the full width of its format (adc_bits 8, 12, 16), so that is the format's
    maximum."""
    return int(Flag.SATURATED) if (x == TOP[fmt]).any() else 0


def build() -> tuple[list[dict[str, Any]], dict[str, bytes]]:
    rng = np.random.default_rng(20261212)
    entries: list[dict[str, Any]] = []
    files: dict[str, bytes] = {}

    def add(name: str, data: bytes, verdict: str, framing: str, frames: list[dict[str, Any]],
            header: dict[str, int] | None = None, note: str = "",
            counters: dict[str, int] | None = None, **extra: Any) -> None:
        if counters is None:  # one HID report: its verdict says it all
            flags = header["flags"] if header else 0
            counters = (_counters(reports=1, frames=len(frames),
                                  overruns=int(bool(flags & Flag.OVERRUN)),
                                  saturated=int(bool(flags & Flag.SATURATED)))
                        if verdict == "ok" else _counters(**{verdict + "s" if verdict ==
                                                             "crc_error" else verdict: 1}))
        files[name + ".bin"] = data
        entries.append({"name": name, "file": name + ".bin", "framing": framing,
                        "verdict": verdict, "header": header, "frames": frames, "note": note,
                        "counters": counters, **extra})

    def report(name: str, n: int, t: int, fmt: SampleFormat, seq: int, t_us: int, flags: int,
               pad: bool, period: int = 1333, boot: int = 0xBEEF,
               extremes: bool = True) -> tuple[bytes, np.ndarray]:
        x = _frames(rng, n, t, fmt, extremes)
        flags |= _saturated(x, fmt)
        size = report_size(fmt, n, t)
        pad_to = HID_REPORT_BYTES if pad and size <= HID_REPORT_BYTES else None
        data = encode_report(seq, t_us, x, boot_id=boot, period_us=period, flags=flags, fmt=fmt,
                             pad_to=pad_to)
        frames = [{"seq": seq + i, "t_us": t_us + i * period, "taxels": x[i].tolist()}
                  for i in range(n)]
        header = {"flags": flags, "format": int(fmt), "frame_count": n, "taxels": t,
                  "boot_id": boot, "period_us": period, "seq": seq, "t_us": t_us}
        add(name, data, "ok", "hid", frames, header)
        return data, x

    good, _ = report("u8_4x4_two_frames", 2, 16, SampleFormat.U8, 1000, 1_333_000, 0, True)
    report("u8_4x4_one_frame_boot", 1, 16, SampleFormat.U8, 0, 0, Flag.BOOT, True)
    report("u8_4x4_saturated_overrun", 2, 16, SampleFormat.U8, 77, 102_641,
           Flag.SATURATED | Flag.OVERRUN, True)
    report("u12_4x4_one_frame", 1, 16, SampleFormat.U12, 5, 6665, 0, True)
    report("u12_3x3_odd_samples", 1, 9, SampleFormat.U12, 42, 55_986, 0, True)
    report("u16_4x4_one_frame", 1, 16, SampleFormat.U16, 0xFFFFFFFF, 0xFFFFF000, Flag.TARED, True)
    report("u8_16x16_large", 1, 256, SampleFormat.U8, 9, 9000, 0, False, period=1000)
    report("u12_16x16_four_frames", 4, 256, SampleFormat.U12, 123, 456, 0, False, period=1000)
    report("u8_4x4_unsaturated", 2, 16, SampleFormat.U8, 3, 3999, 0, True, extremes=False)

    size = report_size(SampleFormat.U8, 2, 16)

    def corrupt(name: str, data: bytes, verdict: str, note: str) -> None:
        add(name, data, verdict, "hid", [], None, note)

    flipped = bytearray(good)
    flipped[30] ^= 0x01
    corrupt("bad_payload_bit", bytes(flipped), "crc_error", "one payload bit flipped")
    flipped = bytearray(good)
    flipped[size - 1] ^= 0x80
    corrupt("bad_crc_byte", bytes(flipped), "crc_error", "a bit of the CRC itself flipped")
    flipped = bytearray(good)
    flipped[12] ^= 0x04
    corrupt("bad_seq_bit", bytes(flipped), "crc_error", "sequence number altered")
    corrupt("truncated", good[: size - 5], "malformed", "report shorter than its header says")
    bad = bytearray(good)
    bad[1] = 2
    corrupt("wrong_version", bytes(bad), "malformed", "protocol version 2 is not version 1")
    bad = bytearray(good)
    bad[0] = 0x07
    corrupt("wrong_report_id", bytes(bad), "malformed", "not a frames report")
    bad = bytearray(good)
    bad[3] = 3
    corrupt("unknown_format", bytes(bad), "malformed", "sample format 3 is undefined")
    bad = bytearray(good)
    bad[4] = 0
    corrupt("zero_frames", bytes(bad), "malformed", "frame_count 0")
    unpadded = good[:size]
    corrupt("boot_id_zero", _with(unpadded, boot_id=0), "malformed",
            "boot_id 0 (CRC valid): boot_id is 1..65535")
    corrupt("period_zero", _with(unpadded, period_us=0), "malformed",
            "period_us 0 (CRC valid): period_us is 1..65535")
    corrupt("empty", b"", "malformed", "no bytes at all")
    corrupt("garbage", rng.integers(0, 256, 64, np.uint8).tobytes(), "malformed", "random bytes")

    # bulk streams: garbage, valid frames, a corrupt frame, a false sync; chunk-independent
    reports = []
    frames: list[dict[str, Any]] = []
    for k in range(4):
        x = _frames(rng, 2, 16, SampleFormat.U8)
        reports.append(encode_report(10 + 2 * k, 2666 * k, x, boot_id=0x1234, period_us=1333,
                                     flags=_saturated(x, SampleFormat.U8)))
        frames += [{"seq": 10 + 2 * k + i, "t_us": 2666 * k + 1333 * i, "taxels": x[i].tolist()}
                   for i in range(2)]
    broken = bytearray(frame_bulk(reports[2]))
    broken[20] ^= 0xFF
    stream = (b"\x00\xa5\x13" + frame_bulk(reports[0]) + b"\xa5\x5a\xff\xff\x00\x00junk"
              + frame_bulk(reports[1]) + bytes(broken) + frame_bulk(reports[3]) + b"\xa5")
    delivered = [r for k, r in enumerate(reports) if k != 2]
    add("bulk_stream_resync", stream, "ok", "bulk", frames[:4] + frames[6:], None,
        "garbage, a false sync, one corrupt frame (its 2 frames lost), a trailing half sync",
        _counters(reports=3, frames=6, crc_errors=1, lost=2, gaps=1,
                  saturated=sum(bool(r[2] & Flag.SATURATED) for r in delivered),
                  # all but the 3 valid frames and the trailing half sync (still buffered)
                  garbage_bytes=len(stream) - sum(6 + len(r) for r in delivered) - 1))
    _bulk_counting(rng, add)
    _streams(rng, add)
    # feature reports, checked field by field by the C test (test_vectors.c: check_features)
    info = DeviceInfo("SKIN-0042", SensorGeometry(4, 4, 750.0, 8), frames_per_report=2,
                      firmware=(1, 2, 3), boot_id=0xBEEF, streaming=True)
    files["device_info.bin"] = info.encode()
    files["command_set_rate.bin"] = encode_command(Command.SET_RATE, 750_000)
    files["status_ok.bin"] = encode_status(Command.TARE, Status.OK, 7)
    return entries, files


def _bulk_counting(rng: np.random.Generator, add: Any) -> None:
    """§7's counting rules in one bulk stream: false syncs, another version, nested false
    frame starts, back-to-back corrupt frames, a torn frame, boot_id 0."""
    def rep(seq: int) -> tuple[bytes, np.ndarray]:
        x = _frames(rng, 2, 16, SampleFormat.U8, extremes=False)
        return encode_report(seq, seq * 1333, x, boot_id=0x0BAD, period_us=1333), x

    def corrupted(seq: int) -> bytes:
        w = bytearray(frame_bulk(rep(seq)[0]))
        w[30] ^= 0x20  # a payload byte: the header still looks right, the CRC fails
        return bytes(w)

    valid = {seq: rep(seq) for seq in (20, 22, 30, 32)}
    parts = [
        b"\x00\x11",                          # garbage
        b"\xa5\x5a\xff\xff\x00\x00",          # false sync: len 65535 > 16384
        b"\xa5\x5a\x05\x00\xfa\xff",          # false sync: len 5 < 24
        frame_bulk(_with(rep(18)[0], version=2)),  # malformed (1), its bytes garbage
        frame_bulk(valid[20][0]),
        # three frame starts 26 bytes apart, each a plausible header whose CRC fails: the
        # first one's span (62 bytes) covers the other two, so crc_errors counts 1
        frame_bulk(rep(22)[0])[:26] * 3,
        frame_bulk(valid[22][0]),
        corrupted(24), corrupted(26),           # back to back: crc_errors 2
        frame_bulk(rep(28)[0])[:40],            # torn: crc_errors 1 (the next frame ends it)
        frame_bulk(valid[30][0]),
        frame_bulk(_with(rep(31)[0], boot_id=0)),  # malformed (1)
        frame_bulk(valid[32][0]),
    ]
    stream = b"".join(parts)
    frames = [{"seq": s + i, "t_us": (s + i) * 1333, "taxels": x[i].tolist()}
              for s, (_, x) in valid.items() for i in range(2)]
    add("bulk_counting", stream, "ok", "bulk", frames, None,
        "false syncs (garbage only), version 2 and boot_id 0 (malformed), nested false frame "
        "starts (one crc_error), two corrupt frames back to back, a torn frame",
        _counters(reports=4, frames=8, malformed=2, crc_errors=4, lost=6, gaps=1,
                  garbage_bytes=len(stream) - 4 * (6 + len(valid[20][0]))))


def _streams(rng: np.random.Generator, add: Any) -> None:
    """§9 on sequences of HID reports: each expectation written from the rule it pins."""
    P = 1333

    def rep(seq: int, t_us: int, boot: int = 0x5151, flags: int = 0, n: int = 2,
            t: int = 16, extremes: bool = False) -> tuple[bytes, np.ndarray]:
        x = _frames(rng, n, t, SampleFormat.U8, extremes)
        flags |= _saturated(x, SampleFormat.U8)
        return encode_report(seq, t_us, x, boot_id=boot, period_us=P, flags=flags), x

    def stream(name: str, sent: list[tuple[bytes, np.ndarray]],
               expect: list[tuple[int, int, int, int, int]], note: str, one_call: bool = True,
               **counters: int) -> None:
        """expect: (report index, frame index, seq64, t_us64, lost_before) per frame, for the
        reports fed one per call (and, where ``one_call``, all in one call too)."""
        data = b"".join(len(r).to_bytes(2, "little") + r for r, _ in sent)
        frames = [{"seq": s, "t_us": t, "lost_before": lb,
                   "taxels": sent[k][1][i].tolist()} for k, i, s, t, lb in expect]
        add(name, data, "ok", "hid_stream", frames, None, note, _counters(**counters),
            one_call=one_call)

    # a reset by boot_id alone, seq going on: nothing lost, a discontinuity of 1 (§9.2)
    rs = [rep(s, s * P) for s in (96, 98)] + [rep(s, s * P, boot=0x6262) for s in (100, 102)]
    stream("stream_reset_boot_id", rs,
           [(k, i, 96 + 2 * k + i, (96 + 2 * k + i) * P, int(k == 2 and i == 0))
            for k in range(4) for i in range(2)],
           "boot_id changes at seq 100: a new stream, lost 0, lost_before 1",
           reports=4, frames=8, resets=1, gaps=1)
    # the first report of a stream: nothing lost before it, whatever its seq
    rs = [rep(s, 7_000_000 + s * P) for s in (5000, 5002)]
    stream("stream_first_report", rs,
           [(k, i, 5000 + 2 * k + i, 7_000_000 + (5000 + 2 * k + i) * P, 0)
            for k in range(2) for i in range(2)],
           "first report at seq 5000: lost 0", reports=2, frames=4)
    # seq and t_us both wrap: the host's 64-bit count and time go on (§9.1, §9.3)
    s0, t0 = (1 << 32) - 4, (1 << 32) - 3 * P
    rs = [rep((s0 + 2 * k) % (1 << 32), (t0 + 2 * k * P) % (1 << 32)) for k in range(4)]
    stream("stream_wrap", rs,
           [(k, i, s0 + 2 * k + i, t0 + (2 * k + i) * P, 0) for k in range(4) for i in range(2)],
           "seq and t_us wrap past 2^32: 64-bit seq and time continue", reports=4, frames=8)
    # a gap longer than 2^31 µs: time follows the sequence distance (§9.3)
    gap = (1 << 31) // P + 1000  # frames; 2^31 µs + 1.3 s
    t0 = 3_000_000_000
    seqs = [0, 2, 4 + gap, 6 + gap]
    rs = [rep(s, (t0 + s * P) % (1 << 32)) for s in seqs]
    stream("stream_long_gap", rs,
           [(k, i, seqs[k] + i, t0 + (seqs[k] + i) * P, gap if (k, i) == (2, 0) else 0)
            for k in range(4) for i in range(2)],
           "a gap of 2^31 us + 1.3 s: device time unwraps from the sequence distance",
           reports=4, frames=8, lost=gap, gaps=1)
    # units: duplicates/late count frames; overruns/saturated count delivered reports (§9.4)
    a = rep(0, 0, flags=int(Flag.OVERRUN), n=3, extremes=True)  # and SATURATED
    b = rep(3, 3 * P, n=3)
    c = rep(8, 8 * P, n=3)  # frames 6, 7 lost
    late = rep(6, 6 * P, n=3)  # 6, 7 fill the reported gap (late), 8 is a duplicate
    over = rep(10, 10 * P, n=3)  # 10 is a duplicate, 11 and 12 are new
    stream("stream_units", [a, b, a, c, late, over],
           [(0, i, i, i * P, 0) for i in range(3)] + [(1, i, 3 + i, (3 + i) * P, 0)
                                                      for i in range(3)]
           + [(3, i, 8 + i, (8 + i) * P, 2 * (i == 0)) for i in range(3)]
           + [(5, i, 10 + i, (10 + i) * P, 0) for i in (1, 2)],
           "a repeated report (3 duplicate frames, its flags not counted again), a gap of 2, "
           "a report filling it (2 late, 1 duplicate), one overlapping (1 duplicate)",
           reports=6, frames=11, lost=2, gaps=1, duplicates=5, late=2, overruns=1, saturated=1)
    # an unpinned decoder re-learns after 8 reports of another layout (§9.6)
    stray = rep(0, 0, boot=0x7373, n=1, t=9)
    real = [rep(s, s * P) for s in range(0, 20, 2)]
    stream("stream_relearn", [stray, *real],
           [(0, 0, 0, 0, 0)] + [(k + 1, i, 2 * k + i, (2 * k + i) * P, int((k, i) == (7, 0)))
                                for k in range(7, 10) for i in range(2)],
           "unpinned, one report per call: a stray 9-taxel report first, then 16-taxel "
           "reports; the 8th of those starts a new stream (relearns 1), the 7 before are wrong "
           "layout (a relearn never mixes two layouts in one call's batch)", one_call=False,
           reports=4, frames=7, wrong_layout=7, relearns=1, gaps=1)


def render(entries: list[dict[str, Any]]) -> tuple[str, str]:
    doc = {"protocol": 1, "crc": "CRC-32/ISO-HDLC", "adc_bits": "the full width of each format",
           "vectors": entries}
    lines = ["# file framing verdict frames taxels format first_seq first_t_us sample_sum flags "
             "garbage_bytes malformed crc_errors"]
    for e in entries:
        if e["framing"] == "hid_stream":
            continue  # the C header keeps no stream state: index.json only
        fr = e["frames"]
        fmt = e["header"]["format"] if e["header"] else 0
        flags = e["header"]["flags"] if e["header"] else 0
        t = len(fr[0]["taxels"]) if fr else 0
        total = sum(sum(f["taxels"]) for f in fr)
        first = (fr[0]["seq"], fr[0]["t_us"]) if fr else (0, 0)
        lines.append(f"{e['file']} {e['framing']} {e['verdict']} {len(fr)} {t} {fmt} "
                     f"{first[0]} {first[1]} {total} {flags} {e['counters']['garbage_bytes']} "
                     f"{e['counters']['malformed']} {e['counters']['crc_errors']}")
    return json.dumps(doc, indent=1) + "\n", "\n".join(lines) + "\n"


def main(out: Path = HERE) -> int:
    entries, files = build()
    index_json, index_txt = render(entries)
    for name, data in files.items():
        (out / name).write_bytes(data)
    (out / "index.json").write_text(index_json)
    (out / "index.txt").write_text(index_txt)
    print(f"wrote {len(files)} vectors to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE))
