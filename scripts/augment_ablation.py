#!/usr/bin/env python3
"""Sensor augmentation, each ingredient on and off, scored on new days.

    python scripts/augment_ablation.py --per-class 40 --seeds 0,1,2 --epochs 8 --out abl/
    python scripts/augment_ablation.py --per-class 400 --days 10 --epochs 25 --configs none \
        --out hod/        # the held-out-days split on a corpus of ten recording days

For every configuration (no augmentation, the ``day`` strengths, and ``day`` with one
ingredient off) and every seed, ``tactedge train --hold-out day`` on one corpus
(``tactedge data synth --seed 0``): the run's test accuracy is on a held-out day
of that corpus (the days it validates and tests on are never trained on), and
``tactedge eval RUN --data NEW.tds`` scores it on a recording it never saw
(``data synth --seed 12``: other days of the same skin), twice: as recorded, and
rendered without its day offsets (``--day-changes gain,hardness,force``), which is
what the runtime's converged baseline tracker hands the model; the held-out day is
scored tracked too (the corpus with each day's no-contact level moved to its mean). The
runs use the project's own commands; each run lands in ``OUT/CONFIG-sSEED`` and is reused
if its ``config.json`` is there, so the script can be stopped and started again. Prints
a table (mean ± std over seeds) and writes ``OUT/ablation.json``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

CONFIGS: dict[str, str] = {
    "none": "none",
    "day": "day",
    # the strengths scripts/build_default_model.py trains the shipped model with (one day)
    "rebuild": "offset=3,gain=0.04,force=0.05,speed=0.03,dropout=0.01",
    "day -offset": "day,-offset",
    "day -gain": "day,-gain",
    "day -force": "day,-force",
    "day -speed": "day,-speed",
    "day -dropout": "day,-dropout",
}


def _tactedge(*args: str) -> dict[str, Any]:
    print("+ tactedge " + shlex.join(args), file=sys.stderr, flush=True)
    out = subprocess.run([sys.executable, "-m", "tactedge", *args], stdout=subprocess.PIPE,
                         text=True, check=True).stdout
    return json.loads(out) if out.strip() else {}


def _tracked_corpus(corpus: Path) -> Path:
    """The corpus as a converged baseline tracker hands it: each day's no-contact level
    moved to the corpus's mean level (the reference a bundle of it carries), rounded."""
    from tactedge.data import load_dataset, save_dataset
    from tactedge.data.synth import at_reference

    out = corpus.with_name(corpus.stem + "-tracked.tds")
    if not out.exists():
        save_dataset(at_reference(load_dataset(corpus)), out)
    return out


def _held_out_day_tracked(run: Path, tracked: Path) -> float:
    """The run's held-out test day, scored on the tracked corpus (the same windows)."""
    from tactedge.data import load_dataset
    from tactedge.data.prepare import normalize, supervised_labels
    from tactedge.preprocess import Normalizer
    from tactedge.train.evaluate import predict_logits
    from tactedge.train.run import load_run

    model, config, splits = load_run(run)
    ds = load_dataset(tracked)
    labels, _ = supervised_labels(ds)
    x = normalize(Normalizer.from_dict(config["normalization"]), ds, splits.test)
    pred = predict_logits(model, x, "cpu").argmax(1)
    return float((pred == labels[splits.test]).mean())


def _stat(xs: list[float]) -> str:
    if not xs:
        return "—"
    sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{100 * statistics.mean(xs):.1f} ± {100 * sd:.1f}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--per-class", type=int, default=40, help="corpus sweeps per material")
    p.add_argument("--days", type=int, default=None,
                   help="recording days the corpus spreads over (data synth --days; default its 4)")
    p.add_argument("--new-day-seed", type=int, default=12, help="the unseen recording's seed")
    p.add_argument("--seeds", default="0,1,2", help="training seeds")
    p.add_argument("--profile", default="cpu")
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--configs", default=",".join(CONFIGS),
                   help=f"which, comma-separated (default all: {', '.join(CONFIGS)})")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    corpus, new = args.out / "corpus.tds", args.out / f"new-{args.new_day_seed}.tds"
    tracked = args.out / f"new-{args.new_day_seed}-tracked.tds"
    if not corpus.exists():
        days = [] if args.days is None else ["--days", str(args.days)]
        _tactedge("data", "synth", "--out", str(corpus), "--per-class", str(args.per_class),
                  "--seed", "0", *days, "--json")
    if not new.exists():
        _tactedge("data", "synth", "--out", str(new), "--per-class", "10",
                  "--seed", str(args.new_day_seed), "--json")
    if not tracked.exists():
        _tactedge("data", "synth", "--out", str(tracked), "--per-class", "10",
                  "--seed", str(args.new_day_seed), "--day-changes", "gain,hardness,force",
                  "--json")
    corpus_tracked = _tracked_corpus(corpus)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    rows: dict[str, dict[str, list[float]]] = {}
    for name in [c.strip() for c in args.configs.split(",") if c.strip()]:
        spec = CONFIGS[name]
        row = rows.setdefault(name, {"held_out_day": [], "held_out_day_tracked": [],
                                     "new_recording": [], "tracked": [], "val": []})
        for seed in seeds:
            run = args.out / f"{name.replace(' ', '')}-s{seed}"
            if not (run / "config.json").is_file():
                _tactedge("train", "--data", str(corpus), "--out", str(run), "--hold-out", "day",
                          "--augment", spec, "--profile", args.profile, "--epochs",
                          str(args.epochs), "--seed", str(seed), "--threads", str(args.threads),
                          "--quiet", "--force", "--json")
            cfg = json.loads((run / "config.json").read_text())
            row["held_out_day"].append(float(cfg["metrics"]["test_accuracy"]))
            row["held_out_day_tracked"].append(_held_out_day_tracked(run, corpus_tracked))
            if cfg["metrics"].get("val_accuracy") is not None:
                row["val"].append(float(cfg["metrics"]["val_accuracy"]))
            scored = _tactedge("eval", str(run), "--data", str(new), "--json")
            row["new_recording"].append(float(scored["accuracy"]))
            scored = _tactedge("eval", str(run), "--data", str(tracked), "--json")
            row["tracked"].append(float(scored["accuracy"]))
            (args.out / "ablation.json").write_text(json.dumps(
                {"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=2))
    print(f"| augmentation | held-out day (val day) | held-out day (test day) | "
          f"the same, tracked | new recording (seed {args.new_day_seed}) | "
          "the same, tracked | seeds |")
    print("|---|---|---|---|---|---|---|")
    for name, row in rows.items():
        print(f"| {name} | {_stat(row['val'])} | {_stat(row['held_out_day'])} | "
              f"{_stat(row['held_out_day_tracked'])} | {_stat(row['new_recording'])} | "
              f"{_stat(row['tracked'])} | {len(row['held_out_day'])} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
