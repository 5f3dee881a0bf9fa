"""constraints.txt: what the README's install commands pin, and that it resolves here."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CPU_INDEX = "https://download.pytorch.org/whl/cpu"


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            m = re.fullmatch(r"([A-Za-z0-9_.-]+)==([0-9][0-9A-Za-z.]*)", line)
            assert m, f"constraints.txt: {line!r} is not an exact NAME==VERSION pin"
            pins[m[1].lower()] = m[2]
    return pins


def test_torch_is_pinned_to_one_exact_version() -> None:
    pins = _pins()
    # A version only: the CPU or CUDA build is chosen by the index (README), and a local
    # label such as +cpu would not exist on PyPI for macOS or Windows.
    assert re.fullmatch(r"\d+\.\d+\.\d+", pins["torch"]), pins
    floor = re.search(r'"torch>=([0-9.]+)"', (ROOT / "pyproject.toml").read_text())
    assert floor is not None
    pin = tuple(int(x) for x in pins["torch"].split("."))
    assert pin >= tuple(int(x) for x in floor[1].split("."))


def test_readme_names_the_cpu_index_and_the_pin() -> None:
    readme = (ROOT / "README.md").read_text()
    assert f"--extra-index-url {CPU_INDEX}" in readme
    assert f"torch=={_pins()['torch']}" in readme
    assert "pins the CPU build" not in readme  # the pin is a version, not a build


@pytest.mark.slow
def test_the_pins_resolve_here(tmp_path: Path) -> None:
    """What `pip install -c constraints.txt torch` would install, from this machine's
    configured indexes, without installing it."""
    report = tmp_path / "report.json"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--no-deps",
         "--quiet", "--report", str(report), "-c", str(ROOT / "constraints.txt"), "torch"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    (item,) = json.loads(report.read_text())["install"]
    version = item["metadata"]["version"]
    assert item["metadata"]["name"].lower() == "torch"
    assert version.split("+")[0] == _pins()["torch"], version


def test_the_checkers_that_ci_runs_are_pinned() -> None:
    """A new ruff or mypy release must not fail unchanged code on a fresh CI machine:
    CI installs with constraints.txt, so each checker it runs is pinned there."""
    ci = (ROOT / ".ci" / "run").read_text()
    pins = _pins()
    for tool in ("ruff", "mypy"):
        assert f".venv/bin/{tool} " in ci, f".ci/run no longer runs {tool}"
        assert tool in pins, f".ci/run runs {tool}, but constraints.txt does not pin it"
