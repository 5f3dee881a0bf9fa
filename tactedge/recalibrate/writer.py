"""Writing a bundle on the robot: the parent's graph, new metadata, a fresh seal.

No onnx, no torch: the metadata entry is replaced by a top-level protobuf walk
(:mod:`tactedge.runtime.onnx_props`), sealed with the one integrity digest
(:mod:`tactedge.runtime.integrity`), then loaded back through the runtime's own
loader and run once before anyone may write it to disk.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from tactedge._atomic import atomic_write_bytes
from tactedge.errors import BundleError, RecalibrationError
from tactedge.runtime import integrity, onnx_props
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.metadata import METADATA_KEY, BundleMetadata

__all__ = ["bundle_bytes", "write_bundle"]


def bundle_bytes(parent: bytes, meta: BundleMetadata) -> bytes:
    """The parent's graph with ``meta`` as its metadata, sealed and verified."""

    def build(record: dict[str, object]) -> bytes:
        sealed = replace(meta, report={**meta.report, "integrity": record})
        return onnx_props.with_props(parent, {METADATA_KEY: sealed.to_json()})

    try:
        data, _ = integrity.seal(build)
    except ValueError as exc:
        raise RecalibrationError(f"cannot seal the new bundle: {exc}") from exc
    try:
        loaded = Bundle.from_bytes(data)
        x = np.zeros((1, 1, meta.window.length, meta.geometry.taxels), np.float32)
        logits, _ = loaded.run(x)
    except BundleError as exc:
        raise RecalibrationError(f"the runtime refuses the new bundle: {exc}") from exc
    if logits.shape != (1, meta.num_classes) or not np.isfinite(logits).all():
        raise RecalibrationError("the new bundle gives no finite logits of the right size")
    return data


def write_bundle(path: str | os.PathLike[str], data: bytes, parent: Path | None = None) -> None:
    """Write ``data`` to ``path`` atomically; refuses to overwrite ``parent``."""
    target = Path(path)
    if parent is not None and target.exists() and target.resolve() == parent.resolve():
        raise RecalibrationError(f"--out {target} is the parent bundle; it is never modified")
    atomic_write_bytes(target, data)
