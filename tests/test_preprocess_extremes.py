"""Named extreme cases for windowing, normalization and running statistics.

Each test runs on both backends (the C core and the numpy reference).
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from tactedge.preprocess import reference as ref


def _zscore_exact(x: np.ndarray) -> np.ndarray:
    """Per-taxel z-score of one window [L, T], float64 on finite values (exact enough)."""
    x = x.astype(np.float64)
    mean = x.mean(axis=0)
    sd = x.std(axis=0)
    out: np.ndarray = np.divide(x - mean, sd, out=np.zeros_like(x), where=sd > 0)
    return out


def test_constant_taxel_gives_zero(be):
    rng = np.random.default_rng(1)
    x = rng.normal(0, 1, (1, 500, 4)).astype(np.float32)
    x[0, :, 1] = 0.1  # not a power of two: a naive mean would not round back to it
    x[0, :, 2] = 1e7
    x[0, :, 3] = np.float32(np.finfo(np.float32).max)
    y = be.Normalizer(np.zeros(4), np.ones(4), mode="zscore", adc_max=None)(x)
    assert np.isfinite(y).all()
    assert (y[0, :, 1:] == 0).all()
    np.testing.assert_allclose(y[0, :, 0], _zscore_exact(x[0])[:, 0], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("mode", ["fixed", "zscore"])
def test_all_frames_saturated(be, mode):
    norm = be.Normalizer(np.full(16, 100.0), np.full(16, 10.0), clip=8.0, mode=mode)
    w = be.Windower(100, 25, 16, normalizer=norm)
    out = w.push(np.full((200, 16), 255, np.uint8))
    assert len(out) == 5
    want = 8.0 if mode == "fixed" else 0.0  # (255-100)/10 clips; zero variance -> 0
    assert (out.data == want).all()
    assert norm.saturated == 5 * 100 * 16
    assert norm.nonfinite == 0


@pytest.mark.parametrize(
    "dtype,values",
    [
        (np.uint8, [0, 255]),
        (np.uint16, [0, 65535]),
        (np.float32, [np.finfo(np.float32).max, -np.finfo(np.float32).max,
                      np.finfo(np.float32).tiny, 1e-45, 0.0]),
    ],
)
@pytest.mark.parametrize("mode", ["fixed", "zscore"])
def test_values_at_dtype_limits(be, dtype, values, mode):
    rng = np.random.default_rng(2)
    x = rng.choice(np.array(values, dtype=dtype), size=(3, 64, 5))
    # A scale of 1e-30 turns float32 max into +Inf halfway: it must clip, not leak.
    norm = be.Normalizer(np.zeros(5), np.full(5, 1e-30), clip=4.0, mode=mode, adc_max=None)
    y = norm(x)
    assert y.dtype == np.float32 and np.isfinite(y).all() and (np.abs(y) <= 4.0).all()
    if mode == "fixed":
        np.testing.assert_array_equal(np.sign(y), np.sign(x.astype(np.float64)))
        assert (y[x >= 1] == 4.0).all()
    ry = ref.Normalizer(np.zeros(5), np.full(5, 1e-30), clip=4.0, mode=mode, adc_max=None)(x)
    np.testing.assert_allclose(y, ry, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mode", ["fixed", "zscore"])
def test_nan_and_inf_frames(be, mode):
    rng = np.random.default_rng(3)
    x = rng.normal(50, 5, (40, 3)).astype(np.float32)
    x[5] = np.nan
    x[6] = np.inf
    x[7] = -np.inf
    x[8, 1] = np.nan
    norm = be.Normalizer(np.full(3, 50.0), np.full(3, 5.0), clip=3.0, mode=mode)
    w = be.Windower(40, 40, 3, normalizer=norm)
    y = w.push(x).data[0]
    assert (y[5] == 0).all() and (y[6] == 3.0).all() and (y[7] == -3.0).all()
    assert y[8, 1] == 0
    assert norm.nonfinite == 3 * 3 + 1
    if mode == "zscore":
        # Statistics come from the finite values only.
        fin = np.isfinite(x)
        for t in range(3):
            v = x[fin[:, t], t].astype(np.float64)
            want = np.clip((v - v.mean()) / v.std(), -3, 3)
            np.testing.assert_allclose(y[fin[:, t], t], want, rtol=1e-5, atol=1e-6)


def test_large_offset_tiny_signal_zscore(be):
    # 1e7 with a few-ulp signal in float32; a float32 or one-pass E[x²]-E[x]² z-score
    # would return noise or zeros here.
    rng = np.random.default_rng(4)
    k = rng.integers(-4, 5, (1000, 16)).astype(np.float64)
    x = (1e7 + k).astype(np.float32)
    assert np.array_equal(x.astype(np.float64) - 1e7, k)  # representable exactly
    y = be.Normalizer(np.zeros(16), np.ones(16), mode="zscore", clip=100.0)(x)
    np.testing.assert_allclose(y, _zscore_exact(k), rtol=1e-6, atol=1e-6)


def test_running_stats_large_offset_tiny_noise(be):
    rng = np.random.default_rng(5)
    noise = rng.normal(0, 1e-2, (20000, 4))
    x = 1e7 + noise
    dev = x - 1e7  # exact: x and 1e7 are within a factor of two (Sterbenz)
    want = dev.var(axis=0)
    naive = (x * x).mean(axis=0) - x.mean(axis=0) ** 2
    assert np.max(np.abs(naive / want - 1)) > 1e-3  # the trap is real
    s = be.RunningStats(4)
    for chunk in np.array_split(x, 7):
        s.update(chunk)
    np.testing.assert_allclose(s.var, want, rtol=1e-9)
    np.testing.assert_allclose(s.mean - 1e7, dev.mean(axis=0), rtol=0, atol=1e-9)


def test_running_stats_over_1e9_frames(be):
    """1e9 frames of drifting taxels, as 122071 block summaries, against the closed form.

    Frame i of taxel t reads a[t] + c[t] * i. A block of B frames starting at frame
    j*B has mean a + c*(jB + (B-1)/2) and m2 = c² B(B²-1)/12; with c a power of two
    and B = 2**13 the block means are exact in float64, even on a 1e7 offset, so any
    error is the merge's. It must reproduce mean a + c(N-1)/2 and var c²(N²-1)/12.
    """
    K, B, T = 122_071, 8192, 4
    N = K * B  # 1.000006e9
    a = np.array([0.0, 128.0, 1e7, -5.0])
    c = np.array([2.0**-28, 2.0**-20, 2.0**-28, 0.0])
    j = np.arange(K, dtype=np.float64)[:, None]
    means = a + c * (j * B + (B - 1) / 2)
    m2 = np.broadcast_to(c * c * (B * (B * B - 1) / 12), (K, T))
    s = be.RunningStats(T)
    s.merge_blocks(np.full(K, B), means, m2)
    assert (s.counts == N).all()
    for t in range(T):
        at, ct = Fraction(float(a[t])), Fraction(float(c[t]))
        mean_exact = at + ct * Fraction(N - 1, 2)
        var_exact = ct * ct * Fraction(N * N - 1, 12)
        assert s.mean[t] == pytest.approx(float(mean_exact), rel=1e-12, abs=1e-12)
        assert s.var[t] == pytest.approx(float(var_exact), rel=1e-10, abs=1e-30)


def test_running_stats_self_merge_doubles_to_1e9(be):
    rng = np.random.default_rng(6)
    block = rng.integers(0, 256, (1000, 16)).astype(np.uint8)
    s = be.RunningStats(16)
    s.update(block)
    for _ in range(20):  # 1000 * 2**20 ≈ 1.05e9 frames
        s.merge(s)
    assert s.count == 1000 * 2**20
    b = block.astype(np.float64)
    np.testing.assert_allclose(s.mean, b.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(s.var, b.var(axis=0), rtol=1e-10)


def test_stride_larger_than_window(be):
    x = np.arange(60 * 2, dtype=np.float32).reshape(60, 2)
    w = be.Windower(5, 12, 2)
    out = [w.push(x[i : i + 7]) for i in range(0, 60, 7)]
    ends = np.concatenate([o.end for o in out])
    assert ends.tolist() == [5, 17, 29, 41, 53]
    data = np.concatenate([o.data for o in out])
    for e, win in zip(ends, data, strict=True):
        np.testing.assert_array_equal(win, x[e - 5 : e])


@pytest.mark.parametrize("length,stride", [(1, 1), (1, 3), (7, 1)])
def test_length_one_and_stride_one(be, length, stride):
    x = np.random.default_rng(7).integers(0, 65535, (50, 3)).astype(np.uint16)
    w = be.Windower(length, stride, 3)
    got = [w.push(f) for f in x]  # one frame per push, the daemon's smallest chunk
    ends = np.concatenate([g.end for g in got])
    assert ends.tolist() == list(range(length, 51, stride))
    data = np.concatenate([g.data for g in got])
    for e, win in zip(ends, data, strict=True):
        np.testing.assert_array_equal(win, x[e - length : e].astype(np.float32))


def test_window_longer_than_any_realistic_one(be):
    L, T = 200_000, 16  # 4.4 minutes at 750 Hz; TacNet uses 1000
    rng = np.random.default_rng(8)
    x = rng.integers(0, 256, (L + 10, T)).astype(np.uint8)
    w = be.Windower(L, 5, T)
    out = [w.push(x[i : i + 65536]) for i in range(0, L + 10, 65536)]
    got = [o for o in out if len(o)]
    assert [o.end.tolist() for o in got] == [[L, L + 5, L + 10]]
    np.testing.assert_array_equal(got[0].data[2], x[10:].astype(np.float32))


def test_gap_flags_only_the_windows_that_span_it(be):
    w = be.Windower(4, 2, 1)
    a = w.push(np.arange(6, dtype=np.uint8)[:, None])
    w.mark_gap()
    b = w.push(np.arange(6, 12, dtype=np.uint8)[:, None])
    assert a.end.tolist() == [4, 6] and not a.spans_gap.any()
    # Windows [4..8) and [6..10) hold frames from both sides of the gap at 6? [6..10) does not.
    assert b.end.tolist() == [8, 10, 12]
    assert b.spans_gap.tolist() == [True, False, False]


def test_reset_starts_a_fresh_stream(be):
    w = be.Windower(3, 3, 2)
    w.push(np.ones((5, 2), np.uint8))
    w.mark_gap()
    w.reset()
    assert w.frames_pushed == 0
    out = w.push(np.full((3, 2), 7, np.uint8))
    assert out.end.tolist() == [3] and not out.spans_gap.any()
    assert (out.data == 7).all()


def test_zscore_window_beyond_2_20_frames_with_an_outlier_first(be):
    # Past 2**20 frames the one-pass shifted variance can no longer bound its own
    # cancellation and the C core takes a true second pass; either way: exact.
    n = (1 << 20) + 150_000
    rng = np.random.default_rng(9)
    x = rng.normal(0, 1e-3, (1, n, 1)).astype(np.float32)
    x[0, 0, 0] = 1e3
    y = be.Normalizer([0.0], [1.0], mode="zscore", clip=1e4, adc_max=None)(x)
    np.testing.assert_allclose(y[0], _zscore_exact(x[0]), rtol=1e-5, atol=1e-5)


def test_float64_windows_keep_a_tiny_signal_on_a_large_offset(be):
    rng = np.random.default_rng(10)
    noise = rng.normal(0, 1e-2, (2, 500, 3))
    x = 1e7 + noise
    x[1, 0, 2] = np.nan  # the shift is the first *finite* value
    norm = be.Normalizer(np.zeros(3), np.ones(3), mode="zscore", clip=50.0, adc_max=255)
    y = norm(x)
    assert y.dtype == np.float32 and np.isfinite(y).all()
    np.testing.assert_allclose(y[0], _zscore_exact(x[0] - 1e7), rtol=1e-5, atol=1e-5)
    col = x[1, 1:, 2] - 1e7
    np.testing.assert_allclose(y[1, 1:, 2], (col - col.mean()) / col.std(), rtol=1e-5, atol=1e-5)
    assert y[1, 0, 2] == 0.0
    assert (norm.nonfinite, norm.saturated) == (1, 2 * 500 * 3 - 1)  # counted on raw values
