"""One cell of the Table II grid: pretrain (or reuse), fine-tune, score, record.

1. *pretrain* (``method != "none"``): an encoder from the cell's pretraining data,
   cached under ``OUT/encoders/<key>/`` (:func:`tactedge.experiment.plan.encoder_key`),
   built once under a lock by whichever cell needs it first;
2. *fine-tune* on the split's downstream ``train`` part with Table I's per-method
   settings (``train --init``; model selection on its ``val`` part);
3. *score* on the fixed test set (it depends on the seed only).

Each finished cell is one JSON under ``OUT/cells/``, written atomically, with the
wall-clock, CPU time and epochs of pretraining and fine-tuning. Both trainings keep
epoch checkpoints, so a killed cell goes on from its last finished epoch; a cell cut
short by Ctrl-C / SIGTERM is never recorded as finished. Torch is imported only
where a cell trains (the robot-side install plans and reports without it).
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, redirect_stderr
from pathlib import Path
from typing import Any

from tactedge._version import __version__
from tactedge.errors import ConfigError
from tactedge.experiment.plan import (
    GRID_PROFILES,
    PRETRAINERS,
    Cell,
    PretrainJob,
    encoder_digest,
    encoder_key,
    resolve,
)
from tactedge.machine import cpu_details, cpu_model
from tactedge.train.files import write_json
from tactedge.train.profiles import TABLE_I

__all__ = [
    "CELL_FORMAT",
    "cell_key",
    "cell_log",
    "finetune_checkpoint",
    "finished_cells",
    "freed_memory_of",
    "has_checkpoint",
    "last_line",
    "read_json",
    "run_cell",
]

CELL_FORMAT = "tactedge-table2-cell/1"


def _cell_path(out: Path, cell: Cell) -> Path:
    return out / "cells" / f"{cell.id}.json"


def _read_cell(path: Path) -> dict[str, Any] | None:
    try:
        rec: Any = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("format") != CELL_FORMAT:
        return None
    if (rec.get("finetune") or {}).get("stopped") == "interrupted":
        return None  # cut short by Ctrl-C / SIGTERM (older runs wrote such cells): rerun it
    return rec


def cell_key(rec: dict[str, Any]) -> tuple[str, str, int]:
    """``(method, setting, seed)`` of a cell record, as :class:`Cell` has them."""
    return rec["method"], rec["setting"], int(rec["seed"])


def _current_protocol(rec: dict[str, Any]) -> bool:
    """Was ``rec`` fine-tuned with its profile's fine-tuning protocol as it is now?

    A cell of an older protocol (the `cpu` profile's 25 epochs with patience 8, say) is
    not a finished cell of this one: it is rerun (its encoder comes from the cache, the
    key names the pretraining only) and left out of the tables until then."""
    grid = GRID_PROFILES.get(str(rec.get("profile")))
    recorded = (rec.get("finetune") or {}).get("profile")
    return grid is not None and recorded == grid.finetune.to_dict()



def finished_cells(out: Path, stale: list[dict[str, Any]] | None = None
                   ) -> list[dict[str, Any]]:
    """The records under ``out/cells/`` of the current fine-tuning protocol (unreadable or
    foreign files are ignored); records of an older protocol go to ``stale`` if given."""
    recs = []
    for p in sorted((Path(out) / "cells").glob("*.json")):
        rec = _read_cell(p)
        if rec is None:
            continue
        if _current_protocol(rec):
            recs.append(rec)
        elif stale is not None:
            stale.append(rec)
    return recs


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive advisory lock (released by the OS if the holder is killed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+b") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)



def has_checkpoint(cell: Cell) -> bool:
    """Whether a killed run left epoch checkpoints of this cell (its rerun goes on from them)."""
    if finetune_checkpoint(cell).exists():
        return True
    pending = cell.out / "encoders"
    return (cell.method != "none" and any(pending.glob("*.resume.pt"))
            and (pending / f"{encoder_digest(encoder_key(cell))}.resume.pt").exists())


def _pretrain(cell: Cell) -> dict[str, Any]:
    """The cell's encoder (from the cache or freshly pretrained) and what it cost."""
    if cell.method not in PRETRAINERS:
        raise ConfigError(f"pretraining method {cell.method!r} is not available")
    key = encoder_key(cell)
    digest = encoder_digest(key)
    enc_dir = cell.out / "encoders" / digest
    record = enc_dir / "pretrain-cost.json"
    resume = cell.out / "encoders" / f"{digest}.resume.pt"
    with _locked(cell.out / "encoders" / f"{digest}.lock"):
        cost = read_json(record)
        cached = cost is not None
        if cost is None:
            fn = resolve(PRETRAINERS[cell.method])
            job = PretrainJob(
                method=cell.method,
                data=cell.unlabelled if cell.setting == "unlabelled/100" and cell.unlabelled
                else cell.data,
                split=None if cell.setting == "unlabelled/100" else cell.split,
                seed=cell.seed, profile=cell.profile, device=cell.device,
                threads=cell.threads, out=enc_dir, progress=True, resume=resume,
            )
            t0, c0 = time.perf_counter(), time.process_time()
            info = fn(job) or {}
            enc = read_json(enc_dir / "config.json") or {}
            if (enc.get("metrics") or {}).get("stopped") == "interrupted":
                # Ctrl-C / SIGTERM cut pretraining short: not an encoder of this profile
                # (its epoch checkpoint stays, and the next run goes on from it)
                raise KeyboardInterrupt
            before = info.get("resumed") or {}  # what killed earlier attempts had spent
            cost = {"key": key, "digest": digest,
                    "seconds": time.perf_counter() - t0 + before.get("seconds", 0.0),
                    "cpu_seconds": time.process_time() - c0 + before.get("cpu_seconds", 0.0),
                    "fit_seconds": info.get("seconds"), "epochs": info.get("epochs"),
                    "final_loss": info.get("final_loss"), "samples": info.get("samples"),
                    "resumed": info.get("resumed"),
                    "freed_memory": freed_memory_of(enc.get("timing"))}
            write_json(record, cost)  # last: marks the encoder complete
    return {**cost, "dir": str(enc_dir), "cached": cached}


def freed_memory_of(*timings: Mapping[str, Any] | None) -> str:
    """Whether the processes of runs (their ``timing`` records) kept freed memory
    (:mod:`tactedge._heap`): ``"kept"``, ``"returned"``, or ``"kept and returned"`` for
    work that ran both ways (resumed across the change). Records from before the
    field are glibc's defaults: ``"returned"``. It changes CPU time, never results."""
    seen = []
    for timing in timings:
        timing = timing or {}
        segments = (timing.get("resumed") or {}).get("segments") or [timing]
        seen += [str(s.get("freed_memory") or "returned") for s in segments]
    return _merged_heap(*seen)


def _merged_heap(*summaries: str) -> str:
    """One summary of :func:`freed_memory_of`'s kind for several (a cell: its encoder's
    and its fine-tuning's)."""
    parts = {p for s in summaries for p in s.split(" and ")}
    return " and ".join(sorted(parts)) or "returned"


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        rec: Any = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def _finetune(cell: Cell, enc_dir: Path | None) -> dict[str, Any]:
    # torch: only a cell that trains needs the workstation's extra
    from tactedge.train.supervised import TrainRequest, train_supervised

    # Table I: a fine-tuned run takes its method's dropout and encoder lr from the ENC_DIR
    # (tactedge.train.finetune); the baseline gets the supervised row explicitly.
    model = {} if enc_dir is not None else {"dropout": TABLE_I["supervised"].dropout}
    req = TrainRequest(
        data=cell.data, out=cell.out / "runs" / cell.id,
        profile=GRID_PROFILES[cell.profile].finetune, split=cell.split, seed=cell.seed,
        device=cell.device, threads=cell.threads, model=model, force=True, progress=True,
        init=enc_dir, resume=finetune_checkpoint(cell),
    )
    return train_supervised(req)


def finetune_checkpoint(cell: Cell) -> Path:
    """The epoch checkpoint of a cell's fine-tuning (removed once the cell is written)."""
    return cell.out / "runs" / f"{cell.id}.resume.pt"


def cell_log(out: Path, cell: Cell) -> Path:
    """Where a cell's training progress goes (appended to by every attempt)."""
    return Path(out) / "logs" / f"{cell.id}.log"


def last_line(path: Path, tail: int = 4096) -> str:
    """The last non-empty line of a log ('' if there is none yet)."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - tail))
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return ""
    lines = [ln.strip() for ln in text.replace("\r", "\n").splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def run_cell(cell: Cell) -> dict[str, Any]:
    """Pretrain (or reuse), fine-tune and score one cell; write and return its record.
    Training progress goes to the cell's log (:func:`cell_log`), not the terminal."""
    import torch  # a cell trains: the workstation's extra, not needed to plan or report

    if cell.threads:
        torch.set_num_threads(cell.threads)
    log = cell_log(cell.out, cell)
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "a", buffering=1, encoding="utf-8") as fh, redirect_stderr(fh):
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        fh.write(f"{stamp} cell {cell.method} {cell.setting} seed {cell.seed} "
                 f"({cell.profile} profile)\n")
        if cell.method != "none":
            fh.write("pretraining (or its cached encoder)\n")
        pre = _pretrain(cell) if cell.method != "none" else None
        fh.write("fine-tuning\n")
        t1, c1 = time.perf_counter(), time.process_time()
        config = _finetune(cell, Path(pre["dir"]) if pre else None)
        before = config["timing"].get("resumed") or {}  # killed earlier attempts' share
        ft_seconds = time.perf_counter() - t1 + before.get("seconds", 0.0)
        ft_cpu = time.process_time() - c1 + before.get("cpu_seconds", 0.0)
        if config["metrics"]["stopped"] == "interrupted":
            fh.write("interrupted: not a finished cell\n")
            raise KeyboardInterrupt  # a cut-short fine-tuning is not a finished cell
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} done: test accuracy "
                 f"{config['metrics']['test_accuracy']:.4f}, "
                 f"{time.perf_counter() - t0:.0f} s\n")
    m, sizes = config["metrics"], config["split"]["sizes"]
    pre_seconds = float(pre["seconds"]) if pre else 0.0
    record = {
        "format": CELL_FORMAT,
        "method": cell.method, "setting": cell.setting, "seed": cell.seed,
        "profile": cell.profile,
        "test_accuracy": m["test_accuracy"], "val_accuracy": m["val_accuracy"],
        "sizes": {"pretrain": pre.get("samples") if pre else 0,
                  "train": sizes["train"], "val": sizes["val"], "test": sizes["test"]},
        "pretrain": pre,
        "finetune": {"epochs_run": m["epochs_run"], "best_epoch": m["best_epoch"],
                     "stopped": m["stopped"], "seconds": ft_seconds, "cpu_seconds": ft_cpu,
                     "resumed": config["timing"].get("resumed"),
                     "dropout": config["model"]["dropout"],
                     "encoder_lr_scale": (config.get("init") or {}).get("encoder_lr_scale", 1.0),
                     "profile": config["profile"]},
        # pretraining counts fully even when the encoder came from the cache
        "total_seconds": pre_seconds + ft_seconds,
        "wall_seconds": time.perf_counter() - t0,
        "device": config["timing"]["device"], "precision": config["timing"]["precision"],
        "threads": config["timing"]["threads"], "cpu_model": cpu_model(), "cpu": cpu_details(),
        "freed_memory": _merged_heap(freed_memory_of(config["timing"]),
                                     *([pre.get("freed_memory") or "returned"] if pre else [])),
        "code_version": __version__,
        "data": {"path": str(cell.data), "sha256": cell.data_sha256},
        "unlabelled": ({"path": str(cell.unlabelled), "sha256": cell.unlabelled_sha256}
                       if cell.unlabelled else None),
    }
    write_json(_cell_path(cell.out, cell), record)
    return record


