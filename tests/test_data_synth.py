"""The synthetic skin: determinism, geometry, physics that a model can use, the live stream."""

from __future__ import annotations

import numpy as np
import pytest

from tactedge.data.materials import FAMILIES, labelled_bank
from tactedge.data.synth import SYNTH_VERSION, SweepStream, synthesize
from tactedge.errors import ConfigError
from tactedge.geometry import SensorGeometry


def test_deterministic_per_seed_and_shaped() -> None:
    a = synthesize(materials=3, per_class=4, seed=1, length=64)
    b = synthesize(materials=3, per_class=4, seed=1, length=64)
    c = synthesize(materials=3, per_class=4, seed=2, length=64)
    assert a.samples.shape == (12, 64, 4, 4) and a.samples.dtype == np.uint8
    assert np.array_equal(a.samples, b.samples)
    assert not np.array_equal(a.samples, c.samples)
    assert list(a.labels) == [0] * 4 + [1] * 4 + [2] * 4
    assert a.class_names == ("cotton", "linen", "denim")
    assert a.meta["synth_version"] == SYNTH_VERSION and a.meta["seed"] == 1
    assert set(a.provenance) == {"day", "session", "source"}


def test_the_material_world_does_not_depend_on_the_seed() -> None:
    bank = labelled_bank(40)
    assert len(bank) == 40 and len({m.name for m in bank}) == 40
    assert bank[:36] == labelled_bank(36)
    assert sum(len(m) for m, _ in FAMILIES.values()) == 36


def test_days_and_sessions_follow_the_recording_protocol() -> None:
    ds = synthesize(materials=2, per_class=40, seed=0, length=16)
    day = ds.provenance["day"][:40]
    assert list(np.unique(day)) == [0, 1, 2, 3]
    assert list(ds.provenance["session"][:40]) == [i // 10 for i in range(40)]


@pytest.mark.parametrize(
    "geometry", [SensorGeometry(rows=3, cols=5, rate_hz=500.0), SensorGeometry(adc_bits=12)]
)
def test_other_geometries(geometry: SensorGeometry) -> None:
    ds = synthesize(materials=2, per_class=3, seed=0, geometry=geometry, length=50)
    assert ds.samples.shape == (6, 50, geometry.rows, geometry.cols)
    assert ds.geometry == geometry
    assert ds.samples.max() <= geometry.adc_max
    if geometry.adc_bits > 8:
        assert ds.samples.dtype == np.uint16 and ds.samples.max() > 255


def test_contact_is_visible_and_values_are_sane() -> None:
    ds = synthesize(materials=4, per_class=3, seed=0, length=200)
    w = ds.windows().astype(float)
    idle = synthesize(materials=4, per_class=3, seed=0, length=200)  # same: deterministic
    assert np.array_equal(idle.samples, ds.samples)
    # in contact the centre taxels sit well above the offsets (~18 digits)
    assert w[:, :, [5, 6, 9, 10]].mean() > 30
    assert 0 <= w.min() and w.max() <= 255
    assert np.all(w.std(axis=1) > 0.3)  # noise and texture: never a flat line


def _lag(lead: np.ndarray, trail: np.ndarray, max_lag: int = 200) -> int:
    """Steps by which ``trail`` repeats ``lead`` (band-passed 15-200 Hz, unbiased)."""
    f = np.fft.rfftfreq(lead.size, 1 / 750)
    band = (f > 15) & (f < 200)
    a, b = (np.fft.irfft(np.fft.rfft(x - x.mean()) * band, x.size) for x in (lead, trail))
    lags = range(-max_lag, max_lag + 1)
    xc = [np.dot(a[max(0, -k): a.size - max(0, k)], b[max(0, k): b.size - max(0, -k)])
          / (a.size - abs(k)) for k in lags]
    return lags[int(np.argmax(xc))]


def test_texture_travels_along_the_sweep_with_the_pitch_delay() -> None:
    """The taxel behind along the sweep feels the texture ~pitch/speed after the one ahead."""
    ds = synthesize(materials=16, per_class=3, seed=3)
    wood = [i for i, m in enumerate(labelled_bank(16)) if m.family == "wood"]
    lags = []
    for i in np.flatnonzero(np.isin(ds.labels, wood)):
        x = ds.windows()[i].astype(float)
        lags.append(_lag(x[:, 6], x[:, 5]))  # same row; column 2 is ahead of column 1
    # 4 mm / (3 cm/s ±20 %) at 750 Hz: 83..125 steps
    assert 80 <= np.median(lags) <= 130, lags


def test_unlabelled_corpus_has_other_materials_and_motions() -> None:
    ds = synthesize(per_class=2, seed=0, length=40, corpus="unlabelled")
    assert len(ds) == 124 and (ds.labels == -1).all() and ds.class_names == ()
    assert {"sweep", "press", "rotate", "speed"} >= set(ds.provenance["motion"])
    assert len(set(ds.provenance["motion"])) >= 3


def test_bad_arguments() -> None:
    with pytest.raises(ConfigError):
        synthesize(materials=0)
    with pytest.raises(ConfigError):
        synthesize(per_class=0)
    with pytest.raises(ConfigError):
        synthesize(corpus="other")  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        SweepStream(-1)
    with pytest.raises(ConfigError):
        SweepStream(0).read(-1)


def test_stream_is_endless_deterministic_and_chunk_independent() -> None:
    a = SweepStream(2, seed=5).read(4000)
    s = SweepStream(2, seed=5)
    b = np.concatenate([s.read(n) for n in (1, 999, 1500, 1500)])
    assert a.shape == (4000, 16) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert s.sweeps >= 2


def test_stream_has_contact_and_release() -> None:
    frames = SweepStream(5, seed=1).read(3 * 2100).astype(float)
    centre = frames[:, [5, 6, 9, 10]].mean(axis=1)
    # idle gaps between sweeps fall back to the offsets, sweeps press well above them
    assert centre.min() < 30 and centre.max() > 40
    assert (centre < 30).mean() > 0.05


def _features(w: np.ndarray) -> np.ndarray:
    x = w.astype(float)
    spec = np.abs(np.fft.rfft(x - x.mean(1, keepdims=True), axis=1)) ** 2
    bands = np.log(np.stack([b.mean(1) for b in np.array_split(spec[:, 1:], 12, axis=1)], 1))
    return np.concatenate([x.mean(1) / 10, bands.mean(2)], 1)


def _sliding_windows(frames: np.ndarray, length: int = 1000) -> list[np.ndarray]:
    """The middle ``length`` frames of every contact, found as a user would: by pressure."""
    level = frames.astype(float).mean(axis=1)
    contact = np.convolve(level > level.min() + 8, np.ones(25) / 25, "same") > 0.5
    edges = np.flatnonzero(np.diff(contact.astype(int)))
    out = []
    for on, off in zip(edges[::2], edges[1::2], strict=False):
        if off - on > length:
            mid = (on + off) // 2
            out.append(frames[mid - length // 2: mid + length // 2])
    return out


def test_stream_windows_look_like_dataset_samples() -> None:
    """A nearest-centroid model fitted on synthesize() recognises the live stream."""
    mats = [0, 11, 20, 24]  # cotton, kraft paper, aluminium, foam: different families
    ds = synthesize(materials=25, per_class=6, seed=0)
    keep = np.isin(ds.labels, mats)
    feats, labels = _features(ds.windows()[keep]), ds.labels[keep]
    centroids = np.stack([feats[labels == m].mean(0) for m in mats])
    hits = 0
    for j, m in enumerate(mats):
        frames = SweepStream(m, seed=9).read(2 * 2100)
        for win in _sliding_windows(frames)[:2]:
            f = _features(win[None])[0]
            hits += int(np.argmin(((centroids - f) ** 2).sum(1)) == j)
    assert hits >= 6  # of 8; chance is 2


# Per-class mean level and mean within-sample std of synthesize(8, 2, seed=0, length=200)
# under SYNTH_VERSION 2. A change to the generator's output must bump SYNTH_VERSION (the
# shipped model and every recorded experiment name it) and update these numbers.
_FINGERPRINT = {
    2: ([40.99, 39.62, 40.55, 38.93, 37.45, 39.66, 36.64, 38.09],
        [4.08, 3.41, 3.13, 2.53, 2.76, 2.35, 2.94, 2.76]),
}


def test_output_matches_the_synth_version_fingerprint() -> None:
    ds = synthesize(materials=8, per_class=2, seed=0, length=200)
    w = ds.windows().astype(float)
    means = [float(w[ds.labels == c].mean()) for c in range(8)]
    stds = [float(w[ds.labels == c].std(axis=1).mean()) for c in range(8)]
    want_means, want_stds = _FINGERPRINT[SYNTH_VERSION]
    # tolerant of last-bit float differences between platforms, not of model changes
    assert np.allclose(means, want_means, atol=0.02), means
    assert np.allclose(stds, want_stds, atol=0.02), stds


def test_no_contact_level_is_what_the_skin_reads_between_touches() -> None:
    from tactedge.data import synth

    g = SensorGeometry()
    c = synth._campaign(3, 12, 4, g, 200, "labelled", 0, synth.DAY_CHANGES)
    digits = synth._render(c.params, c.bank, g, c.n_steps, c.skin, c.days, c.day_idx)
    onset = int(np.floor(float(c.params["t_on"].min()) * g.rate_hz))
    assert onset >= 5
    idle = digits[:, :onset].mean(axis=1)  # [sweeps, T]: before the contact starts
    level = synth.no_contact_level(3, 12, 4, g, 200)
    assert np.abs(idle.mean(axis=0) - level).max() < 0.5
    per_sample = synth.no_contact_levels(3, 12, 4, g, 200)
    assert per_sample.shape == (36, 16)
    assert np.abs(idle - per_sample).max() < 1.5  # ~5 frames of 0.7-digit noise, per sample
    # the level follows the recording's days: another seed, other days, another level
    assert np.abs(synth.no_contact_level(3, 12, 5, g, 200) - level).max() > 0.5


def test_a_corpus_without_day_offsets_is_recorded_as_such(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """``data synth --day-changes`` renders the days without the others, says so in the
    header, and the no-contact level repeated from the header is that corpus's own."""
    from tactedge import cli
    from tactedge.data import load_dataset, synth

    g = SensorGeometry()
    out = tmp_path / "t.tedata"
    assert cli.main(["data", "synth", "--out", str(out), "--materials", "3", "--per-class", "8",
                     "--seed", "4", "--length", "200", "--day-changes", "force,gain"]) == 0
    ds = load_dataset(out)
    assert ds.meta["day_changes"] == ["gain", "force"]  # the generator's order
    args = synth.campaign_of(ds.meta)
    assert args["day_changes"] == ("gain", "force")
    want = synth.synthesize(3, 8, 4, g, 200, day_changes=("gain", "force"))
    assert np.array_equal(np.asarray(ds.samples), want.samples)
    # without day offsets every day reads the skin's own offset between touches
    level = synth.no_contact_level(geometry=g, **args)
    skin = synth.no_contact_level(3, 8, 4, g, 200, day_changes=())
    assert np.array_equal(level, skin)
    assert np.abs(synth.no_contact_level(3, 8, 4, g, 200) - level).max() > 0.5
    # the default corpus keeps its header as before; a plain dataset has no campaign
    full = synth.synthesize(3, 8, 4, g, 200)
    assert "day_changes" not in full.meta
    assert synth.campaign_of(full.meta)["day_changes"] == synth.DAY_CHANGES
    with pytest.raises(ConfigError, match="not a synthetic-skin dataset"):
        synth.campaign_of({"generator": "tactedge.data.arrays"})
    capsys.readouterr()
    assert cli.main(["data", "synth", "--out", str(tmp_path / "x.tedata"),
                     "--day-changes", "offset,mood"]) == 2
    assert "give some of offset,gain,hardness,force, or 'none'" in capsys.readouterr().err


def test_more_days_spread_the_same_touches_over_other_days() -> None:
    from tactedge.data import synth

    g = SensorGeometry()
    plan = synthesize(2, 40, 3, g, 120)  # 4 sessions a material: one day each, days 0..3
    assert sorted(set(plan.provenance["day"].tolist())) == [0, 1, 2, 3]
    many = synthesize(2, 40, 3, g, 120, days=20)  # more days than sessions: 2 sweeps a day
    day = many.provenance["day"]
    assert sorted(set(day.tolist())) == list(range(20))
    assert np.array_equal(np.bincount(day[many.labels == 0]), np.full(20, 2))
    assert many.meta["days"] == 20 and "days" not in plan.meta
    assert synth.campaign_of(many.meta)["days"] == 20
    # the days are drawn after the touches: without day changes both are the same sweeps
    same = [synthesize(2, 40, 3, g, 120, day_changes=(), days=n).samples for n in (4, 20)]
    assert np.array_equal(same[0], same[1])
    assert not np.array_equal(plan.samples, many.samples)
    with pytest.raises(ConfigError, match="days must be an integer"):
        synthesize(2, 40, 3, g, 120, days=0)
