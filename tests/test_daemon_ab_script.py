from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_ab_script_runs_the_daemon_from_each_tree(tmp_path: Path) -> None:
    other = tmp_path / "b"
    other.symlink_to(ROOT)  # the same code under a second name: two trees, one build
    out = subprocess.run(
        [sys.executable, "-m", "tactedge.bench.daemon_ab", "--seconds", "1.5",
         "--rounds", "2", "--json", str(ROOT), str(other)],
        capture_output=True, text=True, check=True, timeout=240,
    )
    doc = json.loads(out.stdout)
    assert set(doc["trees"]) == {str(ROOT), str(other)} and len(doc["load_avg_1m"]) == 5
    for v in doc["trees"].values():
        assert v["classified"] + v["not_in_contact"] > 0 and v["cpu_share"] > 0
        if v["classified"]:
            assert v["after_ready_ms"]["p50"] is not None


def test_the_ab_script_refuses_what_is_no_source_tree(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "tactedge.bench.daemon_ab", str(tmp_path), str(ROOT)],
        capture_output=True, text=True,
    )
    assert out.returncode == 2 and "is not a tactedge source tree" in out.stderr
