"""bench/fuzz_decoder.py in a short form, driven by hypothesis."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tactedge.bench import fuzz_decoder as fuzz
from tactedge.wire.decoder import Decoder


@settings(max_examples=15)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 0.6), st.floats(0.0, 0.3))
def test_hid_fuzz_counts_every_corrupt_report(seed: int, p_corrupt: float, p_random: float) -> None:
    res = fuzz.fuzz_hid(400, seed, chunk=int(seed % 70) + 1, p_corrupt=p_corrupt,
                        p_random=p_random)
    assert fuzz.check_hid(res) == []


@settings(max_examples=10)
@given(st.integers(0, 2**32 - 1))
def test_bulk_fuzz_recovers_at_once(seed: int) -> None:
    res = fuzz.fuzz_bulk(300, seed)
    assert res.late_recoveries == 0 and res.frames == 2 * res.valid and res.unaccounted == 0
    assert res.unbalanced_bytes == 0 and res.over_bound == 0


@given(st.lists(st.tuples(st.sampled_from(fuzz.MUTATIONS + ("valid", "random")),
                          st.integers(0, 2**31)), min_size=1, max_size=40))
def test_any_sequence_of_mutations(ops: list[tuple[str, int]]) -> None:
    stream = fuzz._Stream(0)
    dec = Decoder(16)
    want, bad = [], 0
    for kind, seed in ops:
        rng = np.random.default_rng(seed)
        if kind == "random":
            report = rng.integers(0, 256, int(rng.integers(0, 80)), np.uint8).tobytes()
            bad += 1
        else:
            seq, report = stream.next()
            if kind == "valid":
                want += [seq, seq + 1]
            else:
                report = fuzz.mutate(report, kind, rng)
                bad += 1
        got = dec.feed_reports([report], 0.0)  # one at a time: recovery must be immediate
        assert got.seq.tolist() == (want[-2:] if kind == "valid" else [])
    c = dec.counters
    assert c.crc_errors + c.malformed == bad and c.frames == len(want)


def test_benchmark_runs_and_reports_ratios() -> None:
    out = fuzz.bench(200)
    assert out["frames"] == 400 and out["hid_x_sensor_rate"] > 0 and out["bulk_x_sensor_rate"] > 0


@given(st.lists(st.tuples(st.sampled_from(("a", "b", "garbage", "sync")), st.integers(0, 12)),
                min_size=1, max_size=12),
       st.lists(st.integers(1, 4000), max_size=6))
def test_an_unpinned_bulk_decoder_takes_any_mix_of_layouts_without_raising(
        runs: list[tuple[str, int]], cuts: list[int]) -> None:
    """Runs of frames of two layouts, garbage bytes and false syncs, cut anywhere: the
    decoder never raises, each call's batch holds one layout (PROTOCOL.md §9.6), and
    every frame it delivers is counted once."""
    from tactedge.wire.decoder import encode_report, frame_bulk

    seq = {"a": 0, "b": 1000}
    stream = bytearray()
    for kind, n in runs:
        if kind == "garbage":
            stream += bytes(range(7, 7 + n))
        elif kind == "sync":
            stream += b"\xa5\x5a" * max(n, 1)
        else:
            taxels = 16 if kind == "a" else 6
            for _ in range(n):
                x = np.full((2, taxels), seq[kind] % 200, np.uint8)
                stream += frame_bulk(encode_report(seq[kind], seq[kind] * 1333, x, boot_id=7,
                                                   period_us=1333))
                seq[kind] += 2
    dec = Decoder()
    delivered = 0
    at = 0
    for cut in [*sorted(cuts), len(stream)]:
        b = dec.feed_stream(bytes(stream[at:max(at, cut)]), 0.0)
        at = max(at, cut)
        assert b.taxels.ndim == 2 and b.taxels.shape[0] == len(b)
        delivered += len(b)
    assert dec.counters.frames == delivered
