"""Writing a bundle on the robot: the parent's graph, new metadata, a fresh seal.

No onnx, no torch: the metadata entry is replaced by a top-level protobuf walk
and sealed, loaded back through the runtime's own loader and run once before
anyone may write it to disk — the export's own road
(:func:`tactedge.runtime.sealing.seal_and_verify`).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from tactedge._atomic import atomic_write_bytes
from tactedge.errors import RecalibrationError
from tactedge.runtime.metadata import BundleMetadata
from tactedge.runtime.sealing import seal_and_verify, with_metadata

__all__ = ["bundle_bytes", "write_bundle"]


def bundle_bytes(parent: bytes, meta: BundleMetadata) -> bytes:
    """The parent's graph with ``meta`` as its metadata, sealed and verified."""

    def build(record: dict[str, object]) -> bytes:
        sealed = replace(meta, report={**meta.report, "integrity": record})
        return with_metadata(parent, sealed.to_json())

    x = np.zeros((1, 1, meta.window.length, meta.geometry.taxels), np.float32)
    data, _ = seal_and_verify(build, RecalibrationError, "the new bundle", x)
    return data


def write_bundle(path: str | os.PathLike[str], data: bytes, parent: Path | None = None) -> None:
    """Write ``data`` to ``path`` atomically; refuses to overwrite ``parent``."""
    target = Path(path)
    if parent is not None and target.exists() and target.resolve() == parent.resolve():
        raise RecalibrationError(f"--out {target} is the parent bundle; it is never modified")
    atomic_write_bytes(target, data)
