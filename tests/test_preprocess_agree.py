"""The C core and its numpy twin agree: windows, normalization, statistics."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tactedge import preprocess as pp
from tactedge.errors import ConfigError
from tactedge.preprocess import reference as ref

pytestmark = pytest.mark.skipif(pp.BACKEND != "c", reason="the C core is not built")

DTYPES = [np.uint8, np.uint16, np.float32]


def _frames(rng: np.random.Generator, n: int, taxels: int, dtype: type) -> np.ndarray:
    if dtype is np.float32:
        x = rng.normal(100.0, 40.0, (n, taxels)).astype(np.float32)
        if n:
            # Sprinkle the values a real stream can carry: NaN, ±Inf, huge, subnormal.
            specials = np.array([np.nan, np.inf, -np.inf, 3e38, -3e38, 1e-45, 0.0], np.float32)
            mask = rng.random((n, taxels)) < 0.05
            x[mask] = rng.choice(specials, size=int(mask.sum()))
        return x
    hi = np.iinfo(dtype).max
    return rng.integers(0, hi, (n, taxels), endpoint=True).astype(dtype)


def _pair(mode: str | None, taxels: int, rng: np.random.Generator, adc_max: int | None):
    if mode is None:
        return None, None
    off = rng.normal(50, 30, taxels)
    sc = rng.uniform(0.5, 40, taxels)
    clip = float(rng.uniform(0.5, 10))
    return (
        pp.Normalizer(off, sc, clip=clip, mode=mode, adc_max=adc_max),
        ref.Normalizer(off, sc, clip=clip, mode=mode, adc_max=adc_max),
    )


def _same(a: np.ndarray, b: np.ndarray, mode: str | None) -> None:
    if mode == "zscore":
        # float64 statistics summed in the same order; allow float32 rounding.
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    else:
        np.testing.assert_array_equal(a, b)


@given(
    seed=st.integers(0, 2**32 - 1),
    taxels=st.integers(1, 20),
    length=st.integers(1, 40),
    stride=st.integers(1, 50),
    dtype=st.sampled_from(DTYPES),
    mode=st.sampled_from([None, "fixed", "zscore"]),
    adc_max=st.sampled_from([None, 255, 1000]),
    steps=st.lists(
        st.tuples(st.integers(0, 70), st.sampled_from(["", "gap", "reset"])), max_size=6
    ),
)
def test_windower_c_matches_numpy(seed, taxels, length, stride, dtype, mode, adc_max, steps):
    rng = np.random.default_rng(seed)
    nc, nr = _pair(mode, taxels, rng, adc_max)
    wc = pp.Windower(length, stride, taxels, normalizer=nc)
    wr = ref.Windower(length, stride, taxels, normalizer=nr)
    for n, action in steps:
        if action == "gap":
            wc.mark_gap()
            wr.mark_gap()
        elif action == "reset":
            wc.reset()
            wr.reset()
        x = _frames(rng, n, taxels, dtype)
        before = x.copy()
        a, b = wc.push(x), wr.push(x)
        np.testing.assert_array_equal(x, before)  # input untouched
        assert a.data.shape == b.data.shape == (len(b), length, taxels)
        assert a.data.flags.c_contiguous and a.data.flags.owndata
        np.testing.assert_array_equal(a.end, b.end)
        np.testing.assert_array_equal(a.spans_gap, b.spans_gap)
        _same(a.data, b.data, mode)
        assert wc.frames_pushed == wr.frames_pushed
        if mode is not None:
            assert np.isfinite(a.data).all()
    if nc is not None:
        assert (nc.nonfinite, nc.saturated) == (nr.nonfinite, nr.saturated)


@given(
    seed=st.integers(0, 2**32 - 1),
    shape=st.tuples(st.integers(0, 4), st.integers(1, 50), st.integers(1, 17)),
    dtype=st.sampled_from([*DTYPES, np.float64]),
    mode=st.sampled_from(["fixed", "zscore"]),
)
def test_normalizer_c_matches_numpy(seed, shape, dtype, mode):
    rng = np.random.default_rng(seed)
    m, length, taxels = shape
    nc, nr = _pair(mode, taxels, rng, 255)
    if dtype is np.float64:
        x = _frames(rng, m * length, taxels, np.float32).astype(np.float64) * 1e3
    else:
        x = _frames(rng, m * length, taxels, dtype)
    x = x.reshape(m, length, taxels)
    a, b = nc(x), nr(x)
    _same(a, b, mode)
    assert np.isfinite(a).all()
    assert (nc.nonfinite, nc.saturated) == (nr.nonfinite, nr.saturated)
    # In place, on a float32 window: same result.
    if dtype is np.float32 and m:
        y = x.copy()
        nc(y, out=y)
        _same(y, a, mode)


finite32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
scale32 = st.floats(
    min_value=float(np.float32(3e-38)), max_value=float(np.finfo(np.float32).max), width=32
)


@given(
    x=hnp.arrays(
        np.float32,
        st.tuples(st.integers(1, 3), st.integers(1, 12), st.just(3)),
        elements=st.floats(width=32, allow_nan=True, allow_infinity=True),
    ),
    offset=st.lists(finite32, min_size=3, max_size=3),
    scale=st.lists(scale32, min_size=3, max_size=3),
    clip=st.floats(min_value=1e-3, max_value=1e30),
    mode=st.sampled_from(["fixed", "zscore"]),
)
def test_no_nan_or_inf_ever_leaves_the_normalizer(x, offset, scale, clip, mode):
    for cls in (pp.Normalizer, ref.Normalizer):
        try:
            norm = cls(offset, scale, clip=clip, mode=mode)
        except ConfigError:
            return  # a reciprocal beyond float32 is refused, as documented
        y = norm(x)
        assert np.isfinite(y).all()
        assert (np.abs(y) <= norm.clip).all()
    c, r = pp.Normalizer(offset, scale, clip=clip, mode=mode), ref.Normalizer(
        offset, scale, clip=clip, mode=mode
    )
    yc, yr = c(x), r(x)
    if mode == "fixed":
        np.testing.assert_array_equal(yc, yr)
    else:
        np.testing.assert_allclose(yc, yr, rtol=1e-5, atol=1e-5 * norm.clip)
    assert c.nonfinite == r.nonfinite == int((~np.isfinite(x)).sum())


@given(
    seed=st.integers(0, 2**32 - 1),
    taxels=st.integers(1, 17),
    chunks=st.lists(st.integers(0, 200), min_size=1, max_size=5),
    dtype=st.sampled_from([*DTYPES, np.float64]),
    loc=st.sampled_from([0.0, 128.0, 1e7]),
)
def test_running_stats_c_matches_numpy(seed, taxels, chunks, dtype, loc):
    rng = np.random.default_rng(seed)
    sc, sr = pp.RunningStats(taxels), ref.RunningStats(taxels)
    seen = []
    for n in chunks:
        if np.dtype(dtype).kind == "f":
            x = (loc + rng.normal(0, 3, (n, taxels))).astype(dtype)
            if n:
                x[rng.random((n, taxels)) < 0.03] = np.nan
        else:
            x = _frames(rng, n, taxels, dtype)
        sc.update(x)
        sr.update(x)
        seen.append(x.astype(np.float64))
    allx = np.concatenate(seen)
    assert sc.count == sr.count == allx.shape[0]
    assert sc.nonfinite == sr.nonfinite == int(np.isnan(allx).sum())
    np.testing.assert_array_equal(sc.counts, sr.counts)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN taxels: NaN expected
        want_mean = np.nanmean(allx, axis=0) if allx.size else np.full(taxels, np.nan)
        want_var = np.nanvar(allx, axis=0) if allx.size else np.full(taxels, np.nan)
    for s in (sc, sr):
        np.testing.assert_allclose(s.mean, want_mean, rtol=1e-12, atol=1e-9, equal_nan=True)
        np.testing.assert_allclose(s.var, want_var, rtol=1e-7, atol=1e-9, equal_nan=True)
