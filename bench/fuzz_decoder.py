"""Fuzz and benchmark the protocol decoder.

    python -m tactedge.bench.fuzz_decoder     # 1,000,000 HID reports + 200,000 bulk frames
    python -m tactedge.bench.fuzz_decoder --reports 20000 --json

A stream of valid reports is interleaved with mutated ones (bit flips, byte
overwrites, bursts, truncations, header tweaks: each a corrupted transmission
whose sequence numbers are lost) and random blobs (never sent by a device).
Checked after every feed: no exception escapes; every corrupt report is
counted (``crc_errors + malformed``); exactly the valid frames are delivered,
in order, in the same feed as they arrive (recovery after garbage is
immediate); the frames of corrupted reports are accounted as lost; on the bulk
stream every byte is a valid frame's, garbage or still buffered, and the
corrupt counts stay within PROTOCOL.md §7's bound (one per 30 bytes). Then the
decoder's throughput on a clean stream is measured on one core and printed as
a multiple of the sensor's frame rate. ``tests/test_protocol_fuzz.py`` runs the
same checks under hypothesis in a short form.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from tactedge.wire.crc import crc32_batch
from tactedge.wire.decoder import (
    HID_REPORT_BYTES,
    Decoder,
    SampleFormat,
    encode_report,
    frame_bulk,
    report_size,
)

T = 16
FPR = 2
SIZE = report_size(SampleFormat.U8, FPR, T)  # meaningful bytes of a 64-byte report
MUTATIONS = ("flip", "overwrite", "burst", "truncate", "header")


@dataclass
class FuzzResult:
    fed: int = 0
    valid: int = 0
    corrupt: int = 0
    random: int = 0
    frames: int = 0
    counted_corrupt: int = 0
    lost: int = 0
    late_recoveries: int = 0
    unaccounted: int = 0  # frames of corrupted reports neither lost nor trailing the stream
    unbalanced_bytes: int = 0  # bulk: bytes fed - valid frame bytes - garbage - buffered
    over_bound: int = 0  # bulk: crc_errors + malformed beyond ceil(bytes / 30)
    seconds: float = 0.0


class _Stream:
    """Valid reports of one device, frame after frame."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.seq = 0
        self.pool = self.rng.integers(0, 256, (4096, FPR, T), np.uint8)

    def next(self) -> tuple[int, bytes]:
        seq = self.seq
        self.seq += FPR
        body = self.pool[(seq // FPR) % len(self.pool)]
        return seq, encode_report(seq, seq * 1333, body, boot_id=0x4242, period_us=1333,
                                  pad_to=HID_REPORT_BYTES)


def mutate(report: bytes, kind: str, rng: np.random.Generator) -> bytes:
    """A corrupted transmission of ``report`` (always differs within its meaningful bytes)."""
    buf = bytearray(report)
    if kind == "flip":
        for bit in rng.choice(SIZE * 8, int(rng.integers(1, 9)), replace=False):
            buf[bit // 8] ^= 1 << (bit % 8)
    elif kind == "overwrite":
        i = int(rng.integers(SIZE))
        buf[i] ^= int(rng.integers(1, 256))
    elif kind == "burst":
        i = int(rng.integers(SIZE - 4))
        for k in range(int(rng.integers(1, 5))):
            buf[i + k] ^= int(rng.integers(1, 256))
    elif kind == "truncate":
        return bytes(buf[: int(rng.integers(0, SIZE))])
    else:  # a header field: id, version, format, count, taxels
        i = int(rng.choice([0, 1, 3, 4, 6, 7]))
        buf[i] ^= int(rng.integers(1, 256))
    return bytes(buf)


def fuzz_hid(n: int, seed: int = 0, chunk: int = 64, p_corrupt: float = 0.4,
             p_random: float = 0.2) -> FuzzResult:
    rng = np.random.default_rng(seed + 1)
    stream = _Stream(seed)
    dec = Decoder(T)
    res = FuzzResult()
    # corrupted reports before the first or after the last valid one: no valid frame around
    # them reveals the gap (a decoder cannot know what a device sent before it listened)
    leading, trailing = 0, 0
    t0 = time.perf_counter()
    while res.fed < n:
        batch: list[bytes] = []
        expect: list[int] = []
        for _ in range(min(chunk, n - res.fed)):
            u = rng.random()
            if u < p_random:
                batch.append(rng.integers(0, 256, int(rng.integers(0, 80)), np.uint8).tobytes())
                res.random += 1
            elif u < p_random + p_corrupt:
                _, rep = stream.next()  # its frames are lost on the wire
                batch.append(mutate(rep, MUTATIONS[int(rng.integers(len(MUTATIONS)))], rng))
                res.corrupt += 1
                trailing += 1
                leading += res.valid == 0
            else:
                seq, rep = stream.next()
                batch.append(rep)
                expect += [seq, seq + 1]
                res.valid += 1
                trailing = 0
            res.fed += 1
        got = dec.feed_reports(batch, 0.0)
        if got.seq.tolist() != expect:
            raise AssertionError(f"delivered {got.seq.tolist()[:8]}..., expected {expect[:8]}...")
        res.frames += len(got)
    res.seconds = time.perf_counter() - t0
    c = dec.counters
    res.counted_corrupt = c.crc_errors + c.malformed
    res.lost = c.lost
    res.unaccounted = FPR * (res.corrupt - trailing - leading) - c.lost
    return res


def check_hid(res: FuzzResult) -> list[str]:
    problems = []
    if res.counted_corrupt != res.corrupt + res.random:
        problems.append(f"{res.corrupt + res.random} corrupt fed, {res.counted_corrupt} counted")
    if res.frames != res.valid * FPR:
        problems.append(f"{res.valid * FPR} valid frames fed, {res.frames} delivered")
    if res.unaccounted:
        problems.append(f"{res.unaccounted} frames of corrupted reports not accounted as lost")
    return problems


def fuzz_bulk(n: int, seed: int = 0) -> FuzzResult:
    """Bulk stream: valid frames, corrupted frames and garbage, cut into random chunks."""
    rng = np.random.default_rng(seed + 2)
    stream = _Stream(seed)
    dec = Decoder(T)
    res = FuzzResult()
    pending = bytearray()
    complete_upto: list[tuple[int, int]] = []  # (end offset in pending, seq) of valid frames
    delivered: list[int] = []
    expected: list[int] = []
    leading, trailing = 0, 0
    fed_bytes = valid_bytes = 0
    t0 = time.perf_counter()
    while res.fed < n or pending:
        if res.fed < n:
            u = rng.random()
            seq, rep = stream.next()
            wire = frame_bulk(rep[:SIZE])
            if u < 0.2:
                pending += rng.integers(0, 256, int(rng.integers(1, 100)), np.uint8).tobytes()
                res.random += 1
            if u < 0.5 and rng.random() < 0.5:
                flipped = bytearray(wire)
                i = int(rng.integers(len(flipped)))
                flipped[i] ^= int(rng.integers(1, 256))
                wire = bytes(flipped)
                res.corrupt += 1
                trailing += 1
                leading += res.valid == 0
            else:
                res.valid += 1
                trailing = 0
                expected += [seq, seq + 1]
                complete_upto.append((len(pending) + len(wire), seq))
                valid_bytes += len(wire)
            pending += wire
            res.fed += 1
            if rng.random() < 0.7 and res.fed < n:
                continue
        cut = len(pending) if res.fed >= n else int(rng.integers(1, len(pending) + 1))
        got = dec.feed_stream(bytes(pending[:cut]), 0.0)
        fed_bytes += cut
        delivered += got.seq.tolist()
        del pending[:cut]
        done = [s for end, s in complete_upto if end <= cut]
        complete_upto = [(end - cut, s) for end, s in complete_upto if end > cut]
        res.late_recoveries += sum(1 for s in done if s not in set(delivered[-4 * len(done) - 8:]))
    res.seconds = time.perf_counter() - t0
    if delivered != expected:
        raise AssertionError("bulk: delivered frames differ from the valid frames sent")
    c = dec.counters
    res.frames = c.frames
    res.counted_corrupt = c.crc_errors + c.malformed
    res.lost = c.lost
    # a corrupted frame is counted corrupt, or (prefix hit) skipped as garbage; either way lost
    res.unaccounted = FPR * (res.corrupt - trailing - leading) - c.lost
    res.unbalanced_bytes = fed_bytes - valid_bytes - c.garbage_bytes - dec.buffered_bytes
    res.over_bound = max(0, res.counted_corrupt - -(-fed_bytes // 30))
    return res


def bench(reports: int = 100_000, rate_hz: float = 750.0) -> dict[str, Any]:
    """Decoder throughput on clean streams, best of 3, CRC variants side by side.

    Timed in process CPU time (the decoder is single-threaded), so the figure is "on one
    core" even when other work shares the machine; wall time is reported beside it."""
    stream = _Stream(7)
    reps = [stream.next()[1] for _ in range(reports)]
    bulk = b"".join(frame_bulk(r[:SIZE]) for r in reps)
    out: dict[str, Any] = {"sensor_rate_hz": rate_hz, "reports": reports, "frames": reports * FPR}
    runs: tuple[tuple[str, Callable[[Decoder], object]], ...] = (
        ("hid", lambda d: [d.feed_reports(reps[i : i + 64], 0.0) for i in range(0, reports, 64)]),
        # a real-time reader gets one report per read: the per-report path, batch of one
        ("hid_one_by_one", lambda d: [d.feed_reports([r], 0.0) for r in reps]),
        ("bulk", lambda d: [d.feed_stream(bulk[i : i + 4096], 0.0)
                            for i in range(0, len(bulk), 4096)]),
    )
    for name, run in runs:
        best, best_wall = float("inf"), float("inf")
        for _ in range(3):
            dec = Decoder(T)
            t0, w0 = time.process_time(), time.perf_counter()
            run(dec)
            best = min(best, time.process_time() - t0)
            best_wall = min(best_wall, time.perf_counter() - w0)
            assert dec.counters.frames == reports * FPR and dec.counters.lost == 0
        fps = reports * FPR / max(best, 1e-9)
        out[f"{name}_frames_per_s"] = round(fps)
        out[f"{name}_x_sensor_rate"] = round(fps / rate_hz, 1)
        out[f"{name}_x_sensor_rate_wall"] = round(reports * FPR / best_wall / rate_hz, 1)
    rows = np.frombuffer(b"".join(r[: SIZE - 4] for r in reps), np.uint8).reshape(reports, -1)
    import zlib

    t0 = time.perf_counter()
    for r in reps:
        zlib.crc32(memoryview(r)[: SIZE - 4])
    t_zlib = time.perf_counter() - t0
    t0 = time.perf_counter()
    crc32_batch(rows)
    t_table = time.perf_counter() - t0
    out["crc_zlib_us_per_report"] = round(t_zlib / reports * 1e6, 3)
    out["crc_numpy_table_us_per_report"] = round(t_table / reports * 1e6, 3)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reports", type=int, default=1_000_000, help="HID reports to fuzz")
    ap.add_argument("--bulk", type=int, default=200_000, help="bulk frames to fuzz")
    ap.add_argument("--bench", type=int, default=100_000, help="reports for the benchmark")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    hid = fuzz_hid(args.reports, args.seed)
    problems = check_hid(hid)
    bulk = fuzz_bulk(args.bulk, args.seed)
    if bulk.late_recoveries:
        problems.append(f"bulk: {bulk.late_recoveries} valid frames not recovered at once")
    if bulk.unaccounted:
        problems.append(f"bulk: {bulk.unaccounted} frames of corrupted frames not accounted")
    if bulk.unbalanced_bytes or bulk.over_bound:
        problems.append(f"bulk: {bulk.unbalanced_bytes} bytes unaccounted, corrupt counts "
                        f"{bulk.over_bound} over the bound")
    speed = bench(args.bench)
    doc = {"hid": asdict(hid), "bulk": asdict(bulk), "bench": speed, "problems": problems}
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        print(f"hid fuzz: {hid.fed} reports ({hid.valid} valid, {hid.corrupt} corrupted, "
              f"{hid.random} random) in {hid.seconds:.1f} s; corrupt counted "
              f"{hid.counted_corrupt}/{hid.corrupt + hid.random}; frames {hid.frames}; "
              f"lost {hid.lost}; unaccounted {hid.unaccounted}")
        print(f"bulk fuzz: {bulk.fed} frames ({bulk.valid} valid, {bulk.corrupt} corrupted, "
              f"{bulk.random} garbage runs) in {bulk.seconds:.1f} s; corrupt counted "
              f"{bulk.counted_corrupt}; lost {bulk.lost}; unaccounted {bulk.unaccounted}; "
              f"late recoveries {bulk.late_recoveries}")
        print(f"throughput (one core, CPU time): hid {speed['hid_frames_per_s']:,} frames/s = "
              f"{speed['hid_x_sensor_rate']}x 750 Hz (64 reports per call), "
              f"{speed['hid_one_by_one_frames_per_s']:,} = "
              f"{speed['hid_one_by_one_x_sensor_rate']}x (one per call); bulk "
              f"{speed['bulk_frames_per_s']:,} frames/s = {speed['bulk_x_sensor_rate']}x")
        print(f"crc per report: zlib {speed['crc_zlib_us_per_report']} us, numpy table batch "
              f"{speed['crc_numpy_table_us_per_report']} us")
        print("problems: " + ("; ".join(problems) if problems else "none"))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
