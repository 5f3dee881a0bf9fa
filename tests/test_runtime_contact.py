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
