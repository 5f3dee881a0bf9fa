"""Recalibration on days the model never saw: ``python -m tactedge.bench.recalibration_days``.

The protocol of issue 26's goals, on the synthetic skin and the shipped model, in one run:

* ``other-day``: the 36 known materials, 5 shots each recorded on other days
  (``synthesize(per_class=5, seed=11)``), scored on a third recording (seed 12, 10
  each) in every mode — fresh, ``--replace``, ``--drift auto``, ``--drift auto
  --drift-only`` — against the parent on the same windows;
* ``same-day``: the shots recorded on the day of use (seed 12, or ``--day-of-use
  SEED``: 5 shots of each material, the other 5 scored), the same modes (the drift
  refits ``--drift-today``);
* ``add``: 5 materials the parent never saw (``material-37..41``), 5 shots each
  from a recording of other days than the parent's training (seed 21); the new ones
  scored on yet another recording (seed 22, 10 each), the known 36 on seed 12; repeated
  on ``--add-pairs`` pairs of recordings (21/22, 23/24, ...: one pair's 50 windows
  swing the new classes' figure by 20 pp) and summed up over them;
  the report's own estimate of the known classes' loss beside what was measured;
* ``timing``: 36 × 5 through the CLI in a fresh interpreter (robot-side install:
  torch and onnx are reported if imported), without and with class memory (the
  memory read back from the cache ``--memory-from`` keeps).

The class memory is that of the parent's training corpus (``synthesize(per_class=200,
seed=0)``, the shipped model's; ``--train-per-class``), computed once with
:func:`tactedge.recalibrate.memory_from_dataset` and kept in ``--work``. Prints one JSON
document (``--json``) or tables.

A parent that tracks its baseline is scored and recalibrated on what its runtime hands
it (``--tracked auto``, the default): every recording with the day's no-contact level
moved to the bundle's reference, as ``tactedge record --touches`` cuts such a bundle's
shots, the parent's training corpus too (its class memory and exemplars are of the windows
the runtime hands the model); ``--tracked no`` scores raw windows. ``--train-days`` and
``--train-day-changes`` say how the parent's corpus was drawn (``data synth --days``,
``--day-changes``), for its class memory and exemplars.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.data import load_dataset, save_dataset
from tactedge.data.synth import DAY_CHANGES, N_DAYS, at_reference, synthesize
from tactedge.errors import RecalibrationError, ShotError
from tactedge.machine import cpu_label
from tactedge.recalibrate import Options, Shots, memory_from_dataset, recalibrate
from tactedge.runtime.bundle import Bundle, default_model_path
from tactedge.runtime.classifier import Classifier
from tactedge.runtime.head import ClassMemory

MODES: dict[str, dict[str, Any]] = {
    "fresh": {},
    "--replace": {"mode": "replace"},
    "--drift auto": {"mode": "replace", "drift": "auto"},
    "--drift auto --drift-only": {"mode": "replace", "drift": "auto", "fit_head": False},
}
NEW = tuple(range(36, 41))  # material-37..41: no shipped model knows them


@dataclass(frozen=True)
class Setup:
    """What every recording of the run shares: the tracker's reference when the windows
    are scored as a tracking bundle's runtime hands them (None: raw), and how the
    parent's training corpus was drawn (``synthesize`` keywords)."""

    reference: npt.NDArray[np.float64] | None = None
    train: dict[str, Any] = field(default_factory=lambda: {"per_class": 200, "seed": 0})
    day_of_use: int = 12  # the same-day protocol's recording (its seed)
    add_pairs: int = 5  # --add: recordings of shots and of new windows (seeds 21/22, 23/24, ..)
    shot_copies: int = Options.shot_copies  # --add: recalibrate --shot-copies
    shot_jitter: float = Options.shot_jitter  # ... and their spread
    add_first: int = 21  # --add: the first pair's shot seed (another range: a selection set)


def _path(work: Path, setup: Setup, name: str) -> Path:
    tracked = setup.reference is not None
    return work / f"{name}{'-tracked' if tracked else ''}.tds"


def _dataset(work: Path, setup: Setup, name: str, **kw: Any) -> Any:
    """A synthetic recording, kept in ``work``. With a reference, each window is what a
    converged tracker hands the model: the day's no-contact level moved to the
    reference, rounded to the digit (as ``record --touches`` cuts a tracked bundle's
    shots; the runtime's tracker leaves 0.15 digits at the median,
    ``bench/baseline_newday.py``)."""
    if name == "train":
        kw = {**kw, **setup.train}
    path = _path(work, setup, name)
    if not path.exists():
        ds = synthesize(**kw)
        if setup.reference is not None:
            ds = at_reference(ds, setup.reference)
        save_dataset(ds, path)
    return load_dataset(path)


def _shots(ds: Any, idx: npt.NDArray[np.int64] | None = None, source: str = "") -> Any:
    idx = np.arange(len(ds.labels)) if idx is None else idx
    raw = np.asarray(ds.samples[idx])
    return Shots(raw.reshape(len(idx), raw.shape[1], -1),
                 tuple(ds.class_names[int(k)] for k in ds.labels[idx]), source)


def _accuracy(data: bytes, shots: Any) -> float:
    clf = Classifier(Bundle.from_bytes(data))
    logits, _ = clf.predict(shots.raw)
    return float((np.array(clf.class_names)[logits.argmax(1)] == np.array(shots.labels)).mean())


def _memory(work: Path, setup: Setup, parent: bytes) -> Any:
    path = work / "memory.json"
    if path.exists():
        return ClassMemory.from_dict(json.loads(path.read_text()))
    memory = memory_from_dataset(parent, _dataset(work, setup, "train"))
    path.write_text(json.dumps(memory.to_dict()))
    return memory


def _run_modes(parent: bytes, shots: Any, test: Any, memory: Any, today: bool
               ) -> list[dict[str, Any]]:
    base = _accuracy(parent, test)
    rows = []
    for name, opts in MODES.items():
        o = Options(**opts, drift_today=today and "drift" in opts)
        t0 = time.perf_counter()
        row: dict[str, Any] = {"mode": name + (" --drift-today" if o.drift_today else ""),
                               "parent": round(base, 4)}
        try:
            r = recalibrate(parent, shots, o, memory=memory)
        except (RecalibrationError, ShotError) as exc:
            # Refused: the hand keeps the parent. What the refused bundle would have scored:
            forced = recalibrate(parent, shots, replace(o, accept_worse=True), memory=memory) \
                if isinstance(exc, RecalibrationError) else None
            row.update({"refused": str(exc), "accuracy": round(base, 4), "vs_parent": 0.0,
                        "forced_accuracy": None if forced is None
                        else round(_accuracy(forced.data, test), 4)})
        else:
            acc = _accuracy(r.data, test)
            rep = r.report
            row.update({"accuracy": round(acc, 4), "vs_parent": round(acc - base, 4),
                        "parent_kept": (rep.get("regularisation") or {}).get("parent_kept"),
                        "against_parent": rep.get("against_parent"),
                        "shots_before_after": [rep.get("shots_accuracy_before"),
                                               rep.get("shots_accuracy_after")],
                        "offset_kept_share": (rep.get("drift") or {}).get("offset_kept_share")})
        row["seconds"] = round(time.perf_counter() - t0, 2)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def other_day(work: Path, setup: Setup, parent: bytes, memory: Any) -> list[dict[str, Any]]:
    shots = _shots(_dataset(work, setup, "s11", per_class=5, seed=11), source="seed 11")
    test = _shots(_dataset(work, setup, "s12", per_class=10, seed=12), source="seed 12")
    return _run_modes(parent, shots, test, memory, today=False)


def same_day(work: Path, setup: Setup, parent: bytes, memory: Any) -> list[dict[str, Any]]:
    seed = setup.day_of_use
    ds = _dataset(work, setup, f"s{seed}", per_class=10, seed=seed)
    first = np.concatenate([np.flatnonzero(ds.labels == c)[:5] for c in range(36)])
    rest = np.setdiff1d(np.arange(len(ds.labels)), first)
    return _run_modes(parent, _shots(ds, first, f"seed {seed}, day of use"), _shots(ds, rest),
                      memory, today=True)


def add(work: Path, setup: Setup, parent: bytes, memory: Any) -> list[dict[str, Any]]:
    """--add of the 5 new materials; beside the memory's diagonal Gaussians (what the
    bundle carries), stored exemplars: 5 real training windows of each known class (their
    features are what a bundle would store), given as that class's shots."""

    known_test = _shots(_dataset(work, setup, "s12", per_class=10, seed=12))
    train = _dataset(work, setup, "train")
    ex_idx = np.concatenate([np.flatnonzero(train.labels == c)[::20] for c in range(36)])
    ex = _shots(train, ex_idx, "exemplars")
    before = _accuracy(parent, known_test)
    rows = []
    for a in range(setup.add_first, setup.add_first + 2 * setup.add_pairs, 2):
        rec = _dataset(work, setup, f"new{a}", materials=41, per_class=5, seed=a)
        later = _dataset(work, setup, f"new{a + 1}", materials=41, per_class=10, seed=a + 1)
        shots = _shots(rec, np.flatnonzero(np.isin(rec.labels, NEW)), f"seed {a}")
        new_test = _shots(later, np.flatnonzero(np.isin(later.labels, NEW)))
        with_ex = Shots(np.concatenate([shots.raw, ex.raw]), shots.labels + ex.labels, "+ex")
        rows += _add_pair(parent, memory, (shots, with_ex), new_test, known_test, before,
                          (a, a + 1), (setup.shot_copies, setup.shot_jitter))
    return rows


def _add_pair(parent: bytes, memory: Any, given: tuple[Any, Any], new_test: Any,
              known_test: Any, before: float, seeds: tuple[int, int],
              copies: tuple[int, float]) -> list[dict[str, Any]]:
    rows = []
    for memory_kind, s in zip(("diagonal Gaussians (bundle memory)",
                               "+ 5 stored exemplars per known class"), given, strict=True):
        t0 = time.perf_counter()
        refused = None
        try:
            r = recalibrate(parent, s, Options(mode="add", shot_copies=copies[0],
                                               shot_jitter=copies[1]), memory=memory)
        except RecalibrationError as exc:  # what it would have been, --force
            refused = str(exc)
            r = recalibrate(parent, s, Options(mode="add", accept_worse=True,
                                               shot_copies=copies[0], shot_jitter=copies[1]),
                            memory=memory)
        dt = time.perf_counter() - t0
        after = _accuracy(r.data, known_test)
        out = {"memory": memory_kind, "seeds": list(seeds), "refused": refused,
               "new_materials": list(given[0].counts()),
               "shots_per_material": 5, "shot_copies": copies[0], "shot_jitter": copies[1],
               "new_accuracy": round(_accuracy(r.data, new_test), 4),
               "known_parent": round(before, 4), "known_after": round(after, 4),
               "known_lost_pp": round(100 * (before - after), 2),
               "report_known_estimate": r.report["against_parent"].get("known_classes"),
               "report_against_parent": {k: v for k, v in r.report["against_parent"].items()
                                         if k != "known_classes"},
               "report_held_out": r.report["held_out_accuracy"],
               "method": r.report["method"], "seconds": round(dt, 2)}
        rows.append(out)
        print(json.dumps(out), file=sys.stderr, flush=True)
    return rows


def timing(work: Path, setup: Setup, parent_path: Path) -> list[dict[str, Any]]:
    """36 × 5 through the CLI in a fresh interpreter, without and with class memory."""
    _dataset(work, setup, "s11", per_class=5, seed=11)
    _dataset(work, setup, "train")
    env = {**os.environ, "TACTEDGE_CACHE": str(work / "cache")}
    rows = []
    for label, extra in (("no memory", []),
                         ("memory, first (computed)", ["--replace", "--memory-from",
                                                       str(_path(work, setup, "train"))]),
                         ("memory, kept", ["--replace", "--memory-from",
                                           str(_path(work, setup, "train"))])):
        code = (
            "import sys, time, json, os, resource\n"
            "t0 = time.perf_counter()\n"
            "from tactedge.cli import main\n"
            f"rc = main(['recalibrate', '--model', {str(parent_path)!r}, '--out', "
            f"{str(work / 'timing.onnx')!r}, '--data', {str(_path(work, setup, 's11'))!r}, "
            f"'--force', '--json', *{extra!r}])\n"
            "print(json.dumps({'rc': rc, 'wall_s': time.perf_counter() - t0,"
            " 'cpu_s': sum(resource.getrusage(resource.RUSAGE_SELF)[:2]),"
            " 'load_1min': os.getloadavg()[0], 'torch': 'torch' in sys.modules,"
            " 'onnx': 'onnx' in sys.modules}), file=sys.stderr)\n")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              env=env, check=False)
        row = {"run": label, **json.loads(proc.stderr.strip().splitlines()[-1])}
        row["wall_s"], row["cpu_s"] = round(row["wall_s"], 2), round(row["cpu_s"], 2)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def tables(result: dict[str, Any]) -> str:
    lines = [f"CPU: {result['cpu']}"]
    for key, title in (("other_day", "36 known, 5 shots of other days, scored on seed 12"),
                       ("same_day", f"36 known, 5 shots of the day of use (seed "
                                    f"{result.get('day_of_use', 12)}), scored that day")):
        if key not in result:
            continue
        lines += ["", title, "| mode | accuracy | parent | vs parent | s |",
                  "|---|---|---|---|---|"]
        for r in result[key]:
            note = (f" (refused; forced: {r['forced_accuracy']:.1%})"
                    if r.get("forced_accuracy") is not None else " (refused)"
                    if "refused" in r else " (parent's head kept)" if r.get("parent_kept")
                    else "")
            lines.append(f"| {r['mode']}{note} | {r['accuracy']:.1%} | {r['parent']:.1%} | "
                         f"{100 * r['vs_parent']:+.1f} pp | {r['seconds']} |")
    lines += _add_summary(result.get("add", []))
    for a in result.get("add", []):
        est = a["report_known_estimate"] or {}
        lines += ["", f"--add of {len(a['new_materials'])} materials x 5 shots, {a['memory']}, "
                  f"seeds {a['seeds']}" + (" (refused; as forced)" if a.get("refused") else "")
                  + ": "
                  f"new {a['new_accuracy']:.1%}, known {a['known_after']:.1%} (parent "
                  f"{a['known_parent']:.1%}, {a['known_lost_pp']:+.1f} pp lost); the report's "
                  f"estimate for known classes without shots: {est.get('candidate')} "
                  f"(parent {est.get('parent')})"]
    for r in result.get("timing", []):
        lines.append(f"timing {r['run']}: {r['wall_s']} s wall, {r['cpu_s']} s CPU "
                     f"(load {r['load_1min']:.1f}; "
                     f"torch {r['torch']}, onnx {r['onnx']})")
    return "\n".join(lines)


def _add_summary(rows: list[dict[str, Any]]) -> list[str]:
    """Per known classes' stand-in: the mean and range over the pairs of recordings."""
    lines = []
    for kind in dict.fromkeys(r["memory"] for r in rows):
        mine = [r for r in rows if r["memory"] == kind]
        new = [100 * r["new_accuracy"] for r in mine]
        lost = [r["known_lost_pp"] for r in mine]
        lines.append(f"--add, {kind}, {len(mine)} pairs: new {np.mean(new):.1f} % "
                     f"({min(new):.0f}-{max(new):.0f}), known lost {np.mean(lost):.2f} pp "
                     f"({min(lost):.2f}-{max(lost):.2f}); refused in "
                     f"{sum(bool(r['refused']) for r in mine)}")
    return ["", *lines] if lines else []


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="recal-days-work", help="datasets and memory kept here")
    ap.add_argument("--model", default=None, help="parent bundle (default: the shipped one)")
    ap.add_argument("--only", nargs="+", choices=("other-day", "same-day", "add", "timing"),
                    default=["other-day", "same-day", "add", "timing"])
    ap.add_argument("--tracked", choices=("auto", "yes", "no"), default="auto",
                    help="score and recalibrate on windows as the parent's baseline tracker "
                         "hands them (auto: when the parent tracks)")
    ap.add_argument("--train-per-class", type=int, default=200,
                    help="the parent's corpus: data synth --per-class (default 200, the "
                         "shipped model's)")
    ap.add_argument("--train-days", type=int, default=N_DAYS,
                    help="the parent's corpus: synthesize(days=...) (data synth --days)")
    ap.add_argument("--train-day-changes", default=",".join(DAY_CHANGES),
                    help="the parent's corpus: data synth --day-changes")
    ap.add_argument("--day-of-use", type=int, default=12, metavar="SEED",
                    help="the same-day protocol's recording (data synth --seed; 13 is a "
                         "harder day for the shipped model than 12)")
    ap.add_argument("--add-pairs", type=int, default=5, metavar="N",
                    help="--add on N pairs of recordings (shots, new windows)")
    ap.add_argument("--shot-copies", type=int, default=Options.shot_copies, metavar="N",
                    help="--add: jittered copies of each new shot (recalibrate --shot-copies)")
    ap.add_argument("--add-first", type=int, default=21, metavar="SEED",
                    help="--add: the first pair's shot recording (pairs SEED/SEED+1, ...)")
    ap.add_argument("--shot-jitter", type=float, default=Options.shot_jitter, metavar="SIGMA",
                    help="--add: the copies' gain and force spread (log scale)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    work = Path(args.work)
    parent_path = Path(args.model) if args.model else default_model_path()
    parent = parent_path.read_bytes()
    tracking = Bundle.from_bytes(parent).metadata.baseline_tracking
    if args.tracked == "yes" and tracking is None:
        raise SystemExit(f"--tracked yes: {parent_path} does not track its baseline")
    tracked = tracking is not None and args.tracked != "no"
    changes = tuple(c for c in args.train_day_changes.split(",") if c and c != "none")
    setup = Setup(np.asarray(tracking.reference, np.float64) if tracked and tracking else None,
                  {"per_class": args.train_per_class, "seed": 0, "days": args.train_days,
                   "day_changes": changes}, args.day_of_use, args.add_pairs, args.shot_copies,
                  args.shot_jitter, args.add_first)
    # one folder per corpus and scoring road: their recordings and memories differ
    work = work / (f"train-pc{args.train_per_class}-d{args.train_days}-"
                   f"{'-'.join(changes) or 'none'}"
                   + ("-tracked" if tracked else ""))
    work.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"cpu": cpu_label(), "parent": str(parent_path),
                              "tracked": tracked, "train": setup.train,
                              "day_of_use": args.day_of_use}
    if {"other-day", "same-day", "add"} & set(args.only):
        memory = _memory(work, setup, parent)
    if "other-day" in args.only:
        result["other_day"] = other_day(work, setup, parent, memory)
    if "same-day" in args.only:
        result["same_day"] = same_day(work, setup, parent, memory)
    if "add" in args.only:
        result["add"] = add(work, setup, parent, memory)
    if "timing" in args.only:
        result["timing"] = timing(work, setup, parent_path)
    print(json.dumps(result, indent=2) if args.json else tables(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
