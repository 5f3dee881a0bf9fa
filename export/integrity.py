"""A checksum over the whole bundle file, carried inside the bundle itself.

ONNX has no checksum: a flipped byte in a weight tensor still parses and runs,
giving quietly wrong answers. The export stores a SHA-256 of the file in the
metadata report (``report["integrity"]``). Since the digest is part of the file
it covers, it is computed with its own 64 characters set to ``"0"`` and then
written in; checking replaces it with zeros again and re-hashes. Pure hashlib:
the robot can check a bundle without onnx or torch.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Any

__all__ = ["ALGORITHM", "PLACEHOLDER", "check", "seal"]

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


def check(data: bytes, integrity: Any) -> bool:
    """True when ``data`` is the file ``integrity`` (the report's entry) was sealed for."""
    if not isinstance(integrity, dict) or integrity.get("algorithm") != ALGORITHM:
        return False
    digest = integrity.get("sha256")
    if not isinstance(digest, str) or len(digest) != 64:
        return False
    marker = digest.encode()
    if data.count(marker) != 1:
        return False
    return hashlib.sha256(data.replace(marker, PLACEHOLDER.encode())).hexdigest() == digest
