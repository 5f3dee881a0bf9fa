"""The C baseline tracker against its numpy twin: bit for bit, on ordinary and extreme input."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from tactedge import preprocess
from tactedge.errors import ConfigError, PreprocessError
from tactedge.preprocess import baseline_reference as _baseline_ref

pytestmark = pytest.mark.skipif(preprocess.BACKEND != "c", reason="the C core is not built")


def params(taxels: int, **kw: Any) -> dict[str, Any]:
    p: dict[str, Any] = {
        "offset": np.linspace(30, 60, taxels), "inv_scale": 1 / np.linspace(10, 20, taxels),
        "frame_threshold": 0.5, "rate_hz": 750.0, "rate_digits_per_s": 0.5, "tau_s": 4.0,
        "hold_s": 0.2, "band_digits": 12.0, "update_hz": 50.0,
    }
    p.update(kw)
    return p


def pair(reference: npt.ArrayLike, **kw: Any) -> tuple[Any, Any]:
    ref = np.asarray(reference, np.float64)
    p = params(ref.size, **kw)
    return preprocess.BaselineTracker(ref, **p), _baseline_ref.BaselineTracker(ref, **p)


def assert_same(c: Any, r: Any) -> None:
    assert np.array_equal(c.baseline, r.baseline)
    assert c.counters() == r.counters()
    assert c.state == r.state


def stream(rng: np.random.Generator, n: int, taxels: int, dtype: Any) -> npt.NDArray[Any]:
    """Idle stretches, presses (some light, on a few taxels) and steps of the level."""
    level = 20 + np.zeros((n, taxels))
    t = 0
    while t < n:
        span = int(rng.integers(1, 3000))
        kind = rng.integers(4)
        if kind == 1:
            level[t : t + span] += 60
        elif kind == 2:
            level[t : t + span, : max(1, taxels // 4)] += 30
        elif kind == 3:
            level[t:] += rng.normal(0, 3)
        t += span
    x = level + rng.normal(0, 0.7, (n, taxels))
    if np.dtype(dtype).kind == "u":
        return np.clip(np.rint(x), 0, np.iinfo(dtype).max).astype(dtype)
    return x.astype(dtype)


def chunks(rng: np.random.Generator, n: int) -> list[tuple[int, int]]:
    cuts = np.sort(rng.choice(np.arange(1, n), size=min(n - 1, 40), replace=False))
    b = [0, *cuts.tolist(), n]
    return list(zip(b[:-1], b[1:], strict=True))


@pytest.mark.parametrize("acquire_s", [0.0, 0.3])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
@pytest.mark.parametrize("taxels", [1, 3, 16, 60])
def test_c_and_numpy_agree_bit_for_bit(dtype: Any, taxels: int, acquire_s: float) -> None:
    rng = np.random.default_rng(taxels)
    x = stream(rng, 20_000, taxels, dtype)
    c, r = pair(np.full(taxels, 20.0) + rng.normal(0, 2, taxels), acquire_s=acquire_s)
    for a, b in chunks(rng, x.shape[0]):
        yc, yr = c.push(x[a:b]), r.push(x[a:b])
        assert yc.dtype == yr.dtype == np.float32
        assert np.array_equal(yc, yr)
        if rng.random() < 0.05:
            c.reset()
            r.reset()
    assert_same(c, r)
    assert c.acquired == r.acquired
    assert c.updates > 0 and c.contact_blocks > 0 and c.hold_blocks > 0
    # a light press on a quarter of the taxels: the band, not the gate (one taxel: the gate)
    assert (c.band_skips > 0) == (taxels > 1)


@pytest.mark.parametrize(
    "kw",
    [
        {"hold_s": 0.0},
        {"update_hz": 750.0},  # a block of one frame
        {"update_hz": 0.5},  # 1500 frames per block
        {"tau_s": 1e-6},  # alpha 1: the step bound alone
        {"rate_digits_per_s": 1e9},  # the average alone
        {"frame_threshold": -1e30},  # always contact
        {"band_digits": 1e-9},
    ],
)
def test_agreement_at_extreme_parameters(kw: dict[str, Any]) -> None:
    rng = np.random.default_rng(1)
    x = stream(rng, 6000, 16, np.float32)
    c, r = pair(np.full(16, 20.0), **kw)
    for a, b in chunks(rng, x.shape[0]):
        assert np.array_equal(c.push(x[a:b]), r.push(x[a:b]))
    assert_same(c, r)


def test_agreement_on_extreme_values() -> None:
    rng = np.random.default_rng(2)
    x = stream(rng, 9000, 16, np.float32)
    x[100:4000:13, 2] = np.nan
    x[500:600, 4] = np.inf
    x[700:800, 5] = -np.inf
    x[1000:1500, 6] = 3e38
    x[2000:2500, 7] = -3e38
    x[3000:3100] = 1e-40  # subnormal
    x[5000:9000, 8] = -1e6  # a taxel far below: a steady negative deviation
    c, r = pair(np.full(16, 20.0))
    for a, b in chunks(rng, x.shape[0]):
        yc, yr = c.push(x[a:b]), r.push(x[a:b])
        assert np.array_equal(yc, yr, equal_nan=True)
    assert_same(c, r)
    assert np.all(np.isfinite(c.drift))
    # float64 input is narrowed as the windower narrows it (beyond float32: ±Inf)
    big = np.full((30, 16), 1e300)
    assert np.array_equal(c.push(big), r.push(big))


def test_windower_fuses_the_tracker() -> None:
    rng = np.random.default_rng(3)
    x = stream(rng, 12_000, 16, np.uint8)
    norm = preprocess.Normalizer(np.full(16, 40.0), np.full(16, 15.0))
    c, r = pair(np.full(16, 20.0))
    _, r2 = pair(np.full(16, 20.0))
    fused = preprocess.Windower(1000, 250, 16, normalizer=norm, frame_threshold=0.5, tracker=c)
    assert fused._tr_c != preprocess.ffi.NULL  # type: ignore[attr-defined]  # the fused path
    # a numpy tracker in front of the C windower, and the tracker run by hand
    front = preprocess.Windower(1000, 250, 16, normalizer=norm, frame_threshold=0.5, tracker=r)
    plain = preprocess.Windower(1000, 250, 16, normalizer=norm, frame_threshold=0.5)
    windows = 0
    for a, b in chunks(rng, x.shape[0]):
        wf, wr, wp = fused.push(x[a:b]), front.push(x[a:b]), plain.push(r2.push(x[a:b]))
        assert np.array_equal(wf.data, wr.data) and np.array_equal(wf.data, wp.data)
        if len(wf):
            assert wf.frames_above is not None and wr.frames_above is not None
            assert np.array_equal(wf.frames_above, wr.frames_above)
        windows += len(wf)
    assert windows == 45
    assert_same(c, r)


def test_refusals() -> None:
    with pytest.raises(ConfigError, match="1-D of one length"):
        pair(np.zeros((2, 2)))
    with pytest.raises(ConfigError, match="finite"):
        pair([np.nan, 1.0])
    with pytest.raises(ConfigError, match="band_digits"):
        pair([1.0], band_digits=0.0)
    c, _ = pair(np.zeros(4))
    with pytest.raises(PreprocessError, match=r"\[n, 4\]"):
        c.push(np.zeros((3, 5), np.uint8))
    with pytest.raises(PreprocessError, match="uint8, uint16 or float32"):
        c.push(np.zeros((3, 4), np.int32))
    with pytest.raises(ConfigError, match="BaselineTracker of 16"):
        preprocess.Windower(10, 5, 16, tracker=c)
