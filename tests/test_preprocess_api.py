"""The Python face of preprocessing: backend, version smoke, validation, serialisation."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tactedge
from tactedge import preprocess as pp
from tactedge.errors import ConfigError, PreprocessError
from tactedge.preprocess import reference as ref

ROOT = Path(__file__).resolve().parents[1]

def test_public_names_come_from_the_live_backend():
    assert tactedge.Windower is pp.Windower
    assert tactedge.Normalizer is pp.Normalizer
    assert tactedge.RunningStats is pp.RunningStats
    assert pp.BACKEND in ("c", "numpy")


FORCED_NUMPY = os.environ.get("TACTEDGE_BACKEND", "").strip().lower() == "numpy"


@pytest.mark.skipif(FORCED_NUMPY, reason="TACTEDGE_BACKEND=numpy")
def test_c_core_is_the_default_and_reports_its_compiled_version():
    core = pytest.importorskip("tactedge._core")
    assert pp.BACKEND == "c"
    header = (ROOT / "csrc" / "tactedge_core.h").read_text()
    compiled_in = int(re.search(r"#define TE_VERSION (\d+)", header).group(1))
    assert core.lib.te_version() == compiled_in == pp.CORE_VERSION
    assert core.ffi.string(core.lib.te_version_string()).decode() == "tactedge-core 1.0.0"
    assert sorted(n for n in vars(core) if not n.startswith("_")) == ["ffi", "lib"]


def _run(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    base = {k: v for k, v in os.environ.items() if k != "TACTEDGE_BACKEND"}
    return subprocess.run(
        [sys.executable, "-W", "always", "-c", code],
        capture_output=True, text=True, check=True, env={**base, **env},
    )


def test_missing_core_falls_back_to_numpy_with_a_warning():
    code = (
        "import sys; sys.modules['tactedge._core'] = None\n"
        "import tactedge.preprocess as p; print(p.BACKEND)\n"
    )
    out = _run(code)
    assert out.stdout.strip() == "numpy"
    assert "RuntimeWarning" in out.stderr and "numpy reference" in out.stderr


def test_backend_can_be_forced_to_numpy_silently():
    out = _run("import tactedge.preprocess as p; print(p.BACKEND)", TACTEDGE_BACKEND="numpy")
    assert out.stdout.strip() == "numpy"
    assert "RuntimeWarning" not in out.stderr


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(length=0, stride=1, taxels=16),
        dict(length=10, stride=0, taxels=16),
        dict(length=10, stride=1, taxels=0),
        dict(length=10.5, stride=1, taxels=16),
        dict(length=True, stride=1, taxels=16),
    ],
)
def test_windower_refuses_nonsense(be, kwargs):
    with pytest.raises(ConfigError):
        be.Windower(**kwargs)


def test_windower_refuses_an_impossible_length(be):
    with pytest.raises(ConfigError, match="exceeds"):
        be.Windower(2**60, 1, 16)


def test_windower_refuses_a_mismatched_normalizer(be):
    with pytest.raises(ConfigError, match="taxels"):
        be.Windower(10, 1, 16, normalizer=be.Normalizer(np.zeros(4), np.ones(4)))


@pytest.mark.parametrize(
    "frames",
    [
        np.zeros((3, 15), np.uint8),
        np.zeros((3, 16), np.int32),
        np.zeros((3, 16), np.int8),
        np.zeros((2, 3, 16), np.uint8),
        np.zeros((), np.uint8),
        np.array([["a"] * 16]),
    ],
)
def test_push_refuses_bad_frames_and_loses_nothing(be, frames):
    w = be.Windower(2, 1, 16)
    w.push(np.ones((1, 16), np.uint8))
    with pytest.raises(PreprocessError):
        w.push(frames)
    assert w.frames_pushed == 1
    out = w.push(np.full((1, 16), 2, np.uint8))  # the stream goes on untouched
    assert out.end.tolist() == [2]
    np.testing.assert_array_equal(out.data[0, :, 0], [1.0, 2.0])


def test_push_accepts_a_single_frame_noncontiguous_and_float64(be):
    w = be.Windower(3, 1, 4)
    w.push(np.arange(4, dtype=np.uint16))
    w.push(np.arange(8, dtype=np.float32).reshape(4, 2).T[:1])  # a strided view
    out = w.push(np.array([[1e40, 0, 0, 0]]))  # float64 beyond float32: +Inf, kept raw
    assert out.data.shape == (1, 3, 4) and out.data[0, 2, 0] == np.inf
    empty = w.push(np.empty((0, 4), np.uint8))
    assert empty.data.shape == (0, 3, 4) and len(empty) == 0


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(scale=[1.0, 0.0]), "zero scale"),
        (dict(scale=[1.0, -2.0]), "> 0"),
        (dict(scale=[1.0, np.nan]), "finite"),
        (dict(scale=[1.0, np.inf]), "finite"),
        (dict(scale=[1.0, 1e-39]), "reciprocal"),
        (dict(scale=[1.0, 1e-50]), "zero scale"),  # 0 once narrowed to float32
        (dict(offset=[0.0, np.inf]), "offset"),
        (dict(offset=[0.0, 1e39]), "offset"),  # Inf once narrowed to float32
        (dict(offset=[0.0]), "one length"),
        (dict(clip=0.0), "clip"),
        (dict(clip=float("nan")), "clip"),
        (dict(clip="wide"), "clip"),
        (dict(mode="minmax"), "mode"),
        (dict(adc_max=0), "adc_max"),
        (dict(adc_max=25.5), "adc_max"),
    ],
)
def test_normalizer_refuses_nonsense(be, kwargs, match):
    args = dict(offset=[0.0, 0.0], scale=[1.0, 1.0]) | kwargs
    with pytest.raises(ConfigError, match=match):
        be.Normalizer(**args)


def test_normalizer_checks_its_input_and_out(be):
    norm = be.Normalizer(np.zeros(4), np.ones(4))
    with pytest.raises(PreprocessError, match="taxels"):
        norm(np.zeros((10, 5), np.float32))
    with pytest.raises(PreprocessError):
        norm(np.zeros(4, np.float32))
    with pytest.raises(PreprocessError, match="out"):
        norm(np.zeros((10, 4), np.float32), out=np.zeros((10, 4), np.float64))
    y = np.empty((2, 10, 4), np.float32)
    assert norm(np.ones((2, 10, 4), np.uint8), out=y) is y and (y == 1).all()


def test_normalizer_round_trips_through_json(be):
    norm = be.Normalizer(np.linspace(0, 1, 16) / 3, np.linspace(1, 2, 16) / 7, clip=5.5,
                         mode="zscore", adc_max=4095)
    d = json.loads(json.dumps(norm.to_dict()))
    assert set(d) == {"mode", "offset", "scale", "clip", "adc_max"}
    back = be.Normalizer.from_dict(d)
    np.testing.assert_array_equal(back.offset, norm.offset)
    np.testing.assert_array_equal(back.scale, norm.scale)
    assert (back.clip, back.mode, back.adc_max) == (5.5, "zscore", 4095)
    x = np.random.default_rng(0).normal(0, 1, (3, 20, 16)).astype(np.float32)
    np.testing.assert_array_equal(back(x), norm(x))
    for bad in ({"offset": [0.0]}, {"offset": [0.0], "scale": [1.0], "shift": 1}, [1, 2]):
        with pytest.raises(ConfigError):
            be.Normalizer.from_dict(bad)


def test_fit_gives_per_taxel_mean_and_std_and_survives_dead_taxels(be):
    rng = np.random.default_rng(1)
    x = rng.integers(0, 256, (6, 200, 4)).astype(np.uint8)
    x[:, :, 2] = 17  # a dead taxel
    norm = be.Normalizer.fit(x, clip=6.0)
    flat = x.reshape(-1, 4).astype(np.float64)
    np.testing.assert_allclose(norm.offset, flat.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(norm.scale[[0, 1, 3]], flat.std(axis=0)[[0, 1, 3]], rtol=1e-6)
    assert norm.scale[2] == 1.0 and norm.mode == "fixed" and norm.clip == 6.0
    y = norm(x)
    assert np.isfinite(y).all() and abs(float(y[..., 0].mean())) < 1e-3


def test_counters_count_and_reset(be):
    norm = be.Normalizer(np.zeros(2), np.ones(2), adc_max=255)
    norm(np.array([[255, 3], [255, 255]], np.uint8))
    norm(np.array([[np.nan, np.inf], [300.0, 1.0]], np.float32))
    assert (norm.saturated, norm.nonfinite) == (4, 2)
    norm.reset_counters()
    assert (norm.saturated, norm.nonfinite) == (0, 0)
    off = be.Normalizer(np.zeros(2), np.ones(2), adc_max=None)
    off(np.full((3, 2), 255, np.uint8))
    assert off.saturated == 0


def test_running_stats_interface(be):
    s = be.RunningStats(3)
    assert np.isnan(s.mean).all() and s.count == 0
    s.update(np.array([[1, 2, np.nan], [3, 4, np.nan]], np.float32))
    np.testing.assert_array_equal(s.mean[:2], [2.0, 3.0])
    np.testing.assert_array_equal(s.var[:2], [1.0, 1.0])
    np.testing.assert_array_equal(s.std[:2], [1.0, 1.0])
    assert np.isnan(s.mean[2]) and s.counts.tolist() == [2, 2, 0] and s.nonfinite == 2
    with pytest.raises(PreprocessError):
        s.update(np.zeros((2, 4)))
    with pytest.raises(PreprocessError):
        s.update(np.zeros((2, 3), np.int64))
    with pytest.raises(PreprocessError):
        s.merge_blocks([1], [[0.0, 0.0, 0.0]], [[-1.0, 0.0, 0.0]])
    with pytest.raises(PreprocessError):
        s.merge(be.RunningStats(4))
    assert s.count == 2
    s.reset()
    assert s.count == 0 and np.isnan(s.mean).all()


def test_windows_is_a_frozen_value(be):
    out = be.Windower(2, 1, 1).push(np.zeros((3, 1), np.uint8))
    assert len(out) == 2 and out.end.dtype == np.int64 and out.spans_gap.dtype == np.bool_
    with pytest.raises(AttributeError):
        out.data = None


def test_build_without_a_compiler_fails_with_a_clear_message(tmp_path):
    code = "import runpy; runpy.run_path('csrc/build_core.py')"
    env = {**os.environ, "PATH": str(tmp_path), "CC": "no-such-cc"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, env=env)
    assert out.returncode != 0
    assert "no C compiler found" in out.stderr and "TACTEDGE_BUILD_C=0" in out.stderr


def test_c_windower_with_a_numpy_normalizer_normalizes_after_emit():
    if pp.BACKEND != "c":
        pytest.skip("the C core is not built")
    x = np.random.default_rng(3).integers(0, 256, (50, 4)).astype(np.uint8)
    slow = ref.Normalizer(np.full(4, 100.0), np.full(4, 30.0), mode="zscore")
    fused = pp.Normalizer(np.full(4, 100.0), np.full(4, 30.0), mode="zscore")
    a = pp.Windower(10, 5, 4, normalizer=slow).push(x)
    b = pp.Windower(10, 5, 4, normalizer=fused).push(x)
    np.testing.assert_allclose(a.data, b.data, rtol=1e-5, atol=1e-6)
    assert slow.saturated == fused.saturated


def test_one_normalizer_shared_by_threads_and_windowers(be):
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(4)
    xs = [rng.normal(0, 1 + i, (2, 300, 16)).astype(np.float32) for i in range(8)]
    norm = be.Normalizer(np.zeros(16), np.ones(16), mode="zscore")
    want = [norm(x) for x in xs]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda x: norm(x), xs * 4))
    for g, w in zip(got, want * 4, strict=True):
        np.testing.assert_array_equal(g, w)
    # Two windowers fusing one normalizer keep separate state.
    frames = rng.integers(0, 256, (400, 16)).astype(np.uint8)
    w1, w2 = be.Windower(300, 100, 16, normalizer=norm), be.Windower(300, 50, 16, normalizer=norm)
    with ThreadPoolExecutor(2) as pool:
        r1, r2 = pool.map(lambda w: w.push(frames), (w1, w2))
    np.testing.assert_array_equal(r1.data[0], norm(frames[:300]))
    np.testing.assert_array_equal(r2.data[2], norm(frames[100:400]))


def test_fit_on_a_subnormal_spread_stays_usable(be):
    x = np.zeros((1, 4, 2), np.float32)
    x[0, ::2, 0] = 1e-40  # std 5e-41: subnormal in float32
    norm = be.Normalizer.fit(x)
    assert norm.scale[0] == 1.0 and np.isfinite(norm(x)).all()


def test_read_only_and_foreign_byte_order_inputs_are_taken_as_they_are(be):
    x = np.random.default_rng(5).integers(0, 4096, (30, 4)).astype(np.uint16)
    ro = x.copy()
    ro.setflags(write=False)  # e.g. a read-only memmap of a dataset
    swapped = x.astype(">u2")
    norm = be.Normalizer(np.full(4, 2048.0), np.full(4, 500.0), adc_max=4095)
    want = be.Windower(10, 10, 4, normalizer=norm).push(x).data
    for arr in (ro, swapped):
        got = be.Windower(10, 10, 4, normalizer=norm).push(arr).data
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(norm(arr.reshape(3, 10, 4)), want)
    s = be.RunningStats(4)
    s.update(swapped)
    np.testing.assert_allclose(s.mean, x.mean(axis=0))


def test_c_core_refuses_bad_calls_with_status_codes():
    core = pytest.importorskip("tactedge._core")
    ffi, lib = core.ffi, core.lib
    ring = np.zeros(2 * 4 * 2, np.float32)
    w = ffi.new("te_windower *")
    assert lib.te_windower_count(w, 1) == lib.TE_ESTATE  # never initialised
    assert lib.te_windower_init(w, 0, 1, 2, ffi.from_buffer("float[]", ring)) == lib.TE_EINVAL
    assert lib.te_windower_init(w, 4, 1, 2, ffi.from_buffer("float[]", ring)) == lib.TE_OK
    frames = np.zeros((4, 2), np.uint8)
    out = np.zeros((1, 4, 2), np.float32)
    ends, gaps = np.zeros(1, np.int64), np.zeros(1, np.uint8)
    args = (ffi.from_buffer("float[]", out), 1, ffi.from_buffer("int64_t[]", ends),
            ffi.from_buffer("uint8_t[]", gaps), ffi.NULL, ffi.NULL)
    src = ffi.from_buffer("char[]", frames)
    assert lib.te_windower_push(w, src, 99, 4, *args) == lib.TE_EDTYPE
    assert lib.te_windower_push(w, src, lib.TE_F64, 4, *args) == lib.TE_EDTYPE
    too_small = (args[0], 0, *args[2:])
    assert lib.te_windower_push(w, src, lib.TE_U8, 4, *too_small) == lib.TE_ESIZE
    assert w.count == 0  # refused calls consume nothing
    assert lib.te_windower_push(w, src, lib.TE_U8, 4, *args) == 1 and ends[0] == 4
    norm = ffi.new("te_norm *")  # zeroed: no parameters at all
    counts = ffi.new("te_counts *")
    x = np.zeros((1, 4, 2), np.float32)
    assert lib.te_normalize(norm, ffi.from_buffer("char[]", x), lib.TE_F32, 1, 4,
                            ffi.from_buffer("float[]", out), counts) == lib.TE_EINVAL
    n, sh, mean, m2 = (np.zeros(2, np.int64), np.zeros(2), np.zeros(2), np.zeros(2))
    state = (ffi.from_buffer("int64_t[]", n), ffi.from_buffer("double[]", sh),
             ffi.from_buffer("double[]", mean), ffi.from_buffer("double[]", m2))
    bad = np.array([[1, 1], [2, -1]], np.int64)
    assert lib.te_stats_merge(2, *state, ffi.from_buffer("int64_t[]", bad),
                              ffi.from_buffer("double[]", np.ones((2, 2))),
                              ffi.from_buffer("double[]", np.zeros((2, 2))), 2) == lib.TE_EINVAL
    assert (n == 0).all() and (mean == 0).all()  # nothing merged before the refusal
