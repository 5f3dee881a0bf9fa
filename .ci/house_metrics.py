#!/usr/bin/env python3
"""The house's sizes: functions over 60 lines, classes over 250, modules over 500, and the
imports of tactedge modules made inside a function (each should say why, in a comment).

    python .ci/house_metrics.py [PATH ...]     (default: tactedge export)

tests/test_house_sizes.py holds tactedge/ and export/ to the three limits.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

LIMITS = {"function": 60, "class": 250, "module": 500}


def files(paths: list[str]) -> Iterator[Path]:
    for p in map(Path, paths):
        if p.is_dir():
            yield from sorted(q for q in p.rglob("*.py") if ".venv" not in q.parts)
        else:
            yield p


def _tactedge_import(node: ast.AST) -> str | None:
    if isinstance(node, ast.ImportFrom) and node.module and (
            node.level or node.module.startswith("tactedge")):
        return "." * node.level + node.module
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names if a.name.startswith("tactedge")]
        return names[0] if names else None
    return None


def report(path: Path) -> Iterator[tuple[str, str]]:
    src = path.read_text()
    lines = len(src.splitlines())
    if lines > LIMITS["module"]:
        yield "MODULE", f"{path}: {lines} lines"
    for node in ast.walk(ast.parse(src)):
        length = (node.end_lineno or node.lineno) - node.lineno + 1 if isinstance(
            node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) else 0
        if isinstance(node, ast.ClassDef) and length > LIMITS["class"]:
            yield "CLASS", f"{path}:{node.lineno} {node.name} {length}"
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if length > LIMITS["function"]:
                yield "FUNC", f"{path}:{node.lineno} {node.name} {length}"
            for sub in ast.walk(node):
                name = _tactedge_import(sub)
                if name is not None:
                    yield "LOCALIMPORT", f"{path}:{sub.lineno} {name} in {node.name}"


def main(argv: list[str]) -> int:
    counts = {"FUNC": 0, "CLASS": 0, "MODULE": 0, "LOCALIMPORT": 0}
    for path in files(argv or ["tactedge", "export"]):
        for kind, where in report(path):
            counts[kind] += 1
            print(kind, where)
    print(f"# {counts['FUNC']} long functions, {counts['CLASS']} long classes, "
          f"{counts['MODULE']} long modules, {counts['LOCALIMPORT']} in-function tactedge "
          "imports")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
