"""Bundle metadata: round trip and strict validation."""

from __future__ import annotations

import json
from typing import Any

import pytest
from runtime_bundles import make_metadata

from tactedge.errors import BundleCorruptError, BundleVersionError
from tactedge.geometry import SensorGeometry
from tactedge.runtime.metadata import FORMAT_VERSION, BundleMetadata


def test_round_trip_exact() -> None:
    meta = make_metadata(length=30, stride=7, classes=5, dim=8, geometry=SensorGeometry(2, 3))
    text = meta.to_json()
    assert BundleMetadata.from_json(text) == meta
    assert BundleMetadata.from_json(text.encode()) == meta
    doc = json.loads(text)
    assert doc["format"] == "tactedge-bundle" and doc["format_version"] == FORMAT_VERSION
    assert doc["inputs"] == {"window": ["N", 1, 30, 6]}
    assert doc["outputs"] == {"logits": ["N", 5], "embedding": ["N", 8]}


def _doc(**changes: Any) -> dict[str, Any]:
    doc = make_metadata().to_dict()
    doc.update(changes)
    return doc


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"format": "something-else"}, "format"),
        ({"format_version": "1"}, "format_version"),
        ({"class_names": []}, "class_names"),
        ({"class_names": ["a", "a", "b"]}, "unique"),
        ({"class_names": "abc"}, "class_names"),
        ({"precision": "fp16"}, "precision"),
        ({"geometry": {"rows": 0, "cols": 4, "rate_hz": 750.0, "adc_bits": 8}}, "geometry"),
        ({"window": {"length": 20}}, "window"),
        ({"normalization": {"mode": "fixed"}}, "normalization"),
        ({"provenance": {"dataset": "x"}}, "provenance"),
        ({"inputs": {"window": ["N", 1, 99, 16]}}, "inputs"),
        ({"outputs": {"logits": ["N", 3]}}, "outputs"),
        ({"outputs": {"logits": ["N", 4], "embedding": ["N", 4]}}, "outputs"),
        ({"surprise": 1}, "unknown"),
    ],
)
def test_strict_validation_names_the_field(change: dict[str, Any], reason: str) -> None:
    with pytest.raises(BundleCorruptError, match=reason):
        BundleMetadata.from_json(json.dumps(_doc(**change)))


def test_missing_field_refused() -> None:
    doc = _doc()
    del doc["report"]
    with pytest.raises(BundleCorruptError, match="missing"):
        BundleMetadata.from_dict(doc)


@pytest.mark.parametrize("bad", ["", "{", "[1, 2]", '{"format": NaN}', "null"])
def test_not_json_or_not_object(bad: str) -> None:
    with pytest.raises(BundleCorruptError):
        BundleMetadata.from_json(bad)


def test_normalization_must_match_taxels_and_be_finite() -> None:
    norm = _doc()["normalization"]
    with pytest.raises(BundleCorruptError, match="16"):
        BundleMetadata.from_dict(_doc(normalization={**norm, "offset": [0.0] * 3}))
    with pytest.raises(BundleCorruptError, match="positive"):
        BundleMetadata.from_dict(_doc(normalization={**norm, "scale": [0.0] * 16}))


def test_unknown_version_is_a_version_error() -> None:
    # Checked before anything else: a newer format may differ in every other field.
    with pytest.raises(BundleVersionError, match="upgrade"):
        BundleMetadata.from_json(json.dumps({"format": "tactedge-bundle", "format_version": 3}))


def test_writer_cannot_build_what_the_reader_refuses() -> None:
    meta = make_metadata()
    with pytest.raises(BundleCorruptError):
        BundleMetadata(
            class_names=meta.class_names,
            geometry=meta.geometry,
            window=meta.window,
            normalization=meta.normalization,
            precision="int8",
            embedding_dim=4,
            provenance={"dataset": "x"},
        )


def test_plain_json_turns_numpy_into_compact_plain_json() -> None:
    import json

    import numpy as np

    from tactedge.runtime.metadata import plain_json

    doc = plain_json({"a": np.float32(0.1234567891), 1: [np.int64(3), np.bool_(True)],
                      "inf": float("inf"), "t": (np.float64(2.0),)})
    assert doc == {"a": 0.123457, "1": [3, True], "inf": None, "t": [2.0]}
    assert type(doc["1"][0]) is int and type(doc["1"][1]) is bool
    json.dumps(doc)  # numpy scalars would make this raise
