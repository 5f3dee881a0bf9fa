"""Tiny test bundles built with onnx.helper (the dev extra), independent of the export room.

The graph is linear: ``window [N, 1, L, T] → flatten → embedding = x·W1 → logits = e·W2 + b``,
with the same metadata document the export writes.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tactedge.frame import FrameBatch
from tactedge.geometry import SensorGeometry, WindowSpec
from tactedge.runtime.metadata import METADATA_KEY, BundleMetadata

# The model shipped until 2026-12-23 (integrity 156201e0…): a real format version 1 bundle
# whose int8 first layer is on an 8-bit grid (not portable), so it saturates on CPUs without
# VNNI. The shipped model was rebuilt portable then (docs/export.md); this one stays the
# tests' real-world old bundle.
LEGACY_SHIPPED = Path(__file__).parent / "bundles" / "shipped-v1-2026-12-15.onnx"


def norm_dict(taxels: int, offset: float = 0.0, scale: float = 1.0) -> dict[str, Any]:
    return {
        "mode": "fixed",
        "offset": [offset] * taxels,
        "scale": [scale] * taxels,
        "clip": 8.0,
        "adc_max": 255,
    }


def make_metadata(
    length: int = 20,
    stride: int = 5,
    classes: int = 3,
    dim: int = 4,
    geometry: SensorGeometry | None = None,
    contact: dict[str, Any] | None = None,
    baseline: dict[str, Any] | None = None,
) -> BundleMetadata:
    g = geometry or SensorGeometry()
    return BundleMetadata(
        class_names=tuple(f"material_{k}" for k in range(classes)),
        geometry=g,
        window=WindowSpec(length, stride),
        normalization=norm_dict(g.taxels, offset=100.0, scale=50.0),
        precision="fp32",
        embedding_dim=dim,
        provenance={
            "dataset": "test",
            "method": "linear",
            "split": "none",
            "seed": 0,
            "code_version": "test",
        },
        report={"accuracy": None},
        contact=contact,
        baseline=baseline,
    )


def model_bytes(
    meta: BundleMetadata | None = None,
    *,
    metadata_text: str | None = None,
    with_metadata: bool = True,
    seed: int = 0,
    logits_classes: int | None = None,
) -> bytes:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    meta = meta or make_metadata()
    length, taxels = meta.window.length, meta.geometry.taxels
    k = logits_classes or meta.num_classes
    d = meta.embedding_dim
    rng = np.random.default_rng(seed)
    w1 = rng.normal(0, 0.1, (length * taxels, d)).astype(np.float32)
    w2 = rng.normal(0, 1.0, (d, k)).astype(np.float32)
    b = np.zeros(k, np.float32)
    inits = [
        numpy_helper.from_array(np.array([-1, length * taxels], np.int64), "shape"),
        numpy_helper.from_array(w1, "w1"),
        numpy_helper.from_array(w2, "w2"),
        numpy_helper.from_array(b, "b"),
    ]
    nodes = [
        helper.make_node("Reshape", ["window", "shape"], ["flat"]),
        helper.make_node("MatMul", ["flat", "w1"], ["embedding"]),
        helper.make_node("MatMul", ["embedding", "w2"], ["z"]),
        helper.make_node("Add", ["z", "b"], ["logits"]),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny",
        [helper.make_tensor_value_info("window", TensorProto.FLOAT, ["N", 1, length, taxels])],
        [
            helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", k]),
            helper.make_tensor_value_info("embedding", TensorProto.FLOAT, ["N", d]),
        ],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 9
    if with_metadata:
        text = metadata_text if metadata_text is not None else meta.to_json()
        helper.set_model_props(model, {METADATA_KEY: text})
    onnx.checker.check_model(model)
    return bytes(model.SerializeToString())


def write_bundle(path: Path, meta: BundleMetadata | None = None, **kw: Any) -> Path:
    path.write_bytes(model_bytes(meta, **kw))
    return path


def doc_with(meta: BundleMetadata, **changes: Any) -> str:
    doc = meta.to_dict()
    doc.update(changes)
    return json.dumps(doc)


@dataclass
class ListSource:
    """A stand-in FrameSource: fixed batches, a geometry, iterable."""

    batches: list[FrameBatch]
    geometry: SensorGeometry = SensorGeometry()

    def __iter__(self) -> Iterator[FrameBatch]:
        return iter(self.batches)


# An absolute POSIX path with at least one folder ("/tmp/x", "/home/u/..."), or a Windows drive.
_ABSOLUTE = re.compile(r"(?:^|[\s\"'=:,(\[])/[\w.$-]+/|(?:^|[\s\"'=(])[A-Za-z]:\\")


def machine_specific(doc: Any, where: str = "") -> list[str]:
    """Every string in a metadata document that names a path of the machine that wrote it:
    an absolute path, or the temp folder. ``[]`` for a portable document."""
    import tempfile

    tmp = tempfile.gettempdir()
    if isinstance(doc, dict):
        return [f for k, v in doc.items() for f in machine_specific(v, f"{where}.{k}")]
    if isinstance(doc, list):
        return [f for i, v in enumerate(doc) for f in machine_specific(v, f"{where}[{i}]")]
    if isinstance(doc, str) and (_ABSOLUTE.search(doc) or tmp in doc or "/tmp" in doc):
        return [f"{where} = {doc!r}"]
    return []


def bundle_document(path: Path) -> dict[str, Any]:
    """The bundle's metadata JSON as written, read with onnx (not the runtime's parser)."""
    import onnx

    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    doc: dict[str, Any] = json.loads(props[METADATA_KEY])
    return doc
