"""The contact gate's statistic fused into the C windower, and the C softmax.

The C core counts, per window, the frames whose taxel mean exceeds the gate's
threshold while it emits the window; the reference is ``ContactGate.in_contact``
(numpy: ``x.mean(axis=-1, dtype=float32) > threshold``). The verdicts must be the
same on every window, including frames whose statistic sits exactly on the
threshold or one float32 step from it.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from tactedge import preprocess as pp
from tactedge.errors import ConfigError
from tactedge.preprocess import reference as ref
from tactedge.runtime.classifier import softmax
from tactedge.runtime.contact import ContactGate

C_CORE = pp.BACKEND == "c" and os.environ.get("TACTEDGE_BACKEND", "") != "numpy"
needs_c = pytest.mark.skipif(not C_CORE, reason="the C core is not live")


def _windows(rng: np.random.Generator, m: int, length: int, taxels: int) -> np.ndarray:
    """Normalized-looking windows over several magnitudes (rounding differs with scale)."""
    scale = rng.choice([1e-3, 0.3, 1.0, 7.0, 1e3], size=(m, 1, 1))
    x = rng.standard_normal((m, length, taxels)) * scale + rng.standard_normal((m, 1, 1))
    return x.astype(np.float32)


def _c_frames_above(x: np.ndarray, threshold: float) -> np.ndarray:
    ffi, lib = pp.ffi, pp.lib  # type: ignore[attr-defined]
    out = np.empty(x.shape[0], np.int64)
    with np.errstate(over="ignore"):
        thr = float(np.float32(threshold))
    rc = lib.te_frames_above(ffi.from_buffer("float[]", x), x.shape[0], x.shape[1], x.shape[2],
                             thr, ffi.from_buffer("int64_t[]", out))
    assert rc == 0
    return out


@needs_c
@pytest.mark.parametrize("taxels", [1, 3, 7, 8, 9, 16, 17, 64, 129, 300])
def test_c_frame_means_equal_numpy_bit_for_bit_at_thresholds_on_the_statistic(taxels: int
                                                                                ) -> None:
    rng = np.random.default_rng(taxels)
    x = _windows(rng, 12, 50, taxels)
    stat = ref.frame_means(x)
    # thresholds on the statistic's own values and one float32 step either side: a
    # frame mean computed in any other order would land on the other side of some
    picks = rng.choice(stat.ravel(), 8)
    thresholds = [float(t) for p in picks
                  for t in (p, np.nextafter(p, np.float32(np.inf)),
                            np.nextafter(p, np.float32(-np.inf)))]
    thresholds += [0.0, -0.0, 1e-30, -5.0, 1e30, 1e300, -1e300]
    for t in thresholds:
        with np.errstate(over="ignore"):
            want = np.count_nonzero(stat > t, axis=1)
        np.testing.assert_array_equal(_c_frames_above(x, t), want, err_msg=f"threshold {t!r}")
        np.testing.assert_array_equal(ref.frames_above(x, t), want)


def test_a_threshold_between_float32_neighbours_is_rounded_as_numpy_compares() -> None:
    x = np.full((1, 4, 16), 0.1, np.float32)  # every frame mean is float32(0.1)
    just_below = float(np.float32(0.1)) - 1e-12  # rounds to float32(0.1): not above
    assert ref.frames_above(x, just_below)[0] == 0
    w = pp.Windower(4, 4, 16, frame_threshold=just_below)
    assert w.push(x[0]).frames_above.tolist() == [0]
    w.frame_threshold = float(np.nextafter(np.float32(0.1), np.float32(0)))
    assert w.push(x[0]).frames_above.tolist() == [4]


@pytest.mark.parametrize("mode", ["fixed", "zscore"])
def test_the_fused_count_gives_the_gates_verdict_on_every_window(mode: str) -> None:
    rng = np.random.default_rng(5)
    L, S, T = 200, 25, 16
    norm = pp.Normalizer(offset=[100.0] * T, scale=[40.0] * T, mode=mode)
    # contact comes and goes; the level drifts so frames straddle the threshold
    level = np.repeat(rng.uniform(0, 220, 20), 400)[:, None]
    frames = np.clip(level + rng.normal(0, 25, (8000, T)), 0, 255).astype(np.uint8)
    probe = pp.Windower(L, S, T, normalizer=norm).push(frames).data
    stat = ref.frame_means(probe).ravel()
    kinds = set()
    for threshold in (float(np.median(stat)), float(stat[1234]), float(stat[77]), -0.3, 0.7):
        w = pp.Windower(L, S, T, normalizer=norm, frame_threshold=threshold)
        out = [w.push(frames[i : i + 37]) for i in range(0, len(frames), 37)]
        data = np.concatenate([o.data for o in out])
        counts = np.concatenate([o.frames_above for o in out if len(o)])
        np.testing.assert_array_equal(counts, ref.frames_above(data, threshold))
        for min_fraction in (0.95, 0.5):
            gate = ContactGate(frame_threshold=threshold, min_fraction=min_fraction)
            verdict = gate.in_contact(data)
            np.testing.assert_array_equal(gate.in_contact_counts(counts, L), verdict)
            assert [gate.in_contact_count(int(c), L) for c in counts] == verdict.tolist()
            kinds.update(verdict.tolist())
    assert kinds == {True, False}  # both kinds of window were met


def test_min_fraction_boundary_is_the_same_float64_comparison() -> None:
    gate = ContactGate(frame_threshold=0.0, min_fraction=0.95)
    L = 1000
    x = np.full((3, L, 4), -1.0, np.float32)
    x[0, :950] = 1.0  # exactly 95 %: in contact
    x[1, :949] = 1.0  # one frame short
    x[2] = 1.0
    counts = ref.frames_above(x, 0.0)
    assert counts.tolist() == [950, 949, 1000]
    assert gate.in_contact(x).tolist() == gate.in_contact_counts(counts, L).tolist() == [
        True, False, True]


def test_frame_threshold_is_validated_and_none_turns_the_count_off() -> None:
    for bad in (float("nan"), float("inf"), "0.5", True):
        with pytest.raises(ConfigError):
            pp.Windower(10, 5, 4, frame_threshold=bad)  # type: ignore[arg-type]
    w = pp.Windower(4, 4, 2, frame_threshold=0.5)
    assert w.push(np.ones((4, 2), np.float32)).frames_above.tolist() == [4]
    w.frame_threshold = None
    assert w.push(np.ones((4, 2), np.float32)).frames_above is None
    # the numpy twin behaves the same
    r = ref.Windower(4, 4, 2, frame_threshold=0.5)
    assert r.push(np.ones((4, 2), np.float32)).frames_above.tolist() == [4]


def test_softmax_argmax_agrees_with_the_numpy_softmax() -> None:
    rng = np.random.default_rng(3)
    for scale in (0.01, 1.0, 30.0, 300.0):
        z = (rng.standard_normal((500, 36)) * scale).astype(np.float32)
        want = softmax(z)
        for impl in (pp.softmax_argmax, ref.softmax_argmax):
            probs, best = impl(z)
            np.testing.assert_allclose(probs, want, rtol=1e-6, atol=1e-30)
            assert best == want.argmax(axis=1).tolist()
    for row in z[:20]:  # one row, the daemon's case (the argmax is the C return value)
        probs, best = pp.softmax_argmax(row[None].copy(), inplace=True)
        np.testing.assert_allclose(probs[0], softmax(row[None])[0], rtol=1e-6, atol=1e-30)
        assert best == [int(softmax(row[None])[0].argmax())]
    z = rng.standard_normal((4, 5)).astype(np.float32)
    probs, _ = pp.softmax_argmax(z)
    assert probs is not z  # a copy unless asked
    same, _ = pp.softmax_argmax(z, inplace=True)
    assert same is z and np.allclose(z.sum(axis=1), 1.0)


def test_softmax_argmax_follows_numpy_on_ties_and_non_finite_logits() -> None:
    rows = [[1.0, 3.0, 3.0], [np.nan, 1.0, 2.0], [1.0, np.nan, 2.0], [np.inf, 1.0, 2.0],
            [1.0, np.inf, np.inf], [-np.inf] * 3, [0.0, 0.0, 0.0]]
    z = np.array(rows, np.float32)
    with np.errstate(invalid="ignore"):
        want = softmax(z)
    for impl in (pp.softmax_argmax, ref.softmax_argmax):
        probs, best = impl(z)
        np.testing.assert_allclose(probs, want, rtol=1e-6, equal_nan=True)
        assert best == want.argmax(axis=1).tolist()
    assert pp.softmax_argmax(np.zeros((0, 3), np.float32))[1] == []
