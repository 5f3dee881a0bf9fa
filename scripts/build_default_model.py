#!/usr/bin/env python3
"""Rebuild the shipped default model, tactedge/models/default.onnx, from scratch.

    python scripts/build_default_model.py                 # cpu profile (about 45 min of
                                                          # training on 2 cores:
                                                          # docs/results/default-model.md)
    python scripts/build_default_model.py --profile smoke # minutes; accuracy means nothing

Only the project's own commands are used, in order:

1. ``tactedge data synth``  — the labelled synthetic-skin corpus (36 materials);
2. ``tactedge train``       — supervised TacNet-II on the study's fixed test split (with
   ``--augment``, every batch through a random sensor day: ``tactedge/train/augment.py``);
3. ``tactedge export``      — fp32 → calibrated static int8, parity-verified, with the
   runtime's baseline tracking (``--baseline track``) and the class memory stored
   compactly (``--memory-encoding compact``: the exact one passes the 2 MB cap);
4. verification             — the runtime loads it, it is int8 and <= 2 MB, and
   ``tactedge demo`` on the simulated skin classifies clearly above chance;
5. the bundle's provenance is completed (profile, corpus, commands) and the file
   replaces ``tactedge/models/default.onnx`` atomically (temp file, fsync, rename).

Any failing step stops the build and leaves the shipped model untouched.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
TARGET = ROOT / "tactedge" / "models" / "default.onnx"
MAX_BYTES = 2_000_000  # "<= 2 MB", decimal
# The shipped model must meet the project's int8 goal, not only the export's default floor.
MIN_AGREEMENT = 0.99
# The demo's check: the int8 model on the live simulated skin must beat chance by this factor.
MIN_SIM_ACCURACY_VS_CHANCE = 4.0
# Tried in order until the export's int8-vs-fp32 verification passes (it refuses, never ships
# a worse int8 model); minmax first, the export's measured default.
CALIBRATIONS = ("minmax", "entropy", "percentile")
# The sensor augmentation a rebuild trains with: none, the shipped model's recipe. One day's
# strengths (offset=3,gain=0.04,force=0.05,speed=0.03,dropout=0.01) narrowed the same-day /
# new-day gap but scored lower on every kind of day in the cpu profile's 25-35 epochs
# (docs/results/default-model.md); --augment passes others.
AUGMENT = "none"


def _tactedge(*args: str, may_fail: bool = False) -> dict[str, Any] | None:
    cmd = [sys.executable, "-m", "tactedge", *args]
    print("+ tactedge " + shlex.join(args), file=sys.stderr, flush=True)
    t0 = time.monotonic()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    if proc.returncode != 0 and may_fail:
        return None
    if proc.returncode != 0:
        sys.exit(f"build_default_model: step failed ({proc.returncode}): "
                 f"tactedge {shlex.join(args)}")
    print(f"  done in {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    out: dict[str, Any] = json.loads(proc.stdout) if proc.stdout.strip() else {}
    return out


def _export(export_args: list[str], only: str | None) -> dict[str, Any]:
    """``tactedge export`` with the first calibration whose int8 verification passes."""
    for method in (only,) if only else CALIBRATIONS:
        exported = _tactedge(*export_args, "--calibration", method, may_fail=True)
        if exported is not None:
            return {**exported, "calibration_used": method}
    sys.exit("build_default_model: no calibration method passes the int8 verification")


def _new_day_accuracy(bundle: Path, seeds: list[int], per_class: int,
                      work: Path) -> dict[str, Any]:
    """The bundle (through the runtime, every window) on fresh synthetic recordings: seeds
    the corpus never used, so other days of the same skin; mean and per recording."""
    if not seeds:
        return {"accuracy": None, "recordings": []}
    per: list[dict[str, Any]] = []
    for s in seeds:
        path = work / f"new-day-s{s}-{per_class}.tedata"
        if not path.is_file():  # (a synthetic recording is a pure function of its seed)
            _tactedge("data", "synth", "--out", str(path), "--per-class", str(per_class),
                      "--seed", str(s), "--json")
        rep = _tactedge("eval", str(bundle), "--data", str(path), "--json") or {}
        per.append({"seed": s, "accuracy": rep.get("accuracy"), "n": rep.get("n"),
                    "command": f"tactedge data synth --per-class {per_class} --seed {s}"})
    accs = [float(r["accuracy"]) for r in per]
    return {"accuracy": round(sum(accs) / len(accs), 4),
            "spread": round(max(accs) - min(accs), 4), "recordings": per,
            "what": "int8 bundle, every window of each recording (tactedge eval --data)"}


def _complete_provenance(bundle: Path, extra: dict[str, Any], report: dict[str, Any]) -> bytes:
    """The bundle's bytes with ``extra`` merged into its provenance and ``report`` into its
    report: validated, re-sealed (fresh integrity digest) and loaded back by the runtime,
    all by the export's own tool."""
    from tactedge.export import update_metadata

    return bytes(update_metadata(bundle.read_bytes(), provenance=extra, report=report))


def _portable(args: list[str], work: Path) -> list[str]:
    """Command-line arguments with nothing of this machine in them: the work folder
    becomes ``$WORK``, a path in the checkout becomes relative to it, any other absolute
    path its file name (provenance is read on other machines)."""
    out = []
    for a in args:
        a = a.replace(str(work), "$WORK")
        p = Path(a)
        if p.is_absolute():
            try:
                a = str(p.resolve().relative_to(ROOT))
            except ValueError:
                a = p.name
        out.append(a)
    return out


def _train_summary(run_dir: Path) -> dict[str, Any]:
    """What ``tactedge train --json`` printed, rebuilt from the run's config (for --resume)."""
    cfg = json.loads((run_dir / "config.json").read_text())
    m, t = cfg.get("metrics", {}), cfg.get("timing", {})
    split = cfg.get("split", {})
    return {
        "profile": (cfg.get("profile") or {}).get("name"),
        "epochs_run": m.get("epochs_run"), "best_epoch": m.get("best_epoch"),
        "split_sizes": split.get("sizes"), "test_accuracy": m.get("test_accuracy"),
        "val_accuracy": m.get("val_accuracy"), "fit_seconds": t.get("fit_seconds"),
        "threads": t.get("threads"),
    }


def _regraft(source: Path, data: Path, out: Path) -> dict[str, Any]:
    """``source``'s graph, normalization and gate with what the export now adds, written to
    ``out``: the runtime's baseline tracking (reference: the synthetic skin's no-contact
    level of the training corpus) and the class memory of the corpus's training split
    under that graph, stored compactly. ``data`` must be the corpus ``source`` was trained
    on (its digest is checked). Returns the source's provenance."""
    import hashlib

    import numpy as np

    from tactedge.data import load_dataset
    from tactedge.data.prepare import supervised_labels
    from tactedge.data.splits import make_splits
    from tactedge.data.synth import campaign_of, no_contact_level
    from tactedge.export import update_metadata
    from tactedge.recalibrate.core import memory_of
    from tactedge.recalibrate.shots import Shots
    from tactedge.runtime.baseline import ACQUIRE_S, BaselineTracking
    from tactedge.runtime.bundle import Bundle

    raw = source.read_bytes()
    meta = Bundle.from_bytes(raw).metadata
    prov = meta.provenance
    digest = hashlib.sha256(data.read_bytes()).hexdigest()
    if digest != prov.get("dataset_sha256"):
        sys.exit(f"build_default_model: {data} is not the corpus {source.name} was trained on "
                 f"(sha256 {digest[:16]}, provenance {str(prov.get('dataset_sha256'))[:16]})")
    ds = load_dataset(data)
    labels, _ = supervised_labels(ds)
    splits = make_splits(labels, str(prov["split"]), int(prov["split_seed"]),
                         n_classes=len(ds.class_names))  # as tactedge train drew them
    train = np.asarray(splits.train, np.int64)
    train = train[labels[train] >= 0]
    train = train[np.argsort(labels[train], kind="stable")]  # the memory in class order
    names = tuple(ds.class_names)
    if names != meta.class_names:
        sys.exit("build_default_model: the corpus's classes are not the bundle's")
    print(f"+ class memory of {train.size} training windows through {source.name}",
          file=sys.stderr, flush=True)
    t0 = time.monotonic()
    samples = np.asarray(ds.samples[train])
    shots = Shots(raw=samples.reshape(train.size, samples.shape[1], -1),
                  labels=tuple(names[int(c)] for c in labels[train]), source=data.name)
    days = (ds.provenance or {}).get("day")
    memory = memory_of(raw, shots, "hidden",
                       None if days is None else np.asarray(days)[train])
    print(f"  done in {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    m = ds.meta
    level = no_contact_level(geometry=meta.geometry, **campaign_of(m))
    tracking = BaselineTracking.from_levels(
        level, fit={"source": f"{data.name}: the synthetic skin's no-contact level over the "
                              "recording's days"}, acquire_s=ACQUIRE_S)
    tracking.check(meta.geometry.taxels, meta.geometry.rate_hz, meta.geometry.adc_max)
    compact = replace(memory, encoding="compact").to_dict()
    memory_report = {"written": True, "windows": int(train.size), "features": "hidden",
                     "tensor": memory.tensor, "dim": memory.dim, "encoding": "compact"}
    out.write_bytes(update_metadata(raw, report={"memory": memory_report},
                                    memory=compact, baseline=tracking.to_dict()))
    return prov


def _tracked_new_day(bundle: Path, seeds: list[int], per_class: int) -> dict[str, Any]:
    """The bundle on the same recordings laid out as the robot lives them (the skin idle
    between sweeps) and tracked by the runtime: ``tactedge.bench.baseline_newday``."""
    cmd = [sys.executable, "-m", "tactedge.bench.baseline_newday", "--model", str(bundle),
           "--seeds", *map(str, seeds), "--per-class", str(per_class), "--lead-s", "0", "--json"]
    print("+ python -m tactedge.bench.baseline_newday --seeds " + " ".join(map(str, seeds)),
          file=sys.stderr, flush=True)
    t0 = time.monotonic()
    doc = json.loads(subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True).stdout)
    print(f"  done in {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    rows = [{"seed": r["seed"], "accuracy": round(r["tracked"], 4), "n": r["windows"]}
            for r in doc["rows"]]
    accs = [r["accuracy"] for r in rows]
    return {"accuracy": round(sum(accs) / len(accs), 4), "spread": round(max(accs) - min(accs), 4),
            "recordings": rows,
            "what": "the same, each recording streamed with idle skin between sweeps and "
                    "tracked (python -m tactedge.bench.baseline_newday --lead-s 0)"}


def _finish(bundle: Path, args: argparse.Namespace, work: Path, corpus: dict[str, Any],
            trained: dict[str, Any], steps: dict[str, list[str]], memory_note: str,
            source_prov: dict[str, Any] | None) -> tuple[bytes, dict[str, Any]]:
    """Verify the exported ``bundle`` (int8, the demo clearly above chance), score it on new
    days, and return its bytes with the provenance completed, and what the build prints."""
    from tactedge.data.synth import SYNTH_VERSION
    from tactedge.runtime.bundle import Bundle

    meta = Bundle.load(bundle).metadata
    if meta.precision != "int8":
        sys.exit(f"build_default_model: exported {meta.precision}, expected int8")
    demo = (_tactedge("demo", "--model", str(bundle), "--speed", "max", "--seconds", "2",
                      *[a for m in range(meta.num_classes) for a in ("--material", str(m))],
                      "--json") or {})["summary"]
    chance = 1.0 / meta.num_classes
    if demo["accuracy"] is None or demo["accuracy"] < MIN_SIM_ACCURACY_VS_CHANCE * chance:
        sys.exit(f"build_default_model: sim accuracy {demo['accuracy']} is too close to chance")
    seeds = [int(v) for v in args.new_day_seeds.split(",") if v]
    new_day = _new_day_accuracy(bundle, seeds, args.new_day_per_class, work)
    tracked = (_tracked_new_day(bundle, seeds, args.new_day_per_class)
               if seeds and meta.baseline_tracking is not None else None)
    same_day = (meta.report.get("accuracy") or {}).get("int8")
    extra: dict[str, Any] = {
        "dataset": (f"synthetic skin v{SYNTH_VERSION}: tactedge data synth --per-class "
                    f"{args.per_class} --seed {args.seed}"
                    + (f" --day-changes {args.day_changes}" if args.day_changes else "")
                    + (f" --days {args.days}" if args.days else "")
                    + f" ({corpus.get('n', '?')} sweeps, "
                    f"{meta.num_classes} materials)"),
        "run_dir": "(temporary)",
        "calibration": "the training split of that corpus",
        "training": {
            "profile": trained.get("profile"),
            "epochs_run": trained.get("epochs_run"),
            "best_epoch": trained.get("best_epoch"),
            "split_sizes": trained.get("split_sizes"),
            "test_accuracy_torch": trained.get("test_accuracy"),
            "val_accuracy": trained.get("val_accuracy"),
            "fit_seconds": trained.get("fit_seconds"),
            "threads": trained.get("threads"),
        },
        # New-day first: what the robot sees on a day the model never saw.
        "accuracy": {
            "new_day": new_day,
            **({"new_day_tracked": tracked} if tracked else {}),
            "same_day": {"accuracy": same_day, "what": "int8 on the corpus's fixed test split "
                         "(the training days)"},
        },
        "class_memory": memory_note,
        "sim_check": {"kind": "new-day (the simulated skin streams a day of its own)",
                      **{k: demo[k] for k in ("predictions", "accuracy", "materials")}},
        "built_by": "python scripts/build_default_model.py "
                    + shlex.join(_portable(sys.argv[1:], work)),
        "commands": ["tactedge " + shlex.join(_portable(a, work))
                     for a in (steps["synth"], steps["train"], steps["export"])],
    }
    if source_prov is not None:  # the graph is the source's: so are its training and commands
        extra["training"] = source_prov.get("training")
        extra["commands"] = [*source_prov.get("commands", []),
                             "python scripts/build_default_model.py --graph-from "
                             f"{args.graph_from.name}: baseline tracking and the class memory "
                             "added (tactedge.export.update_metadata)"]
        extra["graph"] = ("the graph, normalization and contact gate of the bundle those "
                          "commands built, unchanged")
    # The build's temporary paths mean nothing on the robot: name the corpus instead.
    quant = {**meta.report.get("quantization", {}),
             "calibration_source": "the training split of the corpus in provenance.dataset"}
    final = _complete_provenance(bundle, extra, {"quantization": quant})
    return final, {"new_day_accuracy": new_day, "new_day_tracked": tracked,
                   "same_day_test_accuracy": meta.report.get("accuracy", {}),
                   "sim_accuracy": demo["accuracy"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="cpu", help="training profile (default: cpu)")
    parser.add_argument("--per-class", type=int, default=200,
                        help="synthetic sweeps per material (default 200, the shipped model's)")
    parser.add_argument("--seed", type=int, default=0, help="corpus and training seed")
    parser.add_argument("--threads", type=int, default=None, help="torch threads for training")
    parser.add_argument("--epochs", type=int, default=None, help="override the profile's epochs")
    parser.add_argument("--work", type=Path, default=None, help="keep intermediate files here")
    parser.add_argument("--out", type=Path, default=TARGET, help=f"default: {TARGET}")
    parser.add_argument("--calibration", choices=CALIBRATIONS, default=None,
                        help="only this int8 calibration (default: try them in order)")
    parser.add_argument("--form", choices=("conv2d", "taxel-major"), default=None,
                        help="int8 graph form passed to tactedge export (default: its own)")
    parser.add_argument("--min-agreement", type=float, default=MIN_AGREEMENT,
                        help=f"int8/fp32 top-1 agreement the export must verify "
                             f"(default {MIN_AGREEMENT})")
    parser.add_argument("--augment", default=AUGMENT,
                        help=f"sensor augmentation passed to tactedge train (default: {AUGMENT})")
    parser.add_argument("--day-changes", default=None, metavar="LIST",
                        help="passed to tactedge data synth: the corpus's day-to-day changes "
                             "(default: all four; gain,hardness,force renders the days as the "
                             "baseline tracker hands them)")
    parser.add_argument("--new-day-seeds", default="12,13,14",
                        help="synthetic recordings (seeds the corpus never used) the bundle is "
                             "scored on: its new-day accuracy (default 12,13,14)")
    parser.add_argument("--days", type=int, default=None,
                        help="passed to tactedge data synth: recording days the corpus spreads "
                             "over (default: its 4)")
    parser.add_argument("--new-day-per-class", type=int, default=10,
                        help="sweeps per material in each new-day recording (default 10)")
    parser.add_argument("--memory", choices=("auto", "no"), default="auto",
                        help="auto (default): export with the class memory, again without it "
                             "when the bundle would pass the 2 MB cap; no: without it at once "
                             "(one export instead of two where the cap is known to be passed)")
    parser.add_argument("--resume", action="store_true",
                        help="reuse the corpus and run already in --work (after a failed step)")
    parser.add_argument("--graph-from", type=Path, default=None, metavar="BUNDLE",
                        help="no training: take BUNDLE's graph (trained on the corpus this "
                             "build synthesizes, checked by digest) and add the baseline "
                             "tracking and the compact class memory")
    args = parser.parse_args()

    work_ctx = tempfile.TemporaryDirectory(prefix="tactedge-build-") if args.work is None else None
    work = Path(work_ctx.name) if work_ctx else args.work
    work.mkdir(parents=True, exist_ok=True)
    data, run_dir, bundle = work / "synth.tedata", work / "run", work / "default.onnx"
    seed = str(args.seed)
    synth_args = ["data", "synth", "--out", str(data), "--per-class", str(args.per_class),
                  "--seed", seed, "--json"]
    if args.day_changes:
        synth_args += ["--day-changes", args.day_changes]
    if args.days:
        synth_args += ["--days", str(args.days)]
    train_args = ["train", "--data", str(data), "--out", str(run_dir), "--profile", args.profile,
                  "--split", "full", "--seed", seed, "--augment", args.augment,
                  "--force", "--json"]
    if args.threads:
        train_args += ["--threads", str(args.threads)]
    if args.epochs:
        train_args += ["--epochs", str(args.epochs)]
    # (--force: the bundle in the work folder is this build's own, exported again without
    # the class memory when the finished bundle would pass the cap.)
    export_args = ["export", str(run_dir), "--out", str(bundle), "--precision", "int8",
                   "--baseline", "track", "--memory-encoding", "compact", "--force", "--json"]
    if args.form:
        export_args += ["--form", args.form]
    export_args += ["--min-agreement", str(args.min_agreement)]

    t0 = time.monotonic()
    resume = args.resume and (run_dir / "config.json").is_file()
    memory_note = "class memory of the training split, compact (tactedge.runtime.head)"
    source_prov: dict[str, Any] | None = None
    if args.graph_from is not None:
        corpus = _tactedge(*(["data", "info", str(data), "--json"] if data.is_file()
                             else synth_args)) or {}
        source_prov = _regraft(args.graph_from, data, bundle)
        trained = {**(source_prov.get("training") or {})}
        exported: dict[str, Any] = {"size_bytes": bundle.stat().st_size}
    elif resume:
        corpus = _tactedge("data", "info", str(data), "--json") or {}
        trained = _train_summary(run_dir)
    else:
        corpus = _tactedge(*synth_args) or {}
        trained = _tactedge(*train_args) or {}
    if source_prov is None:
        if args.memory == "no":
            export_args.append("--no-memory")
            memory_note = ("no class memory (--memory no: with it the bundle passes the "
                           f"{MAX_BYTES}-byte cap)")
        exported = _export(export_args, args.calibration)
        export_args += ["--calibration", exported["calibration_used"]]
    from tactedge._atomic import atomic_write_bytes

    steps = {"synth": synth_args, "train": train_args, "export": export_args}
    final, summary = _finish(bundle, args, work, corpus, trained, steps, memory_note,
                             source_prov)
    # With its class memory when the finished bundle stays under the 2 MB cap (the memory
    # is 36 classes x the head's hidden features); else without, said in the provenance
    # (recalibrating then takes --memory-from with the corpus, docs/recalibration.md).
    if len(final) > MAX_BYTES and source_prov is None and args.memory == "auto":
        memory_note = (f"no class memory: with it the bundle is {len(final)} bytes, over the "
                       f"{MAX_BYTES}-byte cap")
        print(f"  {memory_note}; exporting without", file=sys.stderr, flush=True)
        export_args[export_args.index("--calibration"):] = ["--no-memory"]
        exported = _export(export_args, exported["calibration_used"])
        export_args += ["--calibration", exported["calibration_used"]]
        final, summary = _finish(bundle, args, work, corpus, trained, steps, memory_note,
                                 source_prov)
    if len(final) > MAX_BYTES:
        sys.exit(f"build_default_model: bundle is {len(final)} bytes (> {MAX_BYTES})")
    atomic_write_bytes(args.out, final)
    print(json.dumps({
        "out": str(args.out), "size_bytes": len(final), "profile": args.profile,
        **summary, "class_memory": memory_note,
        "export": {k: exported.get(k) for k in ("size_bytes", "latency_ms") if k in exported},
        "minutes": round((time.monotonic() - t0) / 60, 1),
    }, indent=2))
    if work_ctx:
        work_ctx.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
