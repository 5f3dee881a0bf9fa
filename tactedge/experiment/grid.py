"""The Table II grid run: every unfinished cell, over ``jobs`` processes, then the report.

A rerun skips finished cells (of the current fine-tuning protocol: one recorded
under an older one is fine-tuned again from its cached encoder); cells a killed
run left half done go first; a killed run loses at most the epochs in progress.
Cells run in parallel over ``jobs`` processes (torch threads per job = cores /
jobs); CUDA is used where present (``device="auto"``). Each cell writes its
training progress, one line per epoch, to ``OUT/logs/<cell>.log``; a grid says
when each cell starts and finishes and, every ``status_seconds`` while cells
run, the last line of each running cell's log.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import replace
from pathlib import Path
from typing import Any

from tactedge.errors import ConfigError
from tactedge.experiment.cells import (
    cell_key,
    cell_log,
    finished_cells,
    has_checkpoint,
    last_line,
    read_json,
    run_cell,
)
from tactedge.experiment.plan import Cell, GridRequest, available_methods, check_data, plan_cells
from tactedge.experiment.report import report
from tactedge.train.files import write_json

__all__ = ["GRID_FORMAT", "run_grid"]

GRID_FORMAT = "tactedge-table2-grid/1"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()



def _worker_init() -> None:
    # a child of a spawned pool inherits nothing; keep BLAS from oversubscribing the cores
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _grid_manifest(req: GridRequest, data_sha: str, un_sha: str) -> dict[str, Any]:
    return {"format": GRID_FORMAT, "profile": req.profile, "data_sha256": data_sha,
            "unlabelled_sha256": un_sha or None}


def _claim_out(req: GridRequest, manifest: dict[str, Any]) -> None:
    """Refuse to mix cells of another profile or other data into one OUT directory."""
    path = req.out / "grid.json"
    old = read_json(path)
    if old is not None:
        for k in ("profile", "data_sha256"):
            if old.get(k) != manifest[k]:
                raise ConfigError(
                    f"{req.out} holds a grid with {k} {old.get(k)!r}, not {manifest[k]!r}; "
                    "choose another --out"
                )
        if old.get("unlabelled_sha256") and manifest["unlabelled_sha256"] and \
                old["unlabelled_sha256"] != manifest["unlabelled_sha256"]:
            raise ConfigError(f"{req.out} was pretrained on another unlabelled corpus")
        manifest = {**old, **{k: v for k, v in manifest.items() if v is not None}}
    write_json(path, manifest)


def run_grid(req: GridRequest) -> dict[str, Any]:
    """Run every unfinished cell of the grid, then write the tables; return the report."""
    out = Path(req.out)
    plan = plan_cells(req)
    check_data(req)
    available = set(available_methods())
    missing = sorted({c.method for c in plan} - available)
    data_sha = _sha256(req.data)
    un_sha = _sha256(req.unlabelled) if req.unlabelled else ""
    _claim_out(replace(req, out=out), _grid_manifest(req, data_sha, un_sha))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    threads = req.threads or max(1, (cores or 1) // req.jobs)
    stale: list[dict[str, Any]] = []
    done = {cell_key(r) for r in finished_cells(out, stale)}
    todo = [
        replace(c, data=Path(req.data).resolve(), data_sha256=data_sha,
                unlabelled=Path(req.unlabelled).resolve() if req.unlabelled else None,
                unlabelled_sha256=un_sha, profile=req.profile, device=req.device,
                threads=threads, out=out)
        for c in plan if c.method in available and (c.method, c.setting, c.seed) not in done
    ]
    # cells a killed run left half done go first, so their epochs are not left waiting
    started = {c.id for c in todo if has_checkpoint(c)}
    todo.sort(key=lambda c: c.id not in started)
    planned = {(c.method, c.setting, c.seed) for c in plan}
    redo = [r for r in stale if cell_key(r) in planned]
    say = req.progress or (lambda _msg: None)
    say(f"{len(plan)} cells: {len(plan) - len(todo)} finished or unavailable, {len(todo)} to run"
        f" ({req.jobs} job(s) × {threads} thread(s))"
        + (f"; {len(started)} {'goes' if len(started) == 1 else 'go'} on from epoch checkpoints"
           if started else "")
        + (f"; not available yet: {missing}" if missing else "")
        + (f"; {len(redo)} of an older fine-tuning protocol, rerun" if redo else ""))
    t0 = time.perf_counter()
    n_done = 0

    def finished(rec: dict[str, Any]) -> None:
        nonlocal n_done
        n_done += 1
        say(f"[{n_done}/{len(todo)}] {rec['method']} {rec['setting']} seed {rec['seed']}: "
            f"test {rec['test_accuracy']:.1%}, {rec['total_seconds']:.0f} s")
        report(out, req, plan, missing, plots=False)

    if todo:
        say(f"progress of each cell: {out / 'logs'}/<cell>.log (one line per epoch)")
    _run_cells(req, todo, finished, say, t0)
    rep = report(out, req, plan, missing, plots=True)
    rep["grid_seconds"] = time.perf_counter() - t0
    return rep


def _run_cells(req: GridRequest, todo: Sequence[Cell],
               finished: Callable[[dict[str, Any]], None], say: Callable[[str], None],
               t0: float) -> None:
    """Run ``todo`` in this process (``jobs == 1``) or over a pool of ``jobs`` processes,
    handing each record to ``finished`` as it comes and saying what runs meanwhile."""
    if req.jobs == 1:
        for c in todo:
            say(f"running {c.method} {c.setting} seed {c.seed}")
            finished(run_cell(c))
        return
    with ProcessPoolExecutor(req.jobs, mp_context=mp.get_context("spawn"),
                             initializer=_worker_init) as pool:
        cells = {pool.submit(run_cell, c): c for c in todo}
        pending: set[Future[dict[str, Any]]] = set(cells)
        while pending:
            ready, pending = wait(pending, timeout=req.status_seconds,
                                  return_when=FIRST_COMPLETED)
            for f in ready:
                finished(f.result())
            if not ready:
                _say_running(say, Path(req.out), [cells[f] for f in pending if f.running()],
                             time.perf_counter() - t0)


def _say_running(say: Callable[[str], None], out: Path, running: Sequence[Cell],
                 elapsed: float) -> None:
    for c in running:
        say(f"  [{elapsed / 60:.0f} min] running {c.method} {c.setting} seed {c.seed}: "
            f"{last_line(cell_log(out, c)) or 'starting'}")


