"""The study's Table II as a resumable grid: methods × settings × seeds.

One **cell** is ``(method, setting, seed)``:

1. *pretrain* (``method != "none"``): an encoder checkpoint from the cell's
   pretraining data — the unlabelled corpus (setting ``unlabelled/100``) or the
   ``pretrain`` part of the split (``50/50``, ``80/20``, ``95/5``). Encoders are
   cached under ``OUT/encoders/<key>/`` by a content key (method, the data
   file's SHA-256, the split and its pretraining indices, seed, pretraining
   profile, code version): cells whose pretraining data are identical share one;
2. *fine-tune* on the split's downstream ``train`` part with Table I's
   per-method settings (:data:`tactedge.train.profiles.TABLE_I`, applied by
   ``train --init``; model selection on its ``val`` part); setting
   ``unlabelled/100`` fine-tunes on the full labelled training set;
3. *score* on the fixed test set (it depends on the seed only, so every setting
   and method of one seed is scored on the same samples).

Each finished cell is one JSON under ``OUT/cells/``, written atomically, with
the wall-clock, CPU time and epochs of pretraining and fine-tuning. A rerun
skips finished cells (of the current fine-tuning protocol: one recorded under an
older one is fine-tuned again from its cached encoder); a killed run loses at most
the cells in progress. Cells
run in parallel over ``jobs`` processes (torch threads per job = cores / jobs);
CUDA is used where present (``device="auto"``). Each cell writes its training
progress, one line per epoch, to ``OUT/logs/<cell>.log``; a grid says when each
cell starts and finishes and, every ``status_seconds`` while cells run, the last
line of each running cell's log (a cell of the ``cpu`` profile takes most of an hour).

Pretraining methods plug in through :data:`PRETRAINERS` (``"module:function"``
strings, imported when used): a function taking a :class:`PretrainJob` and
writing an encoder checkpoint directory.
"""

from __future__ import annotations

import fcntl
import hashlib
import importlib
import json
import os
import re
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager, redirect_stderr
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from tactedge import table2
from tactedge.errors import ConfigError, DatasetError, GeometryMismatchError
from tactedge.machine import cpu_details, cpu_model, describe_cpu
from tactedge.train.files import write_json
from tactedge.train.profiles import TABLE_I, Profile, get_profile

__all__ = [
    "CELL_FORMAT",
    "GRID_PROFILES",
    "PRETRAINERS",
    "Cell",
    "GridProfile",
    "GridRequest",
    "PretrainJob",
    "available_methods",
    "finetune_checkpoint",
    "has_checkpoint",
    "plan_cells",
    "report",
    "run_cell",
    "run_grid",
]

CELL_FORMAT = "tactedge-table2-cell/1"
GRID_FORMAT = "tactedge-table2-grid/1"
# Run order of the settings: the goals are about 95/5 and 80/20, and they fine-tune fastest.
SETTING_ORDER = ("95/5", "80/20", "50/50", "unlabelled/100")


# method -> "module:function" taking a PretrainJob; imported only when used.
PRETRAINERS: dict[str, str] = {m: "tactedge.train.pretrain:run_job" for m in ("jepa", "mae", "ae")}


@dataclass(frozen=True)
class GridProfile:
    """How long one cell trains: the fine-tuning profile and the pretraining profile's name."""

    name: str
    finetune: Profile
    pretrain: str  # the pretraining profile handed to the method


GRID_PROFILES: dict[str, GridProfile] = {
    # CI: 2 epochs of fine-tuning and of pretraining on whatever (tiny) data is given.
    "smoke": GridProfile("smoke", get_profile("smoke").with_(epochs=2), "smoke"),
    # This machine: the supervised `cpu` recipe (warm-up + cosine) for 50 epochs without
    # patience, the best validation epoch kept. The first grid used it as is (25 epochs,
    # patience 8): patience stopped cells on 36- and 108-window validation sets (noise),
    # and every JEPA 80/20 cell still had its best epoch at the last one (docs/training.md).
    "cpu": GridProfile("cpu", get_profile("cpu").with_(epochs=50, patience=None), "cpu"),
    # The study unchanged: 150 pretraining epochs, 400 fine-tuning epochs (Table I).
    "paper": GridProfile("paper", get_profile("paper"), "paper"),
}


@dataclass(frozen=True)
class PretrainJob:
    """What a pretraining method gets: pretrain on ``data`` (all of it if ``split`` is
    None, else the ``pretrain`` part of ``split`` drawn with ``seed``) into ``out``."""

    method: str
    data: Path
    split: str | None
    seed: int
    profile: str
    device: str
    threads: int | None
    out: Path
    progress: bool = False  # epoch lines on stderr (the grid points stderr at the cell's log)
    resume: Path | None = None  # an epoch checkpoint to keep (and go on from, if it exists)


@dataclass(frozen=True)
class GridRequest:
    data: Path
    out: Path
    profile: str = "cpu"
    seeds: int = 3
    unlabelled: Path | None = None
    jobs: int = 1
    device: str = "auto"
    threads: int | None = None  # per job; default cores // jobs
    methods: tuple[str, ...] = table2.METHODS
    settings: tuple[str, ...] = table2.SETTINGS
    progress: Callable[[str], None] | None = None
    status_seconds: float = 600.0  # how often to report the cells in progress


@dataclass(frozen=True)
class Cell:
    method: str
    setting: str
    seed: int
    # filled in by the planner for the worker
    data: Path = field(default=Path())
    data_sha256: str = ""
    unlabelled: Path | None = None
    unlabelled_sha256: str = ""
    profile: str = "cpu"
    device: str = "auto"
    threads: int | None = None
    out: Path = field(default=Path())

    @property
    def id(self) -> str:
        slug = re.sub(r"[^0-9a-z]+", "-", self.setting.lower()).strip("-")
        return f"{self.method}__{slug}__s{self.seed}"

    @property
    def split(self) -> str:
        """The labelled split fine-tuning draws (``full`` for the unlabelled corpus)."""
        return "full" if self.setting == "unlabelled/100" else self.setting


def available_methods() -> list[str]:
    """``none`` plus every method whose pretraining function imports."""
    out = ["none"]
    for m, target in PRETRAINERS.items():
        try:
            _resolve(target)
        except (ImportError, AttributeError):
            continue
        out.append(m)
    return out


def _resolve(target: str) -> Callable[[PretrainJob], Any]:
    module, _, name = target.partition(":")
    fn: Callable[[PretrainJob], Any] = getattr(importlib.import_module(module), name)
    return fn


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _check_data(req: GridRequest) -> None:
    from tactedge.data import load_dataset

    ds = load_dataset(req.data)
    if len(ds.class_names) < 2:
        raise DatasetError(f"{req.data}: the grid needs a labelled dataset (>= 2 classes)")
    if req.unlabelled is not None:
        un = load_dataset(req.unlabelled)
        g, h = ds.geometry, un.geometry
        if (g.rows, g.cols) != (h.rows, h.cols) or ds.length != un.length:
            raise GeometryMismatchError(
                f"the unlabelled corpus is {h.rows}×{h.cols} taxels × {un.length} steps, "
                f"the labelled data {g.rows}×{g.cols} × {ds.length}"
            )


def plan_cells(req: GridRequest) -> list[Cell]:
    """Every cell of the grid, in run order: setting (95/5 and 80/20 first: the goals are
    about them and they fine-tune fastest), then seed, then method — so a grid stopped
    early has whole seeds of the first settings rather than one seed of everything."""
    if req.profile not in GRID_PROFILES:
        raise ConfigError(f"unknown profile {req.profile!r}; choose one of {sorted(GRID_PROFILES)}")
    if req.seeds < 1 or req.jobs < 1:
        raise ConfigError(f"need seeds >= 1 and jobs >= 1, got {req.seeds}, {req.jobs}")
    bad = [m for m in req.methods if m not in table2.METHODS]
    bad += [s for s in req.settings if s not in table2.SETTINGS]
    if bad:
        raise ConfigError(f"unknown methods/settings {bad}; methods {list(table2.METHODS)}, "
                          f"settings {list(table2.SETTINGS)}")
    cells = []
    for s in SETTING_ORDER:
        if s not in req.settings:
            continue
        for seed in range(req.seeds):
            for m in table2.METHODS:
                if m not in req.methods:
                    continue
                if m != "none" and s == "unlabelled/100" and req.unlabelled is None:
                    continue  # no corpus to pretrain on; the baseline needs none
                cells.append(Cell(m, s, seed))
    return cells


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


def _cell_key(rec: dict[str, Any]) -> tuple[str, str, int]:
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


def encoder_key(cell: Cell) -> dict[str, Any]:
    """What the encoder of ``cell`` depends on; its SHA-256 names the cache entry."""
    from tactedge import __version__
    from tactedge.data import load_dataset
    from tactedge.data.prepare import supervised_labels
    from tactedge.data.splits import make_splits

    if cell.setting == "unlabelled/100":
        return {"method": cell.method, "data_sha256": cell.unlabelled_sha256, "part": "all",
                "seed": cell.seed, "profile": cell.profile, "code_version": __version__}
    ds = load_dataset(cell.data)
    labels, _ = supervised_labels(ds)
    splits = make_splits(labels, cell.split, cell.seed, n_classes=len(ds.class_names))
    idx = hashlib.sha256(splits.pretrain.tobytes()).hexdigest()
    return {"method": cell.method, "data_sha256": cell.data_sha256, "part": "pretrain",
            "split": cell.split, "pretrain_indices_sha256": idx, "seed": cell.seed,
            "profile": cell.profile, "code_version": __version__}


def _digest(key: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


def has_checkpoint(cell: Cell) -> bool:
    """Whether a killed run left epoch checkpoints of this cell (its rerun goes on from them)."""
    if finetune_checkpoint(cell).exists():
        return True
    pending = cell.out / "encoders"
    return (cell.method != "none" and any(pending.glob("*.resume.pt"))
            and (pending / f"{_digest(encoder_key(cell))}.resume.pt").exists())


def _pretrain(cell: Cell) -> dict[str, Any]:
    """The cell's encoder (from the cache or freshly pretrained) and what it cost."""
    if cell.method not in PRETRAINERS:
        raise ConfigError(f"pretraining method {cell.method!r} is not available")
    key = encoder_key(cell)
    digest = _digest(key)
    enc_dir = cell.out / "encoders" / digest
    record = enc_dir / "pretrain-cost.json"
    resume = cell.out / "encoders" / f"{digest}.resume.pt"
    with _locked(cell.out / "encoders" / f"{digest}.lock"):
        cost = _read_json(record)
        cached = cost is not None
        if cost is None:
            fn = _resolve(PRETRAINERS[cell.method])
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
            enc = _read_json(enc_dir / "config.json") or {}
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


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        rec: Any = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def _finetune(cell: Cell, enc_dir: Path | None) -> dict[str, Any]:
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
    import torch

    from tactedge import __version__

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


def _worker_init() -> None:
    # a child of a spawned pool inherits nothing; keep BLAS from oversubscribing the cores
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _grid_manifest(req: GridRequest, data_sha: str, un_sha: str) -> dict[str, Any]:
    return {"format": GRID_FORMAT, "profile": req.profile, "data_sha256": data_sha,
            "unlabelled_sha256": un_sha or None}


def _claim_out(req: GridRequest, manifest: dict[str, Any]) -> None:
    """Refuse to mix cells of another profile or other data into one OUT directory."""
    path = req.out / "grid.json"
    old = _read_json(path)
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
    _check_data(req)
    available = set(available_methods())
    missing = sorted({c.method for c in plan} - available)
    data_sha = _sha256(req.data)
    un_sha = _sha256(req.unlabelled) if req.unlabelled else ""
    _claim_out(replace(req, out=out), _grid_manifest(req, data_sha, un_sha))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    threads = req.threads or max(1, (cores or 1) // req.jobs)
    stale: list[dict[str, Any]] = []
    done = {_cell_key(r) for r in finished_cells(out, stale)}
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
    redo = [r for r in stale if _cell_key(r) in planned]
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
    if req.jobs == 1:
        for c in todo:
            say(f"running {c.method} {c.setting} seed {c.seed}")
            finished(run_cell(c))
    else:
        import multiprocessing as mp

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
                    _say_running(say, out, [cells[f] for f in pending if f.running()],
                                 time.perf_counter() - t0)
    rep = report(out, req, plan, missing, plots=True)
    rep["grid_seconds"] = time.perf_counter() - t0
    return rep


def _say_running(say: Callable[[str], None], out: Path, running: Sequence[Cell],
                 elapsed: float) -> None:
    for c in running:
        say(f"  [{elapsed / 60:.0f} min] running {c.method} {c.setting} seed {c.seed}: "
            f"{last_line(cell_log(out, c)) or 'starting'}")


def report(out: Path, req: GridRequest | None, plan: Sequence[Cell] | None = None,
           missing: Sequence[str] = (), plots: bool = True) -> dict[str, Any]:
    """Table II (Markdown + JSON, and PNGs with ``plots``) from the cells under ``out``."""
    out = Path(out)
    stale: list[dict[str, Any]] = []
    cells = finished_cells(out, stale)
    manifest = _read_json(out / "grid.json") or {}
    profile = manifest.get("profile") or (req.profile if req else "?")
    if plan is not None:
        keys = {(c.method, c.setting, c.seed) for c in plan}
        cells = [r for r in cells if _cell_key(r) in keys]
        stale = [r for r in stale if _cell_key(r) in keys]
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
    from tactedge._atomic import atomic_write_text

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
