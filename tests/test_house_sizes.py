"""The house's size limits on the package and the export: no function over 60 lines, no
class over 250, no module over 500 (.ci/house_metrics.py prints where one is)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_no_function_class_or_module_is_over_its_limit() -> None:
    out = subprocess.run([sys.executable, str(ROOT / ".ci" / "house_metrics.py"),
                          str(ROOT / "tactedge"), str(ROOT / "export")],
                         capture_output=True, text=True, check=True, timeout=120).stdout
    over = [line for line in out.splitlines() if line.startswith(("FUNC", "CLASS", "MODULE"))]
    assert over == [], "\n".join(over)
    assert "# 0 long functions, 0 long classes, 0 long modules" in out
