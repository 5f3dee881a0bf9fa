"""Bundle loading: what is refused, and why."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from runtime_bundles import doc_with, make_metadata, model_bytes, write_bundle

from tactedge.errors import (
    BundleCorruptError,
    BundleError,
    BundleGeometryError,
    BundleVersionError,
)
from tactedge.geometry import SensorGeometry
from tactedge.runtime.bundle import Bundle, check_geometry, session_options


def test_loads_and_runs(tmp_path: Path) -> None:
    b = Bundle.load(write_bundle(tmp_path / "m.onnx"))
    assert b.metadata == make_metadata()
    logits, emb = b.run(np.zeros((3, 1, 20, 16), np.float32))
    assert logits.shape == (3, 3) and emb.shape == (3, 4)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="no bundle"):
        Bundle.load(tmp_path / "absent.onnx")


@pytest.mark.parametrize("cut", [0, 1, 10, 0.5, -1])
def test_truncated_file_is_corrupt(tmp_path: Path, cut: float) -> None:
    data = model_bytes()
    n = int(len(data) * cut) if isinstance(cut, float) else (cut % len(data))
    p = tmp_path / "cut.onnx"
    p.write_bytes(data[:n])
    with pytest.raises(BundleCorruptError) as info:
        Bundle.load(p)
    assert str(p) in str(info.value)
    if n > 0:
        assert info.value.__cause__ is not None  # onnxruntime's own error, kept


def test_not_onnx(tmp_path: Path) -> None:
    p = tmp_path / "text.onnx"
    p.write_text("this is not a model\n" * 50)
    with pytest.raises(BundleCorruptError, match="not a readable ONNX"):
        Bundle.load(p)


def test_metadata_missing(tmp_path: Path) -> None:
    p = write_bundle(tmp_path / "bare.onnx", with_metadata=False)
    with pytest.raises(BundleCorruptError, match="not a tactedge bundle"):
        Bundle.load(p)


def test_metadata_invalid_json(tmp_path: Path) -> None:
    p = write_bundle(tmp_path / "j.onnx", metadata_text='{"format": "tactedge-bundle",')
    with pytest.raises(BundleCorruptError, match="JSON"):
        Bundle.load(p)


def test_unknown_format_version(tmp_path: Path) -> None:
    text = doc_with(make_metadata(), format_version=7)
    with pytest.raises(BundleVersionError, match="version 7"):
        Bundle.load(write_bundle(tmp_path / "v.onnx", metadata_text=text))


def test_graph_must_agree_with_metadata(tmp_path: Path) -> None:
    p = write_bundle(tmp_path / "k.onnx", logits_classes=5)  # metadata says 3 classes
    with pytest.raises(BundleCorruptError, match="logits"):
        Bundle.load(p)


def test_geometry_check() -> None:
    meta = make_metadata()
    check_geometry(meta, SensorGeometry())
    for other, reason in [
        (SensorGeometry(rows=3, cols=4), "3×4"),
        (SensorGeometry(rate_hz=500.0), "500 Hz"),
        (SensorGeometry(adc_bits=12), "12-bit"),
    ]:
        with pytest.raises(BundleGeometryError, match=reason):
            check_geometry(meta, other)


def test_session_options_are_robot_friendly() -> None:
    so = session_options()
    assert so.intra_op_num_threads == 1
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert "ALL" in str(so.graph_optimization_level)


def _sealed(meta_report_extra: dict[str, object] | None = None) -> bytes:
    from dataclasses import replace

    from tactedge.export.integrity import seal

    meta = make_metadata()

    def build(integrity: dict[str, object]) -> bytes:
        report = {**meta.report, "integrity": integrity, **(meta_report_extra or {})}
        return model_bytes(replace(meta, report=report))

    data, _ = seal(build)
    return data


def test_sealed_bundle_loads_and_a_flipped_byte_is_refused(tmp_path: Path) -> None:
    data = _sealed()
    p = tmp_path / "sealed.onnx"
    p.write_bytes(data)
    assert Bundle.load(p).metadata.report["integrity"]["algorithm"] == "sha256-self-zeroed"
    # Flip one byte inside the weights: still valid ONNX, quietly different answers.
    w1 = np.random.default_rng(0).normal(0, 0.1, (20 * 16, 4)).astype(np.float32)
    i = data.index(w1.tobytes()[:64]) + 9  # inside w1's raw data (same seed as the helper)
    bad = bytearray(data)
    bad[i] ^= 0x01
    p.write_bytes(bytes(bad))
    with pytest.raises(BundleCorruptError, match="integrity"):
        Bundle.load(p)


def test_unknown_integrity_record_is_refused(tmp_path: Path) -> None:
    from dataclasses import replace

    meta = make_metadata()
    meta = replace(meta, report={"integrity": {"algorithm": "crc32", "value": "1"}})
    with pytest.raises(BundleCorruptError, match="unknown integrity"):
        Bundle.load(write_bundle(tmp_path / "x.onnx", meta))
