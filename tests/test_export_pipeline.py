from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from export_runs import LENGTH, built

from tactedge.errors import BundleCorruptError, ConfigError, DatasetError, VerificationError
from tactedge.export.pipeline import ExportOptions, export_run, pick_fastest, prepare_run
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.metadata import METADATA_KEY, BundleMetadata

# Every test here needs the smoke-trained run and its exported bundles (minutes).
pytestmark = pytest.mark.slow


def test_cli_export_fp32_json_report() -> None:
    b = built()
    doc = b.fp32_doc
    assert doc["path"] == str(b.fp32) and doc["precision"] == "fp32"
    rep = doc["report"]
    ver = rep["verification"]
    assert ver["fp32_graph"]["checker"] and ver["fp32_graph"]["opset"] >= 17
    assert ver["fp32_vs_torch"]["max_abs_logit_diff"] <= 1e-4
    assert ver["reference_vs_ort"]["windows"] == 2
    assert set(ver["fp32_extremes"]) == {"all_zero", "all_saturated", "full_scale_noise",
                                         "clipped_extremes"}
    assert rep["macs"] > 0 and rep["size_bytes"]["fp32"] > 0


def test_int8_report_and_metadata_round_trip() -> None:
    b = built()
    rep = b.int8_report
    assert rep["quantization"]["per_channel"] is True
    assert rep["quantization"]["format"] == "qdq"
    assert rep["quantization"]["calibration_source"].endswith(":train")
    q = rep["quantization"]
    assert q["split_input"] is True and q["residual_gain"] == 32 and q["input_bits"] == 7
    assert q["portable"] is True  # no int8 kernel can saturate on it (test_runtime_saturation)
    assert q["first_layer_rounding"] == "gptq" and q["fp16_logit_weights"] is True
    assert {"fp32", "int8"} <= set(rep["accuracy"])
    # The report's figures are those of the written bundles on the run's test windows.
    prep = prepare_run(b.run)
    top1 = {p: Bundle.load(getattr(b, p)).run(np.ascontiguousarray(prep.test_x))[0].argmax(1)
            for p in ("fp32", "int8")}
    assert rep["test_windows"] == len(prep.test_y)
    assert rep["top1_agreement"] == pytest.approx(float((top1["fp32"] == top1["int8"]).mean()))
    assert rep["accuracy"]["int8"] == pytest.approx(float((top1["int8"] == prep.test_y).mean()))
    assert rep["accuracy"]["fp32"] == pytest.approx(float((top1["fp32"] == prep.test_y).mean()))
    for prec, path in (("fp32", b.fp32), ("int8", b.int8)):
        bundle = Bundle.load(path)
        meta = bundle.metadata
        assert meta.precision == prec
        assert BundleMetadata.from_json(meta.to_json()) == meta
        text = bundle.session.get_modelmeta().custom_metadata_map[METADATA_KEY]
        assert json.loads(text)["report"]["test_windows"] == rep["test_windows"]
        assert meta.window.length == LENGTH and meta.geometry.taxels == 9
        for p in ("dataset", "method", "split", "seed", "code_version"):
            assert p in meta.provenance


@pytest.mark.parametrize("which", ["fp32", "int8"])
def test_bundle_dynamic_batch_and_parity(which: str) -> None:
    from tactedge.train.run import load_run

    b = built()
    bundle = Bundle.load(getattr(b, which))
    model, _, _ = load_run(b.run)
    prep = prepare_run(b.run)
    for n in (1, 5):
        x = np.ascontiguousarray(prep.test_x[:n])
        logits, emb = bundle.run(x)
        assert logits.shape == (n, 5) and emb.shape[0] == n
        assert np.isfinite(logits).all() and np.isfinite(emb).all()
        with torch.no_grad():
            ref = model(torch.from_numpy(x))[0].numpy()
        tol = 1e-4 if which == "fp32" else 0.5 * max(1.0, float(np.abs(ref).max()))
        assert np.abs(logits - ref).max() <= tol


def test_calibration_never_sees_the_test_split() -> None:
    b = built()
    prep = prepare_run(b.run)
    calib = prep.calib_x.reshape(len(prep.calib_x), -1)
    test = prep.test_x.reshape(len(prep.test_x), -1)
    same = (calib[:, None, :] == test[None, :, :]).all(-1)
    assert not same.any()


def test_truncated_or_corrupt_bundle_is_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    data = built().int8.read_bytes()
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(BundleCorruptError):
        Bundle.load(cut)
    with pytest.raises(BundleCorruptError):
        Bundle.from_bytes(b"")


def test_integrity_digest_catches_a_flipped_weight_byte() -> None:
    from tactedge.export.integrity import check

    data = built().int8.read_bytes()
    integrity = Bundle.load(built().int8).metadata.report["integrity"]
    assert check(data, integrity)
    flipped = bytearray(data)
    flipped[len(flipped) // 3] ^= 0x01  # inside the weights: ONNX still parses this
    assert not check(bytes(flipped), integrity)
    assert not check(data, {"algorithm": "sha256-self-zeroed", "sha256": "ab" * 32})


def test_failed_verification_writes_nothing(tmp_path) -> None:  # type: ignore[no-untyped-def]
    b = built()
    out = tmp_path / "model.onnx"
    out.write_bytes(b"previous bundle")
    # No float graph matches torch to 1e-12: the parity check must fail.
    with pytest.raises(VerificationError, match="disagrees with torch"):
        export_run(b.run, out, ExportOptions(precision="fp32", parity_tol=1e-12))
    assert out.read_bytes() == b"previous bundle"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]


def test_int8_agreement_gate_fails_cleanly(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import tactedge.export.pipeline as pipeline

    b = built()

    def wrong(fp32_logits, int8_logits, labels):  # type: ignore[no-untyped-def]
        return {"windows": len(labels), "top1_agreement": 0.5, "accuracy_diff_pp": -30.0}

    monkeypatch.setattr(pipeline, "agreement", wrong)
    out = tmp_path / "int8.onnx"
    with pytest.raises(VerificationError, match="agrees with fp32 on only"):
        export_run(b.run, out, ExportOptions(precision="int8", timing_repeats=2))
    assert not out.exists() and not list(tmp_path.iterdir())


def test_cli_first_layer_switches(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from tactedge.cli import main

    b = built()
    out = tmp_path / "plain.onnx"
    rc = main(["export", str(b.run), "--out", str(out), "--rounding", "nearest",
               "--no-input-split", "--min-agreement", "0", "--quiet", "--json"])
    assert rc == 0
    q = json.loads(capsys.readouterr().out)["report"]["quantization"]
    assert q["first_layer_rounding"] == "nearest" and q["split_input"] is False
    assert q["residual_gain"] is None and q["input_bits"] is None
    # Without the split the first convolution reads the 9 taxels, not 18 channels.
    import onnx

    graph = onnx.load(str(out)).graph
    band = next(i for i in graph.initializer if i.name.endswith("_band"))
    assert band.dims[1] == 1
    assert out.stat().st_size < b.int8.stat().st_size


def test_cli_target_vnni_is_the_graph_of_earlier_bundles(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    import onnx
    from onnx import numpy_helper

    from tactedge.cli import main

    def weight_max(path: object) -> dict[str, int]:
        graph = onnx.load(str(path)).graph
        return {i.name: int(np.abs(numpy_helper.to_array(i).astype(np.int32)).max())
                for i in graph.initializer
                if i.data_type == onnx.TensorProto.INT8 and "zero_point" not in i.name}

    b = built()
    out = tmp_path / "vnni.onnx"
    assert main(["export", str(b.run), "--out", str(out), "--target", "vnni",
                 "--min-agreement", "0", "--quiet", "--json"]) == 0
    q = json.loads(capsys.readouterr().out)["report"]["quantization"]
    assert q["portable"] is False and q["input_bits"] == 8 and q["residual_gain"] == 16
    # Portable (the default): 8-bit weights only where the input is the 7-bit split.
    portable, vnni = weight_max(b.int8), weight_max(out)
    first = next(k for k in portable if k.endswith("_band"))
    assert portable[first] == 127 and vnni[first] == 127
    assert all(v <= 64 for k, v in portable.items() if k != first)
    assert all(v == 127 for v in vnni.values())


def test_missing_dataset_is_a_clear_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(DatasetError, match="pass --data"):
        prepare_run(built().run, data=tmp_path / "gone.tedata")


def test_update_metadata_reseals_the_bundle() -> None:
    from tactedge.export.integrity import check
    from tactedge.export.pipeline import update_metadata

    b = built()
    data = update_metadata(b.int8.read_bytes(), provenance={"built_by": "test"},
                           report={"note": "amended"})
    meta = Bundle.from_bytes(data).metadata
    assert meta.provenance["built_by"] == "test" and meta.report["note"] == "amended"
    assert check(data, meta.report["integrity"])
    assert meta.report["accuracy"] == b.int8_report["accuracy"]


def test_update_metadata_adds_a_compact_memory_and_the_baseline() -> None:
    """What a regrafted shipped model gets (scripts/build_default_model.py --graph-from):
    the memory stored compactly, read back as such, and the tracking key; a bundle's
    exact memory re-stored compactly is several times smaller; a bad option is refused."""
    from dataclasses import replace

    from tactedge.export.pipeline import update_metadata
    from tactedge.runtime.baseline import BaselineTracking

    b = built()
    data = b.int8.read_bytes()
    meta = Bundle.from_bytes(data).metadata
    exact = meta.class_memory
    assert exact is not None and exact.encoding == "f32"
    compact = replace(exact, encoding="compact").to_dict()
    assert len(json.dumps(compact)) < len(json.dumps(meta.memory)) / 3
    tracking = BaselineTracking.from_levels(np.full(meta.geometry.taxels, 12.0))
    out = Bundle.from_bytes(update_metadata(data, memory=compact,
                                            baseline=tracking.to_dict())).metadata
    mem = out.class_memory
    assert mem is not None and mem.encoding == "compact" and mem.count == exact.count
    assert np.abs(mem.mean - exact.mean).max() <= 0.51 * float(exact.std.max())
    assert out.baseline_tracking is not None
    assert out.baseline_tracking.reference == tracking.reference
    with pytest.raises(ConfigError, match="memory_encoding"):
        ExportOptions(memory_encoding="f8")


def test_bundle_provenance_is_names_and_digests() -> None:
    """Nothing of the exporting machine (its temp folder, absolute paths) in the bundle."""
    import hashlib

    from runtime_bundles import bundle_document, machine_specific

    b = built()
    for path in (b.fp32, b.int8):
        doc = bundle_document(path)
        assert machine_specific(doc) == [], path
        assert str(b.root) not in json.dumps(doc)
        prov = doc["provenance"]
        assert prov["dataset"] == b.data.name and prov["run_dir"] == b.run.name
        assert prov["dataset_sha256"] == hashlib.sha256(b.data.read_bytes()).hexdigest()
        assert prov["calibration"] == f"{b.data.name}:train"
    assert bundle_document(b.int8)["contact"]["fit"]["source"] == f"{b.data.name}:train"


def test_exported_bundle_carries_class_memory_for_recalibrate_add() -> None:
    """`tactedge recalibrate --add` on an exported bundle needs no --memory-from: the export
    writes the class memory of the training split on the trained head's hidden layer."""
    from export_runs import GEOMETRY, MODEL

    from tactedge.data.synth import synthesize
    from tactedge.geometry import SensorGeometry
    from tactedge.recalibrate import Options, Shots, recalibrate
    from tactedge.recalibrate.features import FeatureGraph
    from tactedge.runtime import onnx_props

    b = built()
    prep = prepare_run(b.run)
    assert prep.train_y is not None and prep.train_x is not None
    for path in (b.fp32, b.int8):
        data = path.read_bytes()
        meta = Bundle.from_bytes(data).metadata
        mem = meta.class_memory
        assert mem is not None, path
        assert mem.class_names == meta.class_names
        assert mem.tensor == onnx_props.last_layer_input(data, "logits")
        assert mem.dim == MODEL["hidden"]
        assert mem.count == tuple(int(c) for c in np.bincount(prep.train_y,
                                                               minlength=len(mem.class_names)))
        assert mem.level is not None and mem.level.shape == (len(mem.class_names), 9)
        feat = FeatureGraph.of(data, meta, "hidden")(prep.train_x)
        c = int(prep.train_y[0])
        np.testing.assert_allclose(mem.mean[c], feat[prep.train_y == c].mean(axis=0),
                                   rtol=1e-4, atol=1e-5)
        assert meta.report["memory"]["written"] is True
    parent = b.int8.read_bytes()
    pmeta = Bundle.from_bytes(parent).metadata
    new = synthesize(materials=7, per_class=3, seed=4, geometry=SensorGeometry(**GEOMETRY),
                     length=LENGTH)
    idx = np.flatnonzero(new.labels == 6)
    name = new.class_names[6]
    assert name not in pmeta.class_names
    shots = Shots(np.asarray(new.samples[idx]).reshape(len(idx), LENGTH, -1),
                  (name,) * len(idx), "new material")
    r = recalibrate(parent, shots, Options(mode="add"))  # no memory given: the bundle's own
    assert r.metadata.class_names == (*pmeta.class_names, name)
    assert r.report["changed"]["kept_from_memory"] == list(pmeta.class_names)


def test_cli_export_writes_the_baseline_key(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from dataclasses import replace

    from tactedge.cli import main
    from tactedge.data import load_dataset, save_dataset
    from tactedge.data.synth import no_contact_level
    from tactedge.geometry import SensorGeometry

    b = built()
    assert "baseline" not in Bundle.load(b.fp32).metadata.to_dict()  # not asked: not written
    out = tmp_path / "tracked.onnx"
    assert main(["export", str(b.run), "--out", str(out), "--precision", "fp32", "--quiet",
                 "--baseline", "track", "--baseline-hold", "2"]) == 0
    tracking = Bundle.load(out).metadata.baseline_tracking
    assert tracking is not None and tracking.hold_s == 2.0
    # the smoke run trains on synthesize(5, 16, seed=3, 3×3, 150 steps): its skin's level
    want = no_contact_level(5, 16, 3, SensorGeometry(rows=3, cols=3), 150)
    assert np.allclose(tracking.reference, want, atol=1e-3)
    assert "synthetic skin" in tracking.fit["source"]
    # a recording with frames out of contact gives the reference instead
    idle = load_dataset(b.data)
    level = np.asarray(want).reshape(1, 1, 3, 3)
    samples = np.broadcast_to(np.rint(level), idle.samples.shape).astype(idle.samples.dtype)
    rec = tmp_path / "idle.tedata"
    save_dataset(replace(idle, samples=np.ascontiguousarray(samples)), rec)
    out2 = tmp_path / "tracked2.onnx"
    assert main(["export", str(b.run), "--out", str(out2), "--precision", "fp32", "--quiet",
                 "--baseline-reference", str(rec)]) == 0
    t2 = Bundle.load(out2).metadata.baseline_tracking
    assert t2 is not None and t2.reference == tuple(float(v) for v in np.rint(want))
    assert t2.fit["source"] == "idle.tedata"
    # a recording of (nearly) nothing but contact is refused with the reason
    capsys.readouterr()
    assert main(["export", str(b.run), "--out", str(tmp_path / "x.onnx"), "--precision", "fp32",
                 "--quiet", "--baseline-reference", str(b.data)]) != 0
    assert "frames without contact; at least one second" in capsys.readouterr().err
    assert not (tmp_path / "x.onnx").exists()


def test_int8_form_is_chosen_by_measurement() -> None:
    """Without --form both graph forms are exported, checked and timed; the report says
    which won and by what, and the bundle is in the chosen form."""
    b = built()
    choice = b.int8_report["int8_form_choice"]
    forms = [c["form"] for c in choice["candidates"]]
    assert sorted(forms) == ["conv2d", "taxel-major"]
    assert choice["chosen"] == b.int8_report["graph_form"]["int8"]
    assert choice["rule"].startswith("measured")
    passing = [c for c in choice["candidates"] if c["refused"] is None]
    assert passing and all(c["p50_ms"] > 0 for c in passing)
    won = next(c for c in passing if c["form"] == choice["chosen"])
    rule_form = forms[0]  # the size rule's form is tried first and kept unless beaten
    assert passing[0]["ratio_to_rule"] == 1.0
    if won["form"] != rule_form:
        assert won["ratio_to_rule"] < 0.95 and won["faster_share"] > 0.5
    else:
        assert all(c["ratio_to_rule"] >= 0.95 for c in passing[1:])


def test_form_timing_alternates_which_form_runs_first() -> None:
    from tactedge.export.report import interleaved_ms

    order: list[str] = []
    times = interleaved_ms([lambda: order.append("A"), lambda: order.append("B")], 4,
                           chunk=1, warmup=0, alternate=True)
    assert "".join(order) == "ABBAABBA" and [len(t) for t in times] == [4, 4]
    order.clear()
    interleaved_ms([lambda: order.append("A"), lambda: order.append("B")], 4, chunk=2,
                   warmup=0)
    assert "".join(order) == "AABBAABB"


def test_pick_fastest_compares_call_for_call() -> None:
    rng = np.random.default_rng(0)
    load = np.where(rng.random(200) < 0.3, 4.0, 1.0)  # the machine's load, turn by turn
    rule = 10.0 * load
    # 10 % faster at every turn, although load spikes hit it alone at a few turns
    faster = 9.0 * load
    faster[::25] *= 5
    best, stats = pick_fastest([rule, faster], 0.05)
    assert best == 1 and stats[1]["ratio_to_rule"] == 0.9 and stats[0]["ratio_to_rule"] == 1.0
    # 3 % faster is within the margin: the rule's form stays
    assert pick_fastest([rule, 9.7 * load], 0.05)[0] == 0
    # far faster at 40 % of the turns but slower at the rest: its mean is lower, it loses
    mixed = np.where(np.arange(200) % 5 < 2, 0.3, 1.05) * rule
    assert mixed.mean() < rule.mean()
    best, stats = pick_fastest([rule, mixed], 0.05)
    assert best == 0 and stats[1]["faster_share"] == 0.4
    # several candidates: the lowest median ratio wins
    assert pick_fastest([rule, 9.0 * load, 8.0 * load], 0.05)[0] == 2
    # one candidate: nothing timed, nothing to compare
    assert pick_fastest([], 0.05) == (0, [{"p50_ms": None, "ratio_to_rule": None,
                                           "faster_share": None}])


def test_int8_form_choice_skips_a_form_that_fails_the_agreement(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import tactedge.export.pipeline as pipeline

    b = built()
    real = pipeline.agreement
    forms: list[str] = []
    real_export = pipeline.export_int8

    def export_int8(model, form, calib, quant):  # type: ignore[no-untyped-def]
        forms.append(form)
        return real_export(model, form, calib, quant)

    def agreement(fp32_logits, int8_logits, labels):  # type: ignore[no-untyped-def]
        out = real(fp32_logits, int8_logits, labels)
        # the first candidate (the size rule's form) disagrees: the other must be chosen
        return {**out, "top1_agreement": 0.5} if len(forms) == 1 else out

    monkeypatch.setattr(pipeline, "export_int8", export_int8)
    monkeypatch.setattr(pipeline, "agreement", agreement)
    res = export_run(b.run, tmp_path / "m.onnx", ExportOptions(precision="int8", timing_repeats=2))
    choice = res.report["int8_form_choice"]
    assert choice["candidates"][0]["refused"].startswith(f"int8 ({forms[0]}) agrees")
    assert choice["chosen"] == forms[1] == res.report["graph_form"]["int8"]
