"""Classifier: normalization, streaming with gaps, hot reload that never breaks serving."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from runtime_bundles import ListSource, make_metadata, model_bytes, write_bundle

from tactedge.errors import BundleCorruptError, BundleGeometryError, ConfigError
from tactedge.frame import FrameBatch
from tactedge.geometry import SensorGeometry
from tactedge.runtime.classifier import Classifier, softmax

L, STRIDE, T = 20, 5, 16



def frames(start: int, n: int, lost_first: int = 0, seed: int = 0) -> FrameBatch:
    rng = np.random.default_rng(seed + start)
    seq = np.arange(start, start + n, dtype=np.int64)
    lost = np.zeros(n, np.int64)
    if n:
        lost[0] = lost_first
    return FrameBatch(
        seq=seq,
        t_device=seq * 1333,
        t_host=np.full(n, time.monotonic()),
        taxels=rng.integers(0, 256, (n, T), dtype=np.uint8),
        lost_before=lost,
    )


@pytest.fixture
def bundle_path(tmp_path: Path) -> Path:
    return write_bundle(tmp_path / "a.onnx")


def test_predict_applies_the_bundles_normalization(bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    raw = np.random.default_rng(1).integers(0, 256, (5, L, T), dtype=np.uint8)
    logits, emb = clf.predict(raw)
    assert logits.shape == (5, 3) and emb.shape == (5, 4)
    x = clf.normalizer(raw.astype(np.float32))
    want_logits, want_emb = clf.bundle.run(x.reshape(5, 1, L, T))
    np.testing.assert_allclose(logits, want_logits, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(emb, want_emb, rtol=1e-5, atol=1e-5)
    # One window without the batch axis is the same as a batch of one.
    np.testing.assert_allclose(clf.predict(raw[0])[0], logits[:1], rtol=1e-5, atol=1e-5)
    raw.setflags(write=False)
    clf.predict(raw)  # the caller's array is never written to


def test_predict_refuses_wrong_shapes(bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    for shape in [(2, L + 1, T), (2, L, T - 1), (L,), (1, 1, L, T)]:
        with pytest.raises(ConfigError, match="expected raw windows"):
            clf.predict(np.zeros(shape, np.uint8))


def test_softmax_is_stable() -> None:
    p = softmax(np.array([[1000.0, 0.0, -1000.0], [0.0, 0.0, 0.0]]))
    assert np.all(np.isfinite(p))
    np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=1e-6)
    assert p[0, 0] == pytest.approx(1.0) and p[1, 1] == pytest.approx(1 / 3)


def test_stream_contiguous(bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    src = ListSource([frames(0, 37), frames(37, 63)])  # 100 frames across two batches
    stream = clf.stream(src)
    preds = list(stream)
    assert len(preds) == (100 - L) // STRIDE + 1
    assert [p.seq_end for p in preds] == list(range(L - 1, 100, STRIDE))
    assert [p.t_end for p in preds] == [s * 1333 for s in range(L - 1, 100, STRIDE)]
    for p in preds:
        assert p.label == clf.class_names[p.index]
        assert p.probabilities.sum() == pytest.approx(1.0, rel=1e-5)
        assert p.confidence == pytest.approx(float(p.probabilities.max()))
        assert p.latency_ms >= p.inference_ms >= 0
    assert stream.stats.frames == 100 and stream.stats.predictions == len(preds)
    assert stream.stats.dropped_gap == 0 and stream.stats.gaps == 0
    # The stream gives the same answers as predict() on the same raw windows.
    raw = np.concatenate([b.taxels for b in src.batches])
    logits, _ = clf.predict(np.stack([raw[s - L + 1 : s + 1] for s in range(L - 1, 100, STRIDE)]))
    np.testing.assert_allclose(
        np.stack([p.probabilities for p in preds]), softmax(logits), rtol=1e-4, atol=1e-6
    )


def test_stream_never_classifies_a_window_across_a_gap(bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    # Frames 0..49, then 7 lost (50..56), then 57..126 — the gap inside one batch.
    first, second = frames(0, 50), frames(57, 70, lost_first=7)
    src = ListSource([FrameBatch.concat([first, second]), FrameBatch.empty(T)])
    stream = clf.stream(src)
    preds = list(stream)
    for p in preds:
        start = p.seq_end - L + 1
        assert p.seq_end < 50 or start >= 57, f"window {start}..{p.seq_end} spans the gap"
    s = stream.stats
    assert s.gaps == 1 and s.lost_frames == 7 and s.frames == 120
    assert s.windows == s.predictions + s.dropped_gap
    assert any(p.seq_end < 50 for p in preds) and any(p.seq_end >= 57 + L - 1 for p in preds)


def test_gap_at_a_batch_boundary_is_honoured(bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    src = ListSource([frames(0, 30), frames(40, 40, lost_first=10)])
    stream = clf.stream(src, stride=1)
    preds = list(stream)
    assert all(p.seq_end < 30 or p.seq_end - L + 1 >= 40 for p in preds)
    assert stream.stats.gaps == 1 and stream.stats.lost_frames == 10
    assert [p.seq_end for p in preds][-1] == 79


def test_stream_refuses_a_skin_of_the_wrong_geometry(bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    with pytest.raises(BundleGeometryError, match="3×4"):
        clf.stream(ListSource([], geometry=SensorGeometry(rows=3, cols=4)))
    with pytest.raises(ConfigError):
        clf.stream(ListSource([]), stride=0)


def test_corrupt_reload_leaves_the_old_model_serving(tmp_path: Path, bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    raw = np.random.default_rng(2).integers(0, 256, (3, L, T), dtype=np.uint8)
    before, _ = clf.predict(raw)
    data = model_bytes(seed=5)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(BundleCorruptError):
        clf.reload(bad)
    other_geometry = write_bundle(
        tmp_path / "g.onnx", make_metadata(geometry=SensorGeometry(rows=2, cols=8))
    )
    np.testing.assert_array_equal(clf.predict(raw)[0], before)
    assert clf.bundle.path == bundle_path
    # A good bundle is swapped in and answers differently (other weights).
    good = write_bundle(tmp_path / "good.onnx", seed=5)
    clf.reload(good)
    assert clf.bundle.path == good
    assert not np.allclose(clf.predict(raw)[0], before)
    clf.reload(other_geometry)  # loads fine on its own
    assert clf.metadata.geometry.rows == 2


def test_stream_picks_up_a_reload_between_batches(tmp_path: Path, bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    good = write_bundle(tmp_path / "good.onnx", seed=5)

    def batches() -> Iterator[FrameBatch]:
        yield frames(0, 40)
        clf.reload(good)
        yield frames(40, 40)

    class Src:
        geometry = SensorGeometry()

        def __iter__(self) -> Iterator[FrameBatch]:
            return batches()

    stream = clf.stream(Src())
    preds = list(stream)
    assert stream.stats.reloads_seen == 1
    assert [p.seq_end for p in preds] == list(range(L - 1, 80, STRIDE))  # window history kept


def test_stream_over_a_lossy_sim_skin_drops_gap_spanning_windows(tmp_path: Path) -> None:
    import itertools

    from tactedge.sources import open_sensor

    clf = Classifier.load(write_bundle(tmp_path / "m.onnx", make_metadata(length=50, stride=10)))
    url = "sim://?material=1&seed=1&speed=max&faults=drop@40,drop@100"
    with open_sensor(url) as skin:
        stream = clf.stream(skin)
        preds = list(itertools.islice(stream, 30))
        lost = skin.counters.lost
    s = stream.stats
    assert len(preds) == 30 and s.predictions == 30
    assert s.gaps == 2 and s.lost_frames == lost > 0
    # Windows of the last batch may be computed but not yet consumed when islice stops.
    assert s.dropped_gap > 0 and s.windows >= s.predictions + s.dropped_gap
    seqs = [p.seq_end for p in preds]
    assert seqs == sorted(seqs)


def test_reload_checks_the_geometry_before_the_swap(tmp_path: Path, bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    other = write_bundle(
        tmp_path / "g.onnx", make_metadata(geometry=SensorGeometry(rows=2, cols=8))
    )
    with pytest.raises(BundleGeometryError, match="2×8"):
        clf.reload(other, geometry=SensorGeometry())
    assert clf.bundle.path == bundle_path  # the old model still serves
    good = write_bundle(tmp_path / "good.onnx", seed=5)
    clf.reload(good, geometry=SensorGeometry())
    assert clf.bundle.path == good


def test_a_stream_never_swaps_in_a_model_its_source_cannot_feed(
    tmp_path: Path, bundle_path: Path
) -> None:
    clf = Classifier.load(bundle_path)
    other = write_bundle(
        tmp_path / "g.onnx", make_metadata(geometry=SensorGeometry(rows=2, cols=8))
    )
    good = write_bundle(tmp_path / "good.onnx", seed=5)
    stream = clf.stream(ListSource([]))
    digest = clf.bundle.digest

    def poll_batch(start: int) -> list:  # type: ignore[type-arg]
        return list(stream._process(frames(start, 40)))

    first = poll_batch(0)
    clf.reload(other)  # no geometry given: the classifier takes it, the stream must not
    kept = poll_batch(40)
    assert stream.stats.reloads_refused == 1 and stream.model.path == bundle_path
    assert {p.model for p in first + kept} == {digest}
    assert [p.seq_end for p in first + kept] == list(range(L - 1, 80, STRIDE))
    clf.reload(good)
    after = poll_batch(80)
    assert {p.model for p in after} == {clf.bundle.digest} != {digest}
    assert stream.stats.reloads_refused == 1


class _ReadSource:
    """A FrameSource-like stand-in with read(timeout): None in the list is a timeout."""

    geometry = SensorGeometry()

    def __init__(self, batches: list[FrameBatch | None]) -> None:
        self.batches = list(batches)
        self.timeouts: list[float] = []

    def read(self, timeout: float | None = None) -> FrameBatch:
        self.timeouts.append(-1.0 if timeout is None else timeout)
        b = self.batches.pop(0) if self.batches else None
        return frames(0, 0) if b is None else b

    def __iter__(self) -> Iterator[FrameBatch]:
        while self.batches:
            yield self.read(None)


def test_poll_gives_control_back_on_a_timeout(bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    src = _ReadSource([None, frames(0, 40), None, None, frames(40, 40)])
    stream = clf.stream(src)
    got = [stream.poll(0.05) for _ in range(6)]
    assert [len(g) for g in got] == [0, 5, 0, 0, 8, 0]
    assert src.timeouts == [0.05] * 6
    # The same windows as plain iteration over the same frames.
    it = list(clf.stream(ListSource([frames(0, 40), frames(40, 40)])))
    assert [p.seq_end for g in got for p in g] == [p.seq_end for p in it]
    assert stream.stats.predictions == 13 and stream.stats.frames == 80


def test_poll_needs_a_source_that_can_read(bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    with pytest.raises(ConfigError, match="read"):
        clf.stream(ListSource([])).poll(0.1)


def test_every_prediction_names_its_model(tmp_path: Path, bundle_path: Path) -> None:
    import hashlib

    clf = Classifier.load(bundle_path)
    assert clf.bundle.digest == hashlib.sha256(bundle_path.read_bytes()).hexdigest()
    preds = list(clf.stream(ListSource([frames(0, 40)])))
    assert preds and {p.model for p in preds} == {clf.bundle.digest}
    assert {p.model for p in clf.classify(np.zeros((2, L, T), np.uint8))} == {clf.bundle.digest}


def test_a_sealed_bundle_is_named_by_its_integrity_digest() -> None:
    from tactedge.runtime.bundle import Bundle, default_model_path

    bundle = Bundle.load(default_model_path())
    sealed = bundle.metadata.report.get("integrity")
    assert isinstance(sealed, dict)
    assert bundle.digest == sealed["sha256"] and len(bundle.digest) == 64


def test_prepare_changes_nothing_until_the_swap(tmp_path: Path, bundle_path: Path) -> None:
    clf = Classifier.load(bundle_path)
    raw = np.random.default_rng(4).integers(0, 256, (2, L, T), dtype=np.uint8)
    before, _ = clf.predict(raw)
    good = write_bundle(tmp_path / "good.onnx", seed=5)
    prepared = clf.prepare(good, geometry=SensorGeometry())
    assert clf.bundle.path == bundle_path  # prepared, not served
    np.testing.assert_array_equal(clf.predict(raw)[0], before)
    wide = make_metadata(geometry=SensorGeometry(rows=2, cols=8))
    other = write_bundle(tmp_path / "g.onnx", wide)
    with pytest.raises(BundleGeometryError, match="2×8"):
        clf.prepare(other, geometry=SensorGeometry())
    with pytest.raises(ConfigError, match="prepare"):
        clf.swap(good)  # type: ignore[arg-type]
    assert clf.swap(prepared).class_names == clf.class_names
    assert clf.bundle.path == good
    assert not np.allclose(clf.predict(raw)[0], before)
