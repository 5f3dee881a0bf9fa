"""The golden vectors: the Python decoder and tactile_frame.h agree on the same bytes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tactedge.frame import FrameBatch
from tactedge.wire.crc import crc32
from tactedge.wire.decoder import Decoder, Flag, SampleFormat, encode_report, frame_bulk
from tactedge.wire.layouts import HEADER

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "firmware_protocol" / "vectors"
INDEX = json.loads((VECTORS / "index.json").read_text())["vectors"]


def _frames(batches: list[FrameBatch]) -> list[dict[str, Any]]:
    return [{"seq": int(b.seq[i]), "t_us": int(b.t_device[i]), "lost_before": int(b.lost_before[i]),
             "taxels": b.taxels[i].tolist()} for b in batches for i in range(len(b))]


def _records(data: bytes) -> list[bytes]:
    out, pos = [], 0
    while pos < len(data):
        n = int.from_bytes(data[pos : pos + 2], "little")
        out.append(data[pos + 2 : pos + 2 + n])
        pos += 2 + n
    return out


@pytest.mark.parametrize("vec", INDEX, ids=[v["name"] for v in INDEX])
def test_python_decoder_gives_the_expected_verdict(vec: dict[str, Any]) -> None:
    data = (VECTORS / vec["file"]).read_bytes()
    dec = Decoder()
    if vec["framing"] == "hid_stream":
        # §9 on a sequence of reports: one per call (the careful path) and all in one call
        # (the vectorized path where it applies) give the same frames and the same counters
        reports = _records(data)
        runs = [(dec, [dec.feed_reports([r], 0.0) for r in reports])]
        if vec["one_call"]:
            whole = Decoder()
            runs.append((whole, [whole.feed_reports(reports, 0.0)]))
        for decoder, batches in runs:
            got = _frames(batches)
            assert [f["seq"] for f in got] == [f["seq"] for f in vec["frames"]]
            assert got == vec["frames"]
            assert decoder.counters.as_dict() == vec["counters"]
        return
    if vec["framing"] == "bulk":
        # byte by byte: the verdict and the counts may not depend on how the stream is chunked
        batches = [dec.feed_stream(data[i : i + 1], 0.0) for i in range(len(data))]
        full = [b for b in batches if len(b)]
        seq = np.concatenate([b.seq for b in full])
        taxels = np.concatenate([b.taxels for b in full])
        assert seq.tolist() == [f["seq"] for f in vec["frames"]]
        assert taxels.tolist() == [f["taxels"] for f in vec["frames"]]
        assert dec.counters.as_dict() == vec["counters"]
        return
    batch = dec.feed_reports([data], 5.0)
    c = dec.counters
    assert c.as_dict() == vec["counters"]
    if vec["verdict"] == "ok":
        assert c.crc_errors == c.malformed == 0
        assert batch.seq.tolist() == [f["seq"] for f in vec["frames"]]
        assert batch.t_device.tolist() == [f["t_us"] for f in vec["frames"]]
        assert batch.taxels.tolist() == [f["taxels"] for f in vec["frames"]]
        assert (batch.t_host == 5.0).all() and not batch.lost_before.any()
        # §6: SATURATED exactly when a sample sits at 2^adc_bits - 1 (here the format's top)
        top = (255, 4095, 65535)[vec["header"]["format"]]
        flagged = bool(data[2] & Flag.SATURATED)
        assert flagged == any(top in f["taxels"] for f in vec["frames"])
        assert data[2] == vec["header"]["flags"] and c.saturated == int(flagged)
    else:
        assert len(batch) == 0
        assert (c.crc_errors, c.malformed) == ((1, 0) if vec["verdict"] == "crc_error" else (0, 1))


def test_committed_vectors_match_the_encoder(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, str(VECTORS / "make_vectors.py"), str(tmp_path)],
        capture_output=True, text=True, cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    for f in sorted(tmp_path.iterdir()):
        assert f.read_bytes() == (VECTORS / f.name).read_bytes(), f"{f.name} is stale"


SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-g"]


@pytest.fixture(scope="module")
def c_test(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """test_vectors.c built against tactile_frame.h (with ASan/UBSan where available)."""
    if shutil.which("gcc") is None:
        pytest.skip("needs gcc")
    exe = tmp_path_factory.mktemp("c") / "test_vectors"

    def build(extra: list[str]) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-Wconversion", "-O1",
             *extra, "-I", str(ROOT / "firmware_protocol"),
             str(ROOT / "firmware_protocol/test/test_vectors.c"), "-o", str(exe)],
            capture_output=True, text=True,
        )

    # with AddressSanitizer/UBSan where the toolchain has them: the fuzz rounds then prove
    # the header never reads out of bounds
    built = build(SANITIZE)
    if built.returncode != 0 and "sanitize" in built.stderr + built.stdout:
        built = build([])
    assert built.returncode == 0, built.stderr
    return exe


@pytest.mark.slow
def test_c_header_passes_the_same_vectors(c_test: Path) -> None:
    run = subprocess.run([str(c_test), str(VECTORS), "50000"], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    in_c = [v for v in INDEX if v["framing"] != "hid_stream"]  # the C header has no stream state
    assert f"{len(in_c)} vectors, 0 failures" in run.stdout
    assert "ok   fuzz: 50000 buffers, 0 accepted" in run.stdout


def test_feature_report_vectors_decode() -> None:
    from tactedge.wire.decoder import DeviceInfo, decode_status

    info = DeviceInfo.decode((VECTORS / "device_info.bin").read_bytes())
    assert (info.serial, info.geometry.taxels, info.geometry.rate_hz) == ("SKIN-0042", 16, 750.0)
    assert (info.frames_per_report, info.firmware, info.boot_id) == (2, (1, 2, 3), 0xBEEF)
    assert decode_status((VECTORS / "status_ok.bin").read_bytes()) == (4, 0, 7)


def _adversarial_stream(rng: np.random.Generator) -> bytes:
    """Valid frames among corrupt, torn, nested, false-sync, foreign and other-layout ones."""
    def report(seq: int, **fields: int) -> bytes:
        x = rng.integers(0, 255, (2, 16), np.uint8)
        r = encode_report(seq, seq * 1333, x, boot_id=9, period_us=1333)
        if fields:
            head = dict(zip(_FIELDS, HEADER.unpack_from(r), strict=True)) | fields
            body = HEADER.pack(*head.values()) + r[HEADER.size : -4]
            r = body + crc32(body).to_bytes(4, "little")
        return frame_bulk(r)

    out, seq = bytearray(), 0
    while len(out) < 30_000:
        kind = int(rng.integers(9))
        seq += 2
        if kind == 0:  # random junk, sometimes with sync words in it
            junk = bytearray(rng.integers(0, 256, int(rng.integers(1, 80)), np.uint8).tobytes())
            for i in rng.integers(0, len(junk), int(rng.integers(0, 3))):
                junk[int(i) : int(i) + 2] = b"\xa5\x5a"
            out += junk
        elif kind == 1:  # one byte flipped anywhere, prefix included
            w = bytearray(report(seq))
            w[int(rng.integers(len(w)))] ^= int(rng.integers(1, 256))
            out += w
        elif kind == 2:  # torn
            out += report(seq)[: int(rng.integers(1, 62))]
        elif kind == 3:  # nested plausible headers
            out += report(seq)[:26] * int(rng.integers(1, 5))
        elif kind == 4:  # a false sync: check word right or wrong, any length
            n = int(rng.integers(0, 65536))
            out += b"\xa5\x5a" + n.to_bytes(2, "little") + (
                (n ^ 0xFFFF) if rng.random() < 0.5 else int(rng.integers(65536))
            ).to_bytes(2, "little")
        elif kind == 5:  # CRC-valid but impossible: version 2, boot_id 0, period 0
            out += report(seq, **[{"version": 2}, {"boot_id": 0}, {"period_us": 0}][seq % 3])
        elif kind == 6:  # a valid frame of another layout
            x = rng.integers(0, 255, (1, 9), np.uint8)
            out += frame_bulk(encode_report(seq, 0, x, boot_id=9, period_us=1333))
        else:
            out += report(seq)
    return bytes(out)


_FIELDS = ("report_id", "version", "flags", "format", "frame_count", "reserved", "taxels",
           "boot_id", "period_us", "seq", "t_us")


@pytest.mark.parametrize("seed, chunk", [(1, 1), (2, 7), (3, 64), (4, 4096), (5, 30_000)])
def test_c_and_python_count_adversarial_bulk_streams_alike(c_test: Path, tmp_path: Path,
                                                          seed: int, chunk: int) -> None:
    stream = _adversarial_stream(np.random.default_rng(seed))
    path = tmp_path / "stream.bin"
    path.write_bytes(stream)
    run = subprocess.run([str(c_test), "--bulk-counts", str(path), str(chunk)],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    frames, garbage, malformed, crc_errors = map(int, run.stdout.split())
    dec = Decoder(16, SampleFormat.U8)
    for i in range(0, len(stream), chunk):
        dec.feed_stream(stream[i : i + chunk], 0.0)
    c = dec.counters
    assert (c.reports + c.wrong_layout, c.garbage_bytes, c.malformed, c.crc_errors) == (
        frames, garbage, malformed, crc_errors)
    assert c.malformed > 0 and c.crc_errors > 0 and c.wrong_layout > 0  # the mix is there
    assert c.malformed + c.crc_errors <= -(-len(stream) // 30)  # §7's bound
