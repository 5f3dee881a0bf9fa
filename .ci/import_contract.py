#!/usr/bin/env python3
"""Check the house's import contract (pyproject.toml, [tool.importlinter]) with import-linter.

    python .ci/import_contract.py [REPO]

export/ and bench/ are installed as tactedge.export and tactedge.bench from folders beside
tactedge/, which import-linter cannot see (it walks the package's own folder). So the
Python sources of the three are staged as the one tree they are once installed, and the
contract is checked there. Exit status: import-linter's (0: kept, 1: broken).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

# folder in the repository -> where the installed package has it
TREES = {"tactedge": "tactedge", "export": "tactedge/export", "bench": "tactedge/bench"}


def stage(repo: Path, dest: Path) -> None:
    for src, to in TREES.items():
        for path in (repo / src).rglob("*.py"):
            if ".venv" in path.parts:
                continue
            target = dest / to / path.relative_to(repo / src)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, target)


def check(repo: Path) -> int:
    lint = Path(sys.executable).with_name("lint-imports")
    with tempfile.TemporaryDirectory(prefix="tactedge-imports-") as tmp:
        stage(repo, Path(tmp))
        env = {**os.environ, "PYTHONPATH": tmp}
        return subprocess.run([str(lint), "--no-cache", str(repo / "pyproject.toml")],
                              cwd=tmp, env=env).returncode


if __name__ == "__main__":
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent.parent
    sys.exit(check(root))
