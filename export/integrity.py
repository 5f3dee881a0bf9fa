"""The bundle's integrity digest: the export uses the robot side's one implementation.

See :mod:`tactedge.runtime.integrity` (pure hashlib, no onnx or torch), which the
runtime loader and the robot-side bundle writer use too.
"""

from __future__ import annotations

from tactedge.runtime.integrity import ALGORITHM, PLACEHOLDER, check, file_sha256, seal

__all__ = ["ALGORITHM", "PLACEHOLDER", "check", "file_sha256", "seal"]
