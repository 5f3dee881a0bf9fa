#!/usr/bin/env python3
"""Check the house's import contract (pyproject.toml, [tool.importlinter]) with import-linter,
and that no two modules import each other, directly or round a loop (function-level imports
included: a cycle hidden inside a function is still a cycle).

    python .ci/import_contract.py [REPO]

export/ and bench/ are installed as tactedge.export and tactedge.bench from folders beside
tactedge/, which import-linter cannot see (it walks the package's own folder). So the
Python sources of the three are staged as the one tree they are once installed, and the
contract is checked there. Exit status 0: kept and acyclic; 1: not.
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


def cycles(tree: Path) -> list[list[str]]:
    """The groups of modules that import each other round a loop (Tarjan's strongly
    connected components of the import graph), each sorted, largest first."""
    import grimp  # import-linter's graph builder (the dev extra)

    sys.path.insert(0, str(tree))
    try:
        graph = grimp.build_graph("tactedge", exclude_type_checking_imports=True,
                                  cache_dir=None)
    finally:
        sys.path.remove(str(tree))
    edges = {m: sorted(graph.find_modules_directly_imported_by(m)) for m in graph.modules}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def visit(v: str) -> None:  # recursive: the graph is a few hundred modules deep at most
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for module in sorted(edges):
        if module not in index:
            visit(module)
    return sorted(groups, key=len, reverse=True)


def check(repo: Path) -> int:
    lint = Path(sys.executable).with_name("lint-imports")
    with tempfile.TemporaryDirectory(prefix="tactedge-imports-") as tmp:
        stage(repo, Path(tmp))
        env = {**os.environ, "PYTHONPATH": tmp}
        rc = subprocess.run([str(lint), "--no-cache", str(repo / "pyproject.toml")],
                            cwd=tmp, env=env).returncode
        found = cycles(Path(tmp))
    for group in found:
        print("import cycle: " + " <-> ".join(group))
    print(f"import cycles: {len(found)}")
    return 1 if rc or found else 0


if __name__ == "__main__":
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent.parent
    sys.exit(check(root))
