"""Contact gate: fitted at export on training windows, validated in metadata, applied in stream."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from runtime_bundles import ListSource, doc_with, make_metadata, model_bytes, write_bundle

from tactedge.errors import BundleCorruptError, ConfigError
from tactedge.frame import FrameBatch
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.classifier import Classifier
from tactedge.runtime.contact import ContactGate
from tactedge.runtime.metadata import BundleMetadata

L, STRIDE, T = 20, 5, 16
# runtime_bundles normalizes (x - 100) / 50: idle at raw 20 → -1.6, contact at 150 → +1.0.
IDLE, TOUCH = 20, 150
GATE = {"frame_threshold": -0.5, "min_fraction": 0.95, "statistic": "mean_normalized"}



def sweeps(levels: list[tuple[int, int]]) -> FrameBatch:
    """Frames at constant raw levels (plus noise): ``[(level, n_frames), ...]``."""
    rng = np.random.default_rng(0)
    parts = [np.clip(lv + rng.normal(0, 3, (n, T)), 0, 255) for lv, n in levels]
    taxels = np.concatenate(parts).astype(np.uint8)
    n = taxels.shape[0]
    seq = np.arange(n, dtype=np.int64)
    return FrameBatch(seq=seq, t_device=seq * 1333, t_host=np.full(n, time.monotonic()),
                      taxels=taxels, lost_before=np.zeros(n, np.int64))


def gated(tmp_path: Path, gate: dict[str, Any] | None = GATE) -> Classifier:
    return Classifier.load(write_bundle(tmp_path / "g.onnx", make_metadata(contact=gate)))


# 40 idle, 60 touching, 40 idle frames: windows end at 20, 25, ..., 140.
STREAM = [(IDLE, 40), (TOUCH, 60), (IDLE, 40)]
ENDS = np.arange(L, 141, STRIDE)
IN_CONTACT = (ENDS - L >= 40) & (ENDS <= 100)  # the window lies within the touching frames


def test_idle_windows_are_counted_not_classified(tmp_path: Path) -> None:
    clf = gated(tmp_path)
    stream = clf.stream(ListSource([sweeps(STREAM)]))
    preds = list(stream)
    assert stream.stats.windows == len(ENDS)
    assert stream.stats.no_contact == int((~IN_CONTACT).sum()) > 0
    assert stream.stats.predictions == len(preds) == int(IN_CONTACT.sum()) > 0
    assert [p.seq_end + 1 for p in preds] == list(ENDS[IN_CONTACT])
    assert all(p.label is not None and p.index >= 0 for p in preds)


def test_emit_no_contact_yields_every_window_in_time_order(tmp_path: Path) -> None:
    clf = gated(tmp_path)
    stream = clf.stream(ListSource([sweeps(STREAM)]), emit_no_contact=True)
    preds = list(stream)
    assert [p.seq_end + 1 for p in preds] == list(ENDS)
    for p, touching in zip(preds, IN_CONTACT, strict=True):
        if touching:
            assert p.label in clf.class_names and p.probabilities.shape == (3,)
        else:
            assert (p.label, p.index, p.confidence, p.probabilities.size) == (None, -1, 0.0, 0)
    assert stream.stats.predictions == int(IN_CONTACT.sum())
    assert stream.stats.no_contact == int((~IN_CONTACT).sum())


def test_bundle_without_gate_streams_as_before(tmp_path: Path) -> None:
    clf = gated(tmp_path, gate=None)
    assert clf.contact_gate is None and clf.metadata.contact is None
    assert "contact" not in clf.metadata.to_dict()
    stream = clf.stream(ListSource([sweeps(STREAM)]), emit_no_contact=True)
    preds = list(stream)
    assert len(preds) == stream.stats.predictions == len(ENDS)
    assert stream.stats.no_contact == 0
    raw = sweeps(STREAM).taxels
    windows = np.stack([raw[e - L : e] for e in ENDS])
    logits, _ = clf.predict(windows)
    assert [p.index for p in preds] == list(logits.argmax(1))
    assert clf.in_contact(windows).all()


def test_in_contact_and_predict_on_explicit_windows(tmp_path: Path) -> None:
    clf = gated(tmp_path)
    raw = sweeps(STREAM).taxels
    windows = np.stack([raw[e - L : e] for e in ENDS])
    np.testing.assert_array_equal(clf.in_contact(windows), IN_CONTACT)
    logits, _ = clf.predict(windows)  # predict stays ungated
    assert logits.shape == (len(ENDS), 3)


def test_fit_windows_threshold_from_the_data() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 1.0, (30, L, T)).astype(np.float32)
    gate = ContactGate.fit_windows(x)
    stat = x.mean(axis=2, dtype=np.float64).ravel()
    low, mid = np.percentile(stat, 0.5), np.median(stat)
    assert gate.frame_threshold == pytest.approx(low - 0.25 * (mid - low), abs=1e-5)
    assert gate.fit["frames"] == 30 * L and gate.fit["train_windows_in_contact"] == 1.0
    assert ContactGate.from_dict(gate.to_dict()) == gate
    with pytest.raises(ConfigError):
        ContactGate.fit_windows(x[:0])


@pytest.mark.parametrize(
    "bad",
    [
        {**GATE, "frame_threshold": "low"},
        {**GATE, "frame_threshold": True},
        {**GATE, "min_fraction": 0.0},
        {**GATE, "min_fraction": 1.5},
        {**GATE, "statistic": "max"},
        {**GATE, "extra": 1},
        {"frame_threshold": -0.5},
        [1, 2],
        {**GATE, "fit": "x"},
    ],
)
def test_metadata_refuses_a_bad_gate(bad: Any) -> None:
    with pytest.raises(BundleCorruptError, match="contact"):
        make_metadata(contact=bad)
    text = doc_with(make_metadata(), contact=bad)
    with pytest.raises(BundleCorruptError, match="contact"):
        BundleMetadata.from_json(text)
    with pytest.raises(BundleCorruptError):
        Bundle.from_bytes(model_bytes(make_metadata(), metadata_text=text))


def test_gate_needs_fixed_normalization() -> None:
    meta = make_metadata()
    norm = {**meta.normalization, "mode": "zscore"}
    with pytest.raises(BundleCorruptError, match="fixed"):
        BundleMetadata.from_json(doc_with(meta, normalization=norm, contact=GATE))


def test_metadata_round_trips_the_gate() -> None:
    meta = make_metadata(contact=GATE)
    back = BundleMetadata.from_json(meta.to_json())
    assert back.contact == GATE and back.contact_gate == ContactGate.from_dict(GATE)


@pytest.mark.slow
def test_export_fits_the_gate_on_the_training_split() -> None:
    pytest.importorskip("torch")
    from export_runs import built

    from tactedge.export.pipeline import prepare_run

    b = built()
    meta = Bundle.load(b.int8).metadata
    assert meta.contact is not None
    gate = meta.contact_gate
    assert gate is not None and gate.fit["source"].endswith(":train")
    run = prepare_run(b.run)
    assert run.calib_source.endswith(":train")
    want = ContactGate.fit_windows(run.calib_x[:, 0])
    assert gate.frame_threshold == pytest.approx(want.frame_threshold, abs=1e-5)
    assert gate.fit["windows"] == run.calib_x.shape[0]
    # Every training window passes its own gate; the idle level (raw 0) does not.
    clf = Classifier.load(b.int8)
    assert clf.in_contact(np.zeros((1, *clf.bundle.metadata.input_shape[2:]), np.uint8)).sum() == 0


def test_after_a_reload_that_changes_only_the_gate_the_stream_follows_it(tmp_path: Path) -> None:
    clf = gated(tmp_path)
    first, second = sweeps(STREAM), sweeps(STREAM)
    second = FrameBatch(seq=second.seq + 140, t_device=second.t_device, t_host=second.t_host,
                        taxels=second.taxels, lost_before=second.lost_before)
    stream = clf.stream(ListSource([first, second]), emit_no_contact=True)
    before = [next(stream) for _ in range(len(ENDS))]
    assert [p.label is not None for p in before] == IN_CONTACT.tolist()
    # the same window and normalization, a gate nothing passes: the windower is kept
    closed = {**GATE, "frame_threshold": 5.0}
    clf.reload(write_bundle(tmp_path / "closed.onnx", make_metadata(contact=closed)))
    after = list(stream)
    assert after and all(p.label is None for p in after)
    assert stream.stats.no_contact == int((~IN_CONTACT).sum()) + len(after)


def test_stream_verdicts_equal_the_gate_on_the_same_windows_across_gaps(tmp_path: Path) -> None:
    from tactedge.preprocess import Normalizer, Windower

    clf = gated(tmp_path)
    gate = clf.contact_gate
    assert gate is not None
    rng = np.random.default_rng(4)
    # levels straddling the threshold (normalized -0.5 is raw 75), in chunks, one gap
    levels = np.repeat(rng.choice([60, 72, 74, 75, 76, 78, 90], 60), 9)
    taxels = np.clip(levels[:, None] + rng.normal(0, 2, (levels.size, T)), 0, 255)
    n = levels.size
    seq = np.arange(n, dtype=np.int64)
    lost = np.zeros(n, np.int64)
    lost[300] = 3
    batch = FrameBatch(seq=seq, t_device=seq * 1333, t_host=np.full(n, time.monotonic()),
                       taxels=taxels.astype(np.uint8), lost_before=lost)
    chunks = [FrameBatch(seq=batch.seq[a:a + 7], t_device=batch.t_device[a:a + 7],
                         t_host=batch.t_host[a:a + 7], taxels=batch.taxels[a:a + 7],
                         lost_before=batch.lost_before[a:a + 7]) for a in range(0, n, 7)]
    stream = clf.stream(ListSource(chunks), emit_no_contact=True)
    got = [(p.seq_end, p.label is not None) for p in stream]
    # the reference: the same windows through the numpy gate (split at the gap)
    norm = Normalizer.from_dict(clf.metadata.normalization)
    want = []
    for a, b in ((0, 300), (300, n)):
        w = Windower(L, STRIDE, T, normalizer=norm)
        out = w.push(batch.taxels[a:b])
        verdict = gate.in_contact(out.data)
        want += [(a + int(e) - 1, bool(v)) for e, v in zip(out.end, verdict, strict=True)]
    assert got == want and {v for _, v in got} == {True, False}
