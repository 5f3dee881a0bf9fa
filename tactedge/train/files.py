"""Run files are written atomically (see :mod:`tactedge._atomic`); no torch."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tactedge._atomic import atomic_write_bytes

__all__ = ["atomic_write_bytes", "write_json"]


def write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())
