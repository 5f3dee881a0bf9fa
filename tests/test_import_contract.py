"""The house's import contract (pyproject.toml [tool.importlinter]) holds, and can break."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECK = ROOT / ".ci" / "import_contract.py"

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("importlinter") is None, reason="import-linter (dev extra) missing")


def _run(repo: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(CHECK), str(repo)], capture_output=True,
                          text=True, timeout=300)


def _copy(tmp: Path) -> Path:
    repo = tmp / "repo"
    for tree in ("tactedge", "export", "bench"):
        shutil.copytree(ROOT / tree, repo / tree, ignore=shutil.ignore_patterns(
            "*.so", "__pycache__", "models"))
    shutil.copy(ROOT / "pyproject.toml", repo / "pyproject.toml")
    return repo


def test_the_tree_keeps_the_contract() -> None:
    out = _run(ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "import cycles: 0" in out.stdout


def test_a_cycle_hidden_in_a_function_is_found(tmp_path: Path) -> None:
    repo = _copy(tmp_path)
    path = repo / "tactedge" / "wire" / "crc.py"  # decoder -> layouts -> crc -> decoder
    path.write_text(path.read_text() + "\n\ndef _loop() -> None:\n"
                    "    from tactedge.wire import decoder  # noqa: F401\n")
    out = _run(repo)
    assert out.returncode != 0
    groups = [line for line in out.stdout.splitlines() if line.startswith("import cycle: ")]
    planted = {"tactedge.wire.crc", "tactedge.wire.decoder", "tactedge.wire.layouts"}
    assert any(planted <= set(g.removeprefix("import cycle: ").split(" <-> ")) for g in groups)


@pytest.mark.parametrize(("where", "line", "contract"), [
    ("tactedge/runtime/fusion.py", "import tactedge.train.model", "runtime never imports"),
    ("export/quantize.py", "import tactedge.recalibrate.heads", "export never imports"),
    ("tactedge/wire/crc.py", "import tactedge.sources.sim", "the robot side below"),
])
def test_a_forbidden_arrow_breaks_it(tmp_path: Path, where: str, line: str,
                                     contract: str) -> None:
    repo = _copy(tmp_path)
    path = repo / where
    path.write_text(path.read_text() + f"\n\ndef _arrow() -> None:\n    {line}\n")
    out = _run(repo)
    assert out.returncode != 0
    assert f"{contract}" in out.stdout and "BROKEN" in out.stdout
