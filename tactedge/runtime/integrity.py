"""The bundle's integrity digest: one implementation, for the export and the robot.

ONNX has no checksum: a flipped byte in a weight tensor still parses and runs,
giving quietly wrong answers. A sealed bundle stores a SHA-256 of its own file
in the metadata report (``report["integrity"]``). Since the digest is part of
the file it covers, it is computed with its own 64 characters set to ``"0"``
and then written in; checking replaces it with zeros again and re-hashes.

Pure hashlib (no onnx, no torch): the export (``tactedge.export.integrity``
re-exports this module), the runtime loader and the robot-side bundle writer
(:mod:`tactedge.recalibrate`) all seal and check with exactly this code.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from typing import Any

__all__ = ["ALGORITHM", "PLACEHOLDER", "check", "file_digest", "file_sha256", "is_record", "seal"]

ALGORITHM = "sha256-self-zeroed"
PLACEHOLDER = "0" * 64


def seal(build: Callable[[dict[str, Any]], bytes]) -> tuple[bytes, str]:
    """``build(integrity)`` must return the bundle bytes with ``integrity`` in the report;
    returns the sealed bytes and the digest."""
    data = build({"algorithm": ALGORITHM, "sha256": PLACEHOLDER})
    marker = PLACEHOLDER.encode()
    if data.count(marker) != 1:
        raise ValueError("the integrity placeholder must occur exactly once in the bundle")
    digest = hashlib.sha256(data).hexdigest()
    return data.replace(marker, digest.encode()), digest


def is_record(integrity: Any) -> bool:
    """True when ``integrity`` has the shape of a record this module writes."""
    if not isinstance(integrity, dict) or integrity.get("algorithm") != ALGORITHM:
        return False
    digest = integrity.get("sha256")
    return isinstance(digest, str) and len(digest) == 64


def check(data: bytes, integrity: Any) -> bool:
    """True when ``data`` is the file ``integrity`` (the report's entry) was sealed for."""
    if not is_record(integrity):
        return False
    marker = str(integrity["sha256"]).encode()
    if data.count(marker) != 1:
        return False
    return hashlib.sha256(data.replace(marker, PLACEHOLDER.encode())).hexdigest() == str(
        integrity["sha256"]
    )


def file_digest(data: bytes) -> str:
    """SHA-256 of the file as it is: what lineage records name a parent bundle by."""
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file read in 1 MiB blocks (a dataset need not fit in RAM): how
    provenance names a dataset, the same on every machine."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
