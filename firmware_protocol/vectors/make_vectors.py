"""Write the golden vectors of wire protocol v1 (run from the repository root).

    python firmware_protocol/vectors/make_vectors.py

Every vector is one binary file plus an entry in ``index.json`` (for Python)
and a line in ``index.txt`` (for the C test, which has no JSON parser). A test
regenerates them and fails if the committed files differ, so the Python
encoder, the decoder and ``tactile_frame.h`` stay on the same bytes.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from tactedge.geometry import SensorGeometry
from tactedge.protocol import (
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

HERE = Path(__file__).resolve().parent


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
            header: dict[str, int] | None = None, note: str = "") -> None:
        files[name + ".bin"] = data
        entries.append({"name": name, "file": name + ".bin", "framing": framing,
                        "verdict": verdict, "header": header, "frames": frames, "note": note})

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
    add("bulk_stream_resync", stream, "ok", "bulk", frames[:4] + frames[6:], None,
        "garbage, a false sync, one corrupt frame (its 2 frames lost), a trailing half sync")
    # feature reports, checked field by field by the C test (test_vectors.c: check_features)
    info = DeviceInfo("SKIN-0042", SensorGeometry(4, 4, 750.0, 8), frames_per_report=2,
                      firmware=(1, 2, 3), boot_id=0xBEEF, streaming=True)
    files["device_info.bin"] = info.encode()
    files["command_set_rate.bin"] = encode_command(Command.SET_RATE, 750_000)
    files["status_ok.bin"] = encode_status(Command.TARE, Status.OK, 7)
    return entries, files


def render(entries: list[dict[str, Any]]) -> tuple[str, str]:
    doc = {"protocol": 1, "crc": "CRC-32/ISO-HDLC", "adc_bits": "the full width of each format",
           "vectors": entries}
    lines = ["# file framing verdict frames taxels format first_seq first_t_us sample_sum flags"]
    for e in entries:
        fr = e["frames"]
        fmt = e["header"]["format"] if e["header"] else 0
        flags = e["header"]["flags"] if e["header"] else 0
        t = len(fr[0]["taxels"]) if fr else 0
        total = sum(sum(f["taxels"]) for f in fr)
        first = (fr[0]["seq"], fr[0]["t_us"]) if fr else (0, 0)
        lines.append(f"{e['file']} {e['framing']} {e['verdict']} {len(fr)} {t} {fmt} "
                     f"{first[0]} {first[1]} {total} {flags}")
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
