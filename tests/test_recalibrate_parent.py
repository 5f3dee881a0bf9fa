"""Recalibration that cannot make the hand worse: the fit toward the parent's head, the
comparison with the parent on the same held-out shots, the memory a day's drift is
judged by, and the technician's road from touches to shots."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from recal_fixtures import class_windows
from runtime_bundles import make_metadata, model_bytes

from tactedge.cli import main
from tactedge.data import Dataset, load_dataset, save_dataset
from tactedge.errors import ShotError
from tactedge.recalibrate import Options, Shots, class_memory, memory_of, recalibrate
from tactedge.recalibrate import core as recal_core
from tactedge.recalibrate.drift import refit_normalization
from tactedge.recalibrate.features import FeatureGraph
from tactedge.runtime import onnx_props
from tactedge.runtime.bundle import Bundle, default_model_path
from tactedge.runtime.head import ClassMemory

PARENT_CLASSES = ("material_0", "material_1", "material_2")


def _parent() -> bytes:
    meta = make_metadata(dim=8)
    return model_bytes(replace(meta, report={**meta.report, "quantization": {"portable": True}}))


def _parent_labelled(parent: bytes, per_class: int, seed: int,
                     relabel: dict[str, str] | None = None) -> Shots:
    """Windows labelled by the parent's own predictions (``relabel``: then renamed)."""
    pool = class_windows([f"w{i}" for i in range(12)], 30, seed=seed)
    b = Bundle.from_bytes(parent)
    from tactedge.preprocess import Normalizer

    x = Normalizer.from_dict(b.metadata.normalization)(pool.raw)
    pred = b.run(x[:, None])[0].argmax(1)
    idx = np.concatenate([np.flatnonzero(pred == c)[:per_class] for c in range(3)])
    assert len(idx) == 3 * per_class
    names = [PARENT_CLASSES[int(c)] for c in pred[idx]]
    if relabel:
        names = [relabel.get(n, n) for n in names]
    return Shots(pool.raw[idx], tuple(names), source="parent-labelled")


def _predict(data: bytes, raw: npt.NDArray[Any]) -> list[str]:
    from tactedge.runtime.classifier import Classifier

    clf = Classifier(Bundle.from_bytes(data))
    logits, _ = clf.predict(raw)
    return [clf.class_names[i] for i in logits.argmax(1)]


def test_dense_layer_is_the_graphs_last_layer() -> None:
    shipped = default_model_path().read_bytes()
    w, b = onnx_props.dense_layer(shipped, "logits")
    meta = Bundle.from_bytes(shipped).metadata
    graph = FeatureGraph.of(shipped, meta, "hidden")
    x = np.random.default_rng(0).normal(0, 1, (4, meta.window.length, 16)).astype(np.float32)
    logits = graph.session.run(["logits"], {"window": x[:, None]})[0]
    assert np.abs(graph(x) @ w.T + b - logits).max() < 1e-3 * np.abs(logits).max()
    # The tiny bundle's MatMul + Add form
    tw, tb = onnx_props.dense_layer(_parent())
    assert tw.shape == (3, 8) and tb.shape == (3,)


def test_a_refit_no_better_than_the_parent_keeps_the_parents_head() -> None:
    parent = _parent()
    shots = _parent_labelled(parent, 6, seed=1)
    r = recalibrate(parent, shots, Options(mode="fresh"))
    reg = r.report["regularisation"]
    assert reg["parent_kept"] is True and reg["l2_sp"] is None
    ag = r.report["against_parent"]
    assert ag["parent"] == 1.0 and ag["candidate"] == 1.0
    fresh = class_windows([f"w{i}" for i in range(12)], 5, seed=7).raw
    assert _predict(r.data, fresh) == _predict(parent, fresh)


def test_a_refit_that_beats_the_parent_on_held_out_shots_is_chosen() -> None:
    parent = _parent()
    swap = {"material_0": "material_1", "material_1": "material_2",
            "material_2": "material_0"}
    shots = _parent_labelled(parent, 8, seed=2, relabel=swap)
    r = recalibrate(parent, shots, Options(mode="fresh"))
    assert r.report["regularisation"]["parent_kept"] is False
    ag = r.report["against_parent"]
    assert ag["parent"] == 0.0 and ag["candidate"] > 0.8
    gains = [row["gain_z"] for row in r.report["cv"] if "gain_z" in row]
    assert max(gains) >= 1.645


def test_worse_names_both_figures() -> None:
    assert recal_core._worse({"shots": 10, "parent": 0.8, "candidate": 0.8}) == ""
    why = recal_core._worse({"shots": 10, "parent": 0.8, "candidate": 0.7})
    assert "70.0%" in why and "80.0%" in why
    kn = {"shots": 0, "known_classes": {"candidate": 0.90, "parent": 0.95}}
    assert "known classes" in recal_core._worse(kn)
    assert recal_core._worse({"shots": 0, "known_classes": {"candidate": 0.94,
                                                             "parent": 0.95}}) == ""


def _dataset(shots: Shots, path: Path) -> Path:
    names = tuple(dict.fromkeys(shots.labels))
    n, length, taxels = shots.raw.shape
    save_dataset(Dataset(samples=shots.raw.reshape(n, length, 4, taxels // 4),
                         labels=np.array([names.index(s) for s in shots.labels], np.int64),
                         class_names=names), path)
    return path


def test_a_worse_candidate_is_refused_and_written_only_with_force(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    parent_path = tmp_path / "parent.onnx"
    parent_path.write_bytes(_parent())
    data = _dataset(_parent_labelled(_parent(), 5, seed=3), tmp_path / "shots.tds")
    real = recal_core._against_parent

    def worse(*a: Any) -> dict[str, Any]:
        out = real(*a)
        return {**out, "candidate": round(out["parent"] - 0.2, 4)}

    monkeypatch.setattr(recal_core, "_against_parent", worse)
    out = tmp_path / "new.onnx"
    args = ["recalibrate", "--model", str(parent_path), "--out", str(out), "--data", str(data),
            "--json"]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "worse than the parent" in err and "80.0%" in err and "100.0%" in err
    assert not out.exists()
    assert main([*args, "--force"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert out.exists() and any("worse than the parent" in w for w in rep["warnings"])


def _memory(parent: bytes, days: bool = True) -> ClassMemory:
    shots = class_windows(list(PARENT_CLASSES), 12, seed=5)
    return memory_of(parent, shots, "embedding",
                     np.tile(np.repeat([0, 1, 2], 4), 3) if days else None)


def test_auto_method_is_prototype_with_a_single_shot_even_with_memory() -> None:
    parent = _parent()
    mem = _memory(parent)
    one = class_windows(["cork"], 1, seed=9)
    r = recalibrate(parent, one, Options(mode="add", features="embedding"), memory=mem)
    assert r.report["method"] == "prototype"
    two = class_windows(["cork"], 2, seed=9)
    r2 = recalibrate(parent, two, Options(mode="add", features="embedding"), memory=mem)
    assert r2.report["method"] == "logreg"
    kn = r2.report["against_parent"]["known_classes"]
    assert kn["classes"] == 3 and 0.0 <= kn["taken_by_new"] <= 1.0 and "parent" in kn


def test_memory_day_spread_round_trips_and_an_old_memory_still_reads() -> None:
    parent = _parent()
    mem = _memory(parent)
    assert mem.day_spread is not None and mem.day_spread.shape == (16,)
    assert (mem.day_spread > 0).all()
    back = ClassMemory.from_dict(json.loads(json.dumps(mem.to_dict())))
    assert back.day_spread is not None and np.array_equal(back.day_spread, mem.day_spread)
    old = {k: v for k, v in mem.to_dict().items() if k != "day_spread"}
    assert ClassMemory.from_dict(old).day_spread is None
    assert _memory(parent, days=False).day_spread is None
    # one day per class says nothing about days
    feat = np.random.default_rng(0).normal(size=(6, 4))
    x = np.zeros((6, 3, 2), np.float32)
    labels = np.array([0, 0, 0, 1, 1, 1])
    m = class_memory(feat, labels, ("a", "b"), x, days=np.array([0, 0, 0, 1, 1, 1]))
    assert m.day_spread is None


def _levels_memory(day: float) -> ClassMemory:
    rng = np.random.default_rng(0)
    level = rng.uniform(-1, 1, (4, 16)).astype(np.float32)
    return ClassMemory(("a", "b", "c", "d"), np.zeros((4, 2), np.float32),
                       np.ones(2, np.float32), (10, 10, 10, 10), level,
                       np.full((4, 16), 0.5, np.float32), None,
                       np.full(16, day, np.float32))


def _recording(mem: ClassMemory, norm: dict[str, Any], shift: npt.NDArray[np.float64]
               ) -> tuple[npt.NDArray[np.float64], tuple[str, ...]]:
    assert mem.level is not None
    off, sc = np.array(norm["offset"]), np.array(norm["scale"])
    raw = np.stack([np.tile(off + sc * mem.level[k] + shift, (20, 1)) for k in range(4)])
    return raw, mem.class_names


def test_a_drift_refit_keeps_a_lasting_change_and_shrinks_a_days_own() -> None:
    from runtime_bundles import norm_dict

    norm = norm_dict(16, offset=100.0, scale=10.0)
    mem = _levels_memory(day=0.25)  # a day moves each taxel by 2.5 raw units
    rng = np.random.default_rng(1)
    day_only = rng.normal(0, 2.5, 16)
    raw, labels = _recording(mem, norm, day_only)
    new, rep = refit_normalization(norm, raw, labels, mem, scales=False)
    kept = np.array(new["offset"]) - 100.0
    assert rep["offset_kept_share"] < 0.5 and np.abs(kept).mean() < 0.5 * np.abs(day_only).mean()
    exact, rep_today = refit_normalization(norm, raw, labels, mem, scales=False,
                                           carry_over=False)
    assert np.allclose(np.array(exact["offset"]) - 100.0, day_only)
    assert rep_today["offset_kept_share"] is None
    skin = rng.normal(0, 15.0, 16)  # a replaced skin: far beyond a day's change
    raw2, _ = _recording(mem, norm, skin)
    new2, rep2 = refit_normalization(norm, raw2, labels, mem, scales=False)
    assert rep2["offset_kept_share"] > 0.9
    assert np.abs(np.array(new2["offset"]) - 100.0 - skin).mean() < 0.1 * np.abs(skin).mean()


def test_a_tracked_bundles_drift_refit_leaves_the_days_offset_to_the_tracker() -> None:
    """The runtime hands a tracked bundle's normalizer every frame as at the reference: an
    offset fitted on the shots' day would be taken off twice. Only the gain is fitted, and
    the offsets follow it about the reference, whatever the day's shift."""
    from runtime_bundles import norm_dict

    norm = norm_dict(16, offset=100.0, scale=10.0)
    mem = _levels_memory(day=0.25)
    assert mem.level is not None
    ref, gain = np.full(16, 90.0), 1.2
    wiggle = np.where(np.arange(20) % 2 == 0, 1.0, -1.0)[:, None]  # the memory's spread 0.5
    for shift in (np.random.default_rng(2).normal(0, 2.5, 16), np.full(16, -6.0)):
        raw = np.stack([100.0 + 10.0 * mem.level[k] + shift + gain * 10.0 * 0.5 * wiggle
                        for k in range(4)])
        new, rep = refit_normalization(norm, raw, mem.class_names, mem, scales=True,
                                       tracked_reference=ref)
        assert np.allclose(new["scale"], 12.0, rtol=1e-6)
        assert np.allclose(new["offset"], 90.0 + gain * 10.0, atol=1e-6)
        assert rep["estimated_for"].startswith("every day")
        untracked, _ = refit_normalization(norm, raw, mem.class_names, mem, scales=True,
                                           carry_over=False)
        assert not np.allclose(untracked["offset"], new["offset"], atol=0.5)  # it fits the day


def test_a_drift_refit_on_idle_frames_is_refused() -> None:
    parent = _parent()
    mem = _memory(parent)
    idle = Shots(np.full((6, 20, 16), 100, np.uint8), tuple(PARENT_CLASSES) * 2, "idle")
    with pytest.raises(ShotError, match="not in contact"):
        recalibrate(parent, idle, Options(mode="replace", drift="auto", fit_head=False,
                                          features="embedding"), memory=mem)


def test_several_recordings_merge_into_one_data(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    parent = tmp_path / "parent.onnx"
    parent.write_bytes(_parent())
    a = _dataset(class_windows(["oak", "felt"], 3, seed=1), tmp_path / "a.tds")
    b = _dataset(class_windows(["steel"], 3, seed=2), tmp_path / "b.tds")
    out = tmp_path / "new.onnx"
    assert main(["recalibrate", "--model", str(parent), "--out", str(out), "--data", str(a),
                 str(b), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["shots"] == 9 and rep["classes"] == 3
    short = _dataset(class_windows(["cork"], 3, seed=3, length=10), tmp_path / "c.tds")
    assert main(["recalibrate", "--model", str(parent), "--out", str(tmp_path / "x.onnx"),
                 "--data", str(a), str(short)]) == 1
    assert "same window length" in capsys.readouterr().err


def test_the_class_memory_from_a_training_file_is_computed_once(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("TACTEDGE_CACHE", str(tmp_path / "cache"))
    parent = tmp_path / "parent.onnx"
    parent.write_bytes(_parent())
    train = _dataset(class_windows(list(PARENT_CLASSES), 6, seed=4), tmp_path / "train.tds")
    shots = _dataset(class_windows(["cork"], 3, seed=5), tmp_path / "cork.tds")
    reports = []
    for i in range(2):
        assert main(["recalibrate", "--model", str(parent), "--out", str(tmp_path / f"{i}.onnx"),
                     "--data", str(shots), "--add", "--features", "embedding",
                     "--memory-from", str(train), "--json"]) == 0
        reports.append(json.loads(capsys.readouterr().out))
    assert reports[0]["memory"]["computed"] is True
    assert reports[1]["memory"]["computed"] is False
    assert Path(reports[1]["memory"]["cache"]).is_file()
    a, b = (Bundle.load(tmp_path / f"{i}.onnx").metadata.memory for i in range(2))
    assert a == b


def test_record_touches_cuts_a_tracked_bundles_shots_from_the_tracked_stream(
        tmp_path: Path) -> None:
    """For a bundle that tracks its baseline, the shots are the frames the runtime hands
    the model: the raw stream through the bundle's tracker, rounded to the digit."""
    from tactedge.runtime.baseline import track_frames
    from tactedge.sources.replay import ReplaySource

    meta = Bundle.from_bytes(default_model_path().read_bytes()).metadata
    tracking, gate = meta.baseline_tracking, meta.contact_gate
    assert tracking is not None and gate is not None  # the shipped model tracks
    out, cap = tmp_path / "felt.tds", tmp_path / "felt.tecap"
    assert main(["record", "sim://?material=3&seed=1&speed=max", "--seconds", "12",
                 "--label", "felt", "--out", str(out), "--capture", str(cap),
                 "--touches", "--json"]) == 0
    ds = load_dataset(out)
    assert ds.meta["touches"]["tracked"]["reference"] == list(tracking.reference)
    with ReplaySource(cap, speed=None) as src:
        batches = list(src)
    raw = np.concatenate([b.taxels for b in batches])
    t_dev = np.concatenate([b.t_device for b in batches])
    assert not any(b.lost_before.any() for b in batches)  # one run: one tracker, no reset
    tracked = np.clip(np.rint(track_frames(raw, tracking, meta.normalization,
                                           gate.frame_threshold, meta.geometry.rate_hz)),
                      0, meta.geometry.adc_max).astype(raw.dtype)
    length = meta.window.length
    starts = np.searchsorted(t_dev, ds.provenance["t_device_us"])
    assert len(starts) >= 3
    shots = np.asarray(ds.samples).reshape(len(starts), length, -1)
    want = np.stack([tracked[a:a + length] for a in starts])
    assert np.array_equal(shots, want)
    # the simulated skin's day has its own offsets: the tracker moved, the shots are not raw
    assert not np.array_equal(shots, np.stack([raw[a:a + length] for a in starts]))


def test_record_touches_keeps_only_windows_in_contact(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tactedge.preprocess import Normalizer

    url = "sim://?material=3&seed=1&speed=max"
    plain, touches = tmp_path / "plain.tds", tmp_path / "touches.tds"
    assert main(["record", url, "--seconds", "12", "--label", "felt", "--out", str(plain),
                 "--json"]) == 0
    assert main(["record", url, "--seconds", "12", "--label", "felt", "--out", str(touches),
                 "--touches", "--json"]) == 0
    meta = Bundle.from_bytes(default_model_path().read_bytes()).metadata
    gate, norm = meta.contact_gate, Normalizer.from_dict(meta.normalization)
    assert gate is not None

    def in_contact(path: Path) -> npt.NDArray[np.bool_]:
        ds = load_dataset(path)
        raw = np.asarray(ds.samples).reshape(len(ds.labels), ds.samples.shape[1], -1)
        stat = gate.frame_statistic(norm(raw.astype(np.float32)))
        return np.asarray((stat > gate.frame_threshold).mean(axis=1) >= 0.99)

    assert not in_contact(plain).all()  # the plain cut takes whatever the stream holds
    kept = in_contact(touches)
    assert len(kept) >= 3 and kept.all()
    assert load_dataset(touches).meta["touches"]["searched_not_kept"] > 0
    # ... and they are shots: a second material, both recordings to one --data
    other = tmp_path / "new.tds"
    assert main(["record", "sim://?material=36&seed=2&speed=max", "--seconds", "12",
                 "--label", "cork", "--out", str(other), "--touches", "--json"]) == 0
    capsys.readouterr()
    assert main(["recalibrate", "--out", str(tmp_path / "hand.onnx"), "--data", str(touches),
                 str(other), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    # Two materials from 12 s each (about 9 shots): leave-one-out well above chance (0.5),
    # and above the parent on the same shots (it knows neither under these names).
    against = rep["against_parent"]
    assert rep["classes"] == 2 and rep["held_out_accuracy"] >= 0.75
    assert against["candidate"] > against["parent"]
    # The shipped model carries its class memory: felt's remembered mean (the training
    # days) is what cork is compared against, and it lies closer than the shots' spread.
    # That warning, and only that one, is expected.
    assert all("lie closer together" in w and "'felt'" in w for w in rep["warnings"])


def test_the_simulated_skin_takes_a_skin_and_new_materials() -> None:
    from tactedge.data.synth import SweepStream
    from tactedge.errors import ConfigError

    a = SweepStream(3, seed=1).read(3000).astype(float)
    b = SweepStream(3, seed=1, skin=1).read(3000).astype(float)
    assert np.abs(a.mean(axis=0) - b.mean(axis=0)).max() > 2.0  # other offsets and gains
    new = SweepStream(36, seed=1)
    assert new.material_info.name == "material-37"
    with pytest.raises(ConfigError):
        SweepStream(100, seed=1)
    from tactedge.sources import open_sensor

    with open_sensor("sim://?material=37&skin=2&speed=max") as skin:
        assert skin.read(1.0) is not None


def test_data_synth_names_the_materials_it_invents(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s.tds"
    assert main(["data", "synth", "--out", str(out), "--materials", "38", "--per-class", "1",
                 "--length", "200", "--skin", "1", "--json"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["new_materials"] == ["material-37", "material-38"]
    assert "invented" in captured.err
    assert load_dataset(out).meta["skin"] == 1

