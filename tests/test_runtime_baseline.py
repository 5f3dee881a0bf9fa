"""Baseline tracking: the bundle key, the goals of the tracker, and the stream applying it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from runtime_bundles import ListSource, make_metadata, write_bundle

from tactedge.errors import BundleCorruptError, ConfigError
from tactedge.frame import FrameBatch
from tactedge.preprocess import Normalizer, Windower
from tactedge.preprocess import baseline_reference as _baseline_ref
from tactedge.runtime.baseline import BaselineTracking, make_tracker, track_frames
from tactedge.runtime.classifier import Classifier
from tactedge.runtime.metadata import BundleMetadata

RATE = 750
T = 16
REF = 20.0  # the no-contact level the model was "trained" at (raw digits)
# The test bundles normalize (x - 100) / 50; the gate's threshold -1.0 is 50 digits raw:
# idle (20) is far below it, a press (80) far above.
NORM = Normalizer([100.0] * T, [50.0] * T).to_dict()
GATE = {"frame_threshold": -1.0, "min_fraction": 0.95, "statistic": "mean_normalized"}
THRESHOLD = -1.0


def frames(rng: np.random.Generator, seconds: float, level: float | npt.ArrayLike
           ) -> npt.NDArray[np.uint8]:
    """Skin frames at ``level`` digits per taxel with 0.7 digits of noise, 8 bits."""
    n = int(round(seconds * RATE))
    x = np.asarray(level, np.float64) + 0.7 * rng.standard_normal((n, T))
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def tracking(**kw: Any) -> BaselineTracking:
    return BaselineTracking.from_levels([REF] * T, **kw)


def drift_of(x: npt.NDArray[Any], **kw: Any) -> npt.NDArray[np.float32]:
    """Per-frame drift the tracker removed: raw minus tracked."""
    y = track_frames(x, tracking(**kw), NORM, THRESHOLD, RATE)
    out: npt.NDArray[np.float32] = x.astype(np.float32) - y
    return out


# -- the goals -------------------------------------------------------------------------------


def test_a_long_press_moves_the_baseline_by_less_than_one_digit() -> None:
    rng = np.random.default_rng(1)
    # idle, a 60 s press of +60 digits on every taxel, idle again
    x = np.concatenate([frames(rng, 5, REF), frames(rng, 60, REF + 60), frames(rng, 5, REF)])
    d = drift_of(x)
    assert np.abs(d).max() < 1.0
    # ... and the gate is what holds it: with a gate that never sees contact the same
    # press is absorbed (the assertion above can fail)
    loose = track_frames(x, tracking(band_digits=1e6), NORM, 1e9, RATE)
    assert np.abs(x.astype(np.float32) - loose).max() > 5.0


def test_a_light_press_below_the_gate_is_held_by_the_band() -> None:
    rng = np.random.default_rng(2)
    level = np.full(T, REF)
    level[:4] += 25.0  # four taxels pressed; the frame mean stays far below the gate
    x = np.concatenate([frames(rng, 5, REF), frames(rng, 60, level)])
    assert np.abs(drift_of(x)).max() < 1.0
    assert np.abs(drift_of(x, band_digits=30.0)[-1, :4]).min() > 5.0  # without it: absorbed


def test_a_five_digit_step_is_absorbed_within_30_s_of_no_contact() -> None:
    rng = np.random.default_rng(3)
    x = np.concatenate([frames(rng, 5, REF), frames(rng, 30, REF + 5)])
    y = track_frames(x, tracking(), NORM, THRESHOLD, RATE)
    last = y[-RATE:]  # the last second: what the windower receives now
    assert np.abs(last.mean(axis=0) - REF).max() < 0.5
    # the step is bounded: after 2 s the baseline has moved at most 2 × rate
    d = x.astype(np.float32) - y
    moved = d[5 * RATE + 2 * RATE] - d[5 * RATE]
    assert moved.max() <= 2 * 0.5 + 1e-4  # float32 rounding of the frames


def test_the_start_up_calibration_takes_the_days_level_at_once() -> None:
    rng = np.random.default_rng(7)
    level = REF + np.where(rng.random(T) < 0.5, -4.0, 4.0)  # today's no-touch level
    x = np.concatenate([frames(rng, 0.5, level), frames(rng, 2, level + 60),
                        frames(rng, 1, level)])
    acq = drift_of(x, acquire_s=0.25)
    slow = drift_of(x)
    after = int(0.3 * RATE)  # the calibration's blocks and one more
    assert np.abs(acq[after] - (level - REF)).max() < 0.5  # the day's level, at once
    assert np.abs(slow[after] - (level - REF)).min() > 3.0  # the slow tracking: not yet
    # the press that follows is not taken in, and the tracking goes on slowly after it
    assert np.abs(acq[-1] - acq[after]).max() < 0.3


def test_the_status_says_whether_the_calibration_is_still_to_come() -> None:
    from tactedge.daemon.status import _baseline_status

    rng = np.random.default_rng(9)
    tr = make_tracker(tracking(acquire_s=0.25), NORM, THRESHOLD, RATE)
    assert _baseline_status(tr)["calibrating"] is True
    tr.push(frames(rng, 2, REF + 60))  # pressed: nothing calibrated
    assert _baseline_status(tr)["calibrating"] is True and tr.acquired == 0
    tr.push(frames(rng, 1.0, REF + 2))  # past the hold after the press
    assert _baseline_status(tr)["calibrating"] is False and tr.acquired == tr.acquire_blocks
    tr.reset()
    assert _baseline_status(tr)["calibrating"] is True


def test_the_start_up_calibration_waits_for_no_contact_and_restarts_on_reset() -> None:
    rng = np.random.default_rng(8)
    # the skin pressed from the first frame: nothing is calibrated while it is pressed
    x = np.concatenate([frames(rng, 3, REF + 60), frames(rng, 1, REF + 4),
                        frames(rng, 1, REF - 3)])
    y = track_frames(x, tracking(acquire_s=0.25, hold_s=0.1), NORM, THRESHOLD, RATE,
                     resets=[4 * RATE])
    d = x.astype(np.float32) - y
    assert np.abs(d[: 3 * RATE]).max() == 0.0
    assert np.abs(d[4 * RATE - 1] - 4.0).max() < 0.5  # calibrated after the press
    assert np.abs(d[-1] + 3.0).max() < 0.5  # ... and again after the reset


def test_the_hold_keeps_the_baseline_after_contact() -> None:
    rng = np.random.default_rng(4)
    # a press, then the skin reads 5 digits lower than before (released slowly): with
    # hold_s=1 nothing moves during the first second after the release
    x = np.concatenate([frames(rng, 2, REF), frames(rng, 2, REF + 60), frames(rng, 3, REF - 5)])
    d = drift_of(x, hold_s=1.0)
    release = 4 * RATE
    assert np.abs(d[release : release + int(0.95 * RATE)]).max() < 0.1
    assert d[-1].mean() < -0.5  # and it tracks once the hold is over


def test_reset_returns_to_the_reference() -> None:
    rng = np.random.default_rng(5)
    x = np.concatenate([frames(rng, 20, REF + 5), frames(rng, 1, REF + 5)])
    y = track_frames(x, tracking(), NORM, THRESHOLD, RATE, resets=[20 * RATE])
    d = x.astype(np.float32) - y
    assert d[20 * RATE - 1].mean() > 3.0
    assert np.abs(d[20 * RATE]).max() == 0.0  # the first frame after the reset


def test_non_finite_frames_never_poison_the_baseline() -> None:
    rng = np.random.default_rng(6)
    x = frames(rng, 10, REF + 3).astype(np.float32)
    x[100:5000:7, 3] = np.nan
    x[200:300, 5] = np.inf
    tr = make_tracker(tracking(), NORM, THRESHOLD, RATE)
    y = tr.push(x)
    assert np.all(np.isfinite(tr.drift))
    assert tr.contact_blocks > 0  # blocks with NaN/Inf count as contact: frozen
    assert np.isnan(y[100, 3])  # the value itself passes on, for the normalizer's policy


# -- the bundle key --------------------------------------------------------------------------


def meta_with(baseline: dict[str, Any] | None, contact: dict[str, Any] | None = GATE
              ) -> BundleMetadata:
    return make_metadata(contact=contact, baseline=baseline)


def test_absent_key_leaves_the_document_unchanged() -> None:
    meta = meta_with(None)
    assert "baseline" not in meta.to_dict()
    assert meta.baseline_tracking is None


def test_round_trip_and_defaults() -> None:
    meta = meta_with(tracking(hold_s=2.0, fit={"source": "idle.tds"}).to_dict())
    again = BundleMetadata.from_json(meta.to_json())
    assert again == meta
    assert again.baseline_tracking == tracking(hold_s=2.0, fit={"source": "idle.tds"})
    short = BundleMetadata.from_dict({**meta.to_dict(), "baseline": {
        "mode": "track", "reference": [REF] * T}})
    assert short.baseline_tracking == tracking()
    assert short.baseline_tracking.acquire_s == 0.0  # absent: no start-up calibration
    cal = meta_with(tracking(acquire_s=0.25).to_dict())
    assert BundleMetadata.from_json(cal.to_json()).baseline_tracking == tracking(acquire_s=0.25)
    assert "acquire_s" not in meta.to_dict()["baseline"]  # documents without it unchanged


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"mode": "off"}, "mode"),
        ({"reference": [REF] * (T - 1)}, "15 values, the skin 16"),
        ({"reference": [REF] * (T - 1) + [300.0]}, "within 0..255"),
        ({"reference": "20"}, "reference must be a list"),
        ({"rate_digits_per_s": 0}, "rate_digits_per_s must be > 0"),
        ({"tau_s": float("inf")}, "tau_s must be a finite"),
        ({"hold_s": -1}, "hold_s must be >= 0"),
        ({"acquire_s": -0.5}, "acquire_s must be >= 0"),
        ({"band_digits": True}, "band_digits must be a finite number"),
        ({"update_hz": 1000.0}, "exceeds the frame rate"),
        ({"spare": 1}, "unknown fields ['spare']"),
        ({"fit": []}, "fit must be an object"),
    ],
)
def test_refusals_name_the_reason(change: dict[str, Any], reason: str) -> None:
    doc = {**meta_with(None).to_dict(), "baseline": {**tracking().to_dict(), **change}}
    with pytest.raises(BundleCorruptError, match="baseline") as info:
        BundleMetadata.from_dict(doc)
    assert reason in str(info.value)


def test_missing_fields_and_missing_gate_are_refused() -> None:
    doc = {**meta_with(None).to_dict(), "baseline": {"mode": "track"}}
    with pytest.raises(BundleCorruptError, match=r"baseline lacks \['reference'\]"):
        BundleMetadata.from_dict(doc)
    with pytest.raises(BundleCorruptError, match="needs a contact gate"):
        meta_with(tracking().to_dict(), contact=None)


# -- the stream applies it -------------------------------------------------------------------


class CountingSource(ListSource):
    """A ListSource that reports a device reset (``restarts``, as FrameSource counts it)
    with batch ``reset_at``, whose frame ``gap_at`` is the first of the new boot."""

    def __init__(self, batches: list[FrameBatch], reset_at: int | None = None,
                 gap_at: int = 0) -> None:
        super().__init__(batches)
        self.reset_at, self.gap_at = reset_at, gap_at
        self.served = 0

    def __iter__(self) -> Iterator[FrameBatch]:
        for i, b in enumerate(self.batches):
            self.served += 1
            if i == self.reset_at:
                lost = b.lost_before.copy()
                lost[self.gap_at] = 1
                b = FrameBatch(b.seq, b.t_device, b.t_host, b.taxels, lost)
            yield b

    @property
    def restarts(self) -> int:
        return int(self.reset_at is not None and self.served > self.reset_at)


def batches_of(x: npt.NDArray[Any], size: int) -> list[FrameBatch]:
    out = []
    for a in range(0, x.shape[0], size):
        part = x[a : a + size]
        n = part.shape[0]
        seq = np.arange(a, a + n, dtype=np.int64)
        out.append(FrameBatch(seq, seq * 1333, seq / RATE, part, np.zeros(n, np.int64)))
    return out


def windows_offline(x: npt.NDArray[Any], meta: BundleMetadata,
                    resets: list[int] | None = None) -> npt.NDArray[np.float32]:
    tr = meta.baseline_tracking
    assert tr is not None
    y = track_frames(x, tr, meta.normalization, THRESHOLD, RATE, resets=resets)
    w = Windower(meta.window.length, meta.window.stride, T,
                 normalizer=Normalizer.from_dict(meta.normalization))
    out: npt.NDArray[np.float32] = w.push(y).data
    return out


def test_the_stream_hands_the_model_what_track_frames_gives(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    meta = meta_with(tracking().to_dict())
    clf = Classifier.load(write_bundle(tmp_path / "m.onnx", meta))
    rng = np.random.default_rng(7)
    x = np.concatenate([frames(rng, 12, REF + 4), frames(rng, 2, REF + 60), frames(rng, 4, REF)])
    seen: list[npt.NDArray[np.float32]] = []
    real = Windower.push

    def spy(self: Any, f: object) -> Any:
        out = real(self, f)
        seen.append(out.data.copy())
        return out

    monkeypatch.setattr(Windower, "push", spy)
    stream = clf.stream(CountingSource(batches_of(x, 97)), emit_no_contact=True)
    list(stream)
    got = np.concatenate([s for s in seen if len(s)])
    want = windows_offline(x, meta)
    assert got.shape == want.shape
    assert np.array_equal(got, want)
    assert stream.tracker is not None and stream.tracker.updates > 0
    # untracked, the windows differ (the assertion above can fail)
    plain = Windower(meta.window.length, meta.window.stride, T,
                     normalizer=Normalizer.from_dict(meta.normalization)).push(x).data
    assert not np.array_equal(plain, want)


def test_a_device_reset_resets_the_stream_tracker(tmp_path: Path) -> None:
    meta = meta_with(tracking().to_dict())
    clf = Classifier.load(write_bundle(tmp_path / "m.onnx", meta))
    rng = np.random.default_rng(8)
    x = frames(rng, 20, REF + 5)
    src = CountingSource(batches_of(x, 750), reset_at=15, gap_at=300)
    stream = clf.stream(src)
    list(stream)
    tr = stream.tracker
    assert tr is not None and tr.resets == 1
    # the reset comes with batch 15, at its discontinuity (frame 15 * 750 + 300): the
    # drift is what the rest of the recording makes of +5 from the reference
    fresh = make_tracker(tracking(), NORM, THRESHOLD, RATE)
    fresh.push(x[15 * 750 + 300 :])
    assert np.array_equal(tr.drift, fresh.drift)
    assert stream.stats.gaps == 1


def test_an_untracked_bundle_streams_as_before(tmp_path: Path) -> None:
    clf = Classifier.load(write_bundle(tmp_path / "m.onnx", meta_with(None)))
    stream = clf.stream(ListSource(batches_of(frames(np.random.default_rng(9), 1, REF), 100)))
    list(stream)
    assert stream.tracker is None


def test_constants_follow_the_parameters() -> None:
    k, hold, alpha, step = _baseline_ref.tracker_constants(750.0, 0.5, 4.0, 1.0, 50.0)
    assert (k, hold) == (15, 50)
    assert step == pytest.approx(0.5 * 15 / 750)
    assert alpha == pytest.approx(1 - np.exp(-15 / 3000))
    with pytest.raises(ConfigError, match="tau_s"):
        _baseline_ref.tracker_constants(750.0, 0.5, 0.0, 1.0, 50.0)


def test_a_reload_keeps_the_tracker_of_the_same_tracking(tmp_path: Path) -> None:
    meta = meta_with(tracking().to_dict())
    a = write_bundle(tmp_path / "a.onnx", meta)
    b = write_bundle(tmp_path / "b.onnx", meta, seed=1)  # other weights, same tracking
    c = write_bundle(tmp_path / "c.onnx", meta_with(tracking(hold_s=2.0).to_dict()))
    plain = write_bundle(tmp_path / "p.onnx", meta_with(None))
    clf = Classifier.load(a)
    rng = np.random.default_rng(10)
    stream = clf.stream(ListSource(batches_of(frames(rng, 30, REF + 4), 750)),
                        emit_no_contact=True)
    first = stream.tracker
    seen = []
    for i, _ in enumerate(stream):
        if i == 1000:  # 150 windows a batch: each reload is taken at a later batch
            clf.reload(b)
        elif i == 2000:
            clf.reload(c)
        elif i == 3000:
            clf.reload(plain)
        seen.append(stream.tracker)
    assert first is not None and first.updates > 0
    assert seen[1500] is first  # the same tracking: it keeps following
    assert seen[2500] is not first and seen[2500] is not None
    assert seen[2500].hold_blocks_max == 50  # hold_s 2 at 25 Hz
    assert seen[-1] is None  # a bundle without tracking: untracked from then on


def test_a_simulated_skin_reboot_resets_the_tracker(tmp_path: Path) -> None:
    from tactedge.sources import open_sensor

    meta = meta_with(tracking().to_dict())
    clf = Classifier.load(write_bundle(tmp_path / "m.onnx", meta))
    with open_sensor("sim://?material=1&seed=3&speed=max&faults=reset@3000") as src:
        stream = clf.stream(src)
        tracker = stream.tracker
        assert tracker is not None
        while src.restarts == 0 or stream.stats.frames < 6000:
            stream.poll(0.5)
        c = src.counters
        assert src.restarts == c.resets + c.reconnects == 1
        assert tracker.resets == 1 and stream.stats.gaps == 1


@pytest.mark.parametrize("reset", [True, False])
def test_a_device_reset_resets_the_capture_s_tracker(reset: bool) -> None:
    """``tactedge recalibrate --capture`` shows the bundle its frames tracked, as the stream
    does, and a new boot of the skin starts its tracker afresh as the stream's does."""
    from tactedge.recalibrate.touches import Capture

    meta = meta_with(tracking().to_dict())
    rng = np.random.default_rng(10)
    # 20 s idle off the reference (the tracker follows it), then a steady press
    x = np.concatenate([frames(rng, 20, REF + 5), frames(rng, 3, REF + 60)])
    src = CountingSource(batches_of(x, 750), reset_at=15 if reset else None, gap_at=0)
    cap = Capture(meta, src, say=lambda _: None, ask=None)
    shots = cap.collect(["oak"], 1)
    assert shots.raw.shape[0] == 1
    tr = cap._tracker
    assert tr is not None and tr.updates > 0
    assert tr.resets == int(reset)
