"""The live stream's per-window path allocates no buffer (issue 28): the windower hands
back its own buffers and the model is called through a binding into buffers the stream
keeps, so a classified window costs only the Prediction it hands out."""

from __future__ import annotations

import time
import tracemalloc
from collections.abc import Iterator

import numpy as np
import pytest

import tactedge.preprocess as pp
from tactedge.frame import FrameBatch
from tactedge.geometry import SensorGeometry
from tactedge.runtime import stream as stream_module
from tactedge.runtime.bundle import Bundle, default_model_path
from tactedge.runtime.classifier import Classifier
from tactedge.runtime.stream import PredictionStream

# The claim is the C backend's: the numpy twin accepts reuse=True and still allocates.
pytestmark = pytest.mark.skipif(pp.BACKEND != "c", reason="the numpy twin allocates")


class _Replay:
    """Prebuilt batches, read one at a time (nothing is made per read)."""

    geometry = SensorGeometry()

    def __init__(self, batches: list[FrameBatch]) -> None:
        self.batches = batches
        self.i = 0

    def read(self, timeout: float | None = None) -> FrameBatch:
        self.i += 1
        return self.batches[self.i - 1]

    def __iter__(self) -> Iterator[FrameBatch]:
        while self.i < len(self.batches):
            yield self.read()


def _batches(n: int, size: int, taxels: int) -> list[FrameBatch]:
    rng = np.random.default_rng(0)
    out = []
    for b in range(n):
        seq = np.arange(b * size, (b + 1) * size, dtype=np.int64)
        # pressed well above the no-contact level, so that every window is classified
        taxels_ = rng.integers(150, 250, (size, taxels), dtype=np.uint8)
        out.append(FrameBatch(seq=seq, t_device=seq * 1333, t_host=np.full(size, time.monotonic()),
                              taxels=taxels_, lost_before=np.zeros(size, np.int64)))
    return out


def _peaks(stream: PredictionStream, polls: int) -> tuple[list[int], int]:
    """Per poll, the most memory traced at once above what was live before it; and the
    windows classified."""
    peaks, classified = [], 0
    tracemalloc.start()
    try:
        for _ in range(polls):
            before = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            classified += len(stream.poll(0.0))
            peaks.append(tracemalloc.get_traced_memory()[1] - before)
    finally:
        tracemalloc.stop()
    return peaks, classified


@pytest.fixture(scope="module")
def shipped() -> Classifier:
    return Classifier(Bundle.from_bytes(default_model_path().read_bytes()))


def _stream(clf: Classifier, warm: int, polls: int) -> PredictionStream:
    meta = clf.metadata
    stride = meta.window.stride
    batches = _batches(warm + polls, stride, meta.geometry.taxels)
    stream = clf.stream(_Replay(batches))
    for _ in range(warm):
        stream.poll(0.0)
    assert stream.stats.predictions > 0  # warmed up through the same path
    return stream


def test_a_classified_window_allocates_no_buffer(shipped: Classifier) -> None:
    meta = shipped.metadata
    window_bytes = meta.window.length * meta.geometry.taxels * 4
    warm = meta.window.length // meta.window.stride + 3
    stream = _stream(shipped, warm, 40)
    peaks, classified = _peaks(stream, 40)
    assert classified == 40  # one window a batch, each classified (not gated away)
    # What a window costs is its Prediction (probabilities of K classes and a few
    # Python objects): far under one window's data, or one embedding's.
    assert max(peaks) < window_bytes / 8, peaks


def test_the_measurement_sees_a_window_sized_buffer(shipped: Classifier,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """The same path with the binding and the windower's buffers turned off: each window
    then allocates its data and the model's outputs, and the measurement above sees it."""
    meta = shipped.metadata
    window_bytes = meta.window.length * meta.geometry.taxels * 4
    warm = meta.window.length // meta.window.stride + 3
    stream = _stream(shipped, warm, 10)
    monkeypatch.setattr(stream_module, "_bound_for", lambda bound, serving: (serving, None))
    stream._windower.reuse = False
    peaks, classified = _peaks(stream, 10)
    assert classified == 10
    assert min(peaks) >= window_bytes, peaks


def test_a_reusing_windower_gives_the_same_windows_and_keeps_no_backlog() -> None:
    """``Windower(reuse=True)``: the same windows as a fresh buffer each push; the buffers
    are reused while pushes complete no more windows than before, and a backlog larger
    than ``REUSE_MAX`` windows gets buffers of its own (one stall holds no memory)."""
    from tactedge.preprocess import Windower
    from tactedge.preprocess.cbackend import REUSE_MAX

    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (4000, 16), dtype=np.uint8)
    plain, reusing = Windower(50, 10, 16), Windower(50, 10, 16, reuse=True)

    def push(a: int, b: int) -> tuple[int, int]:
        w0, w1 = plain.push(frames[a:b]), reusing.push(frames[a:b])
        assert np.array_equal(w0.data, w1.data) and np.array_equal(w0.end, w1.end)
        assert np.array_equal(w0.spans_gap, w1.spans_gap)
        return len(w1), int(w1.data.__array_interface__["data"][0])

    assert push(0, 60)[0] == 2  # windows ending at 50 and 60: buffers for two
    kept = push(60, 70)
    assert kept[0] == 1 and push(70, 80) == kept  # the same buffer, push after push
    n, where = push(80, 80 + 10 * (REUSE_MAX + 5))
    assert n == REUSE_MAX + 5 and where != kept[1]  # the backlog: buffers of its own
    assert push(3000, 3010) == kept
    bufs = reusing._bufs
    assert bufs is not None and len(bufs[1]) == 2  # still two windows' worth kept
