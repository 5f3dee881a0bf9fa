"""The grid's report: Table II (Markdown, JSON, PNGs) from the finished cells under OUT.

The tables and plots themselves are :mod:`tactedge.experiment.table`'s; this
module gathers the cells of the current protocol, notes which rows mix machines
(CPU, device, precision, freed memory: their times do not compare) and writes
``table2.md``, ``table2.json`` and, at the end of a grid, ``table2.png`` and
``time.png``. No torch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from tactedge._atomic import atomic_write_text
from tactedge.experiment import table as table2
from tactedge.experiment.cells import cell_key, finished_cells, read_json
from tactedge.experiment.plan import Cell, GridRequest
from tactedge.machine import describe_cpu
from tactedge.train.files import write_json

__all__ = ["report"]


def _machine_of(rec: Mapping[str, Any]) -> str:
    """Where and how a cell ran: CPU (with family/model and ISA where recorded), device,
    precision, and whether freed memory was kept. Cells of different machines differ in
    time by several-fold, keeping freed memory cuts a pretraining's CPU time by up to
    half, and bf16 against fp32 training may differ in accuracy: the report says which
    rows mix them."""
    cpu = rec.get("cpu")
    name = describe_cpu(cpu) if isinstance(cpu, Mapping) else str(rec.get("cpu_model"))
    heap = rec.get("freed_memory") or "returned"  # tactedge._heap; older cells: returned
    return (f"{name}, {rec.get('device')}, {rec.get('precision')}"
            + ("" if heap == "returned" else f", freed memory {heap}"))


def _hardware_notes(cells: Sequence[Mapping[str, Any]]) -> list[str]:
    if not cells:
        return []
    machines: dict[str, int] = {}
    rows: dict[tuple[str, str], set[str]] = {}
    for r in cells:
        m = _machine_of(r)
        machines[m] = machines.get(m, 0) + 1
        rows.setdefault((str(r["method"]), str(r["setting"])), set()).add(m)
    notes = ["Hardware (CPU, device, training precision): "
             + "; ".join(f"{m}: {n} cell{'s' if n != 1 else ''}"
                           for m, n in sorted(machines.items())) + "."]
    mixed = [f"{method} {setting}" for (method, setting), ms in sorted(rows.items())
             if len(ms) > 1]
    if mixed:
        notes.append("Rows whose seeds ran on more than one of these (their times do not "
                     "compare, and their spread includes the machine's): "
                     + ", ".join(mixed) + ".")
    return notes



def report(out: Path, req: GridRequest | None, plan: Sequence[Cell] | None = None,
           missing: Sequence[str] = (), plots: bool = True) -> dict[str, Any]:
    """Table II (Markdown + JSON, and PNGs with ``plots``) from the cells under ``out``."""
    out = Path(out)
    stale: list[dict[str, Any]] = []
    cells = finished_cells(out, stale)
    manifest = read_json(out / "grid.json") or {}
    profile = manifest.get("profile") or (req.profile if req else "?")
    if plan is not None:
        keys = {(c.method, c.setting, c.seed) for c in plan}
        cells = [r for r in cells if cell_key(r) in keys]
        stale = [r for r in stale if cell_key(r) in keys]
    table = table2.aggregate(cells)
    comps = table2.compare(table)
    planned = len(plan) if plan is not None else None
    complete = planned is not None and len(cells) == planned and not missing
    notes = [f"Profile `{profile}`; {len(cells)} finished cells"
             + (f" of {planned} planned" if planned is not None else "")
             + ("" if complete else " — **partial**: n per cell says how many seeds finished")
             + "."]
    if stale:
        notes.append(f"{len(stale)} cells of an older fine-tuning protocol are left out "
                     "(a rerun of the grid fine-tunes them again).")
    if missing:
        notes.append(f"Methods not available in this build: {', '.join(missing)}.")
    notes += _hardware_notes(cells)
    title = f"Table II ({profile} profile)"
    md = table2.render_markdown(table, comps, title, notes)
    doc = {"format": "tactedge-table2/1", "profile": profile, "complete": complete,
           "cells_finished": len(cells), "cells_planned": planned, "missing_methods": list(missing),
           "table": table, "comparisons": comps,
           "cost": [{k: r.get(k) for k in ("method", "setting", "seed", "test_accuracy",
                                            "total_seconds")}
                    | {"pretrain_seconds": (r["pretrain"] or {}).get("seconds", 0.0),
                       "pretrain_epochs": (r["pretrain"] or {}).get("epochs", 0),
                       "finetune_seconds": r["finetune"]["seconds"],
                       "finetune_epochs": r["finetune"]["epochs_run"],
                       "machine": _machine_of(r)} for r in cells],
           "request": _req_dict(req)}
    write_json(out / "table2.json", doc)
    atomic_write_text(out / "table2.md", md)
    if plots and cells:
        table2.plot_table(table, out / "table2.png", title)
        table2.plot_time(cells, out / "time.png",
                         f"test accuracy against training time ({profile} profile)",
                         machine_of=_machine_of)
    doc["markdown"] = md
    return doc


def _req_dict(req: GridRequest | None) -> dict[str, Any] | None:
    if req is None:
        return None
    d = asdict(req)
    d.pop("progress", None)
    d.pop("status_seconds", None)
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}
