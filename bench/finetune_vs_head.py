"""Error against run time: head-only recalibration on the robot against full fine-tuning of
the whole network in torch on the workstation, on the same k-shot data.

``python -m tactedge.bench.finetune_vs_head --run RUN_DIR --bundle BASE.onnx``
(``docs/recalibration.md`` quotes its output). ``RUN_DIR`` is the base's torch run
(``tactedge train``), ``BASE.onnx`` its int8 export (``tactedge export``, which writes the
class memory). Two scenarios, k shots per class for each k:

* ``new``: materials the base never saw (``synthesize(K + 6, 30, seed=1)``, the last 6),
  the first k sweeps of each as shots, sweeps 17 on held out; accuracy on them and on
  the base's own test split (the K old classes);
* ``drift``: a second skin (``synthesize(K, 30, seed=2, skin=1)``), the first k windows of
  each of 9 known materials as the recording, windows 17 on of every material held out.

What each arm sees. **Head-only** (numpy, ``tactedge.recalibrate``, as ``tactedge
recalibrate --add`` / ``--drift auto`` run it): the k shots, and for the known classes the
base bundle's class memory — per class the mean and the pooled spread of the hidden layer
over the base's whole training split (and, for drift, its normalized levels and texture
spreads per taxel). **Full fine-tuning** (torch, :class:`Recipe`): the same k shots and the
windows of that same training split themselves — so it sees at least what the memory
summarises. Both are scored on the same held-out windows, through the exported int8
bundle (``export_run``, the command's own pipeline) for fine-tuning.

Figures per arm and k: accuracy, fit wall and CPU seconds (this process, 1 thread) and the
1-minute load average, the bundle's batch-1 one-thread latency (``Bundle.run``,
interleaved with the base and the other arm's bundle, so the head applied in numpy is
counted) and size. torch is imported only by the fine-tuning arm. A long comparison can
be split over processes (``--parts``, ``--ks``) and merged (``--tables A.json B.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge._atomic import atomic_file, atomic_write_text
from tactedge.bench.bundle_scores import accuracy, latency, subset, windows
from tactedge.bench.finetune_arm import (
    SHOTS_MAX,
    Corpus,
    Recipe,
    balanced_order,
    choose_recipe,
    clock,
    export_finetuned,
    finetune,
    first_sweeps,
    since,
)
from tactedge.data import Dataset, load_dataset, save_dataset
from tactedge.data.splits import Splits
from tactedge.data.synth import synthesize
from tactedge.geometry import SensorGeometry
from tactedge.machine import cpu_label
from tactedge.preprocess import Normalizer
from tactedge.recalibrate import Options, Shots, recalibrate
from tactedge.runtime.bundle import Bundle

__all__ = ["KS", "Corpus", "Recipe", "balanced_order", "choose_recipe", "compare", "finetune",
           "main", "merge", "standard_corpus", "tables"]

KS = (1, 2, 4, 5, 8, 16)  # 5: the goal figure
NEW_MATERIALS = 6
DRIFT_CLASSES = 9
I64 = npt.NDArray[np.int64]


# --- the two scenarios ----------------------------------------------------------------------


def _scenario_data(corpus: Corpus, scenario: str, work: Path
                   ) -> tuple[Path, tuple[str, ...], dict[str, Any]]:
    """One dataset file per scenario holding everything an arm may train or be scored on,
    and where each part lies in it (for the fine-tuned runs' splits)."""

    tr, te = corpus.base_train, corpus.base_test
    names = tuple(tr.class_names)
    if scenario == "new":
        src = corpus.new
        pool = first_sweeps(src, corpus.new_classes, 0, SHOTS_MAX)
        held = first_sweeps(src, corpus.new_classes, SHOTS_MAX, None)
        names = names + tuple(src.class_names[c] for c in corpus.new_classes)
        relabel = {c: len(tr.class_names) + j for j, c in enumerate(corpus.new_classes)}
        parts = [(tr, np.arange(len(tr.labels)), None), (te, np.arange(len(te.labels)), None),
                 (src, pool, relabel), (src, held, relabel)]
    else:
        src = corpus.skin
        pool = first_sweeps(src, corpus.drift_classes, 0, SHOTS_MAX)
        held = first_sweeps(src, range(len(names)), SHOTS_MAX, None)
        parts = [(tr, np.arange(len(tr.labels)), None), (te, np.arange(len(te.labels)), None),
                 (src, pool, None), (src, held, None)]
    samples, labels, where, at = [], [], [], 0
    for ds, idx, rel in parts:
        samples.append(np.asarray(ds.samples[idx]))
        lab = ds.labels[idx]
        labels.append(np.array([rel[int(v)] for v in lab]) if rel else lab)
        where.append(np.arange(at, at + idx.size, dtype=np.int64))
        at += idx.size
    ds = Dataset(samples=np.concatenate(samples), labels=np.concatenate(labels).astype(np.int64),
                 class_names=names, geometry=tr.geometry)
    path = work / f"{scenario}.tedata"
    save_dataset(ds, path)
    return path, names, {"train": where[0], "test": where[1], "pool": where[2],
                         "held": where[3], "labels": ds.labels, "dataset": ds}


def _shots_of(pool: I64, labels: I64, k: int) -> I64:
    return np.concatenate([pool[labels[pool] == c][:k] for c in np.unique(labels[pool])])


def _opts(**kw: Any) -> Options:
    # accept_worse and drift_today: this comparison measures each arm's fit as it comes
    # out (scored on held-out windows below); whether recalibrate would write it against
    # its parent is recalibration_days.py's question
    return Options(accept_worse=True, drift_today=True, **kw)


def _head_only_arms(scenario: str) -> list[tuple[str, Options]]:
    if scenario == "new":
        return [("head-only logreg", _opts(mode="add", method="logreg")),
                ("head-only prototype", _opts(mode="add", method="prototype"))]
    return [("head-only offsets+scales", _opts(mode="replace", drift="auto", fit_head=False)),
            ("head-only offsets+scales+head", _opts(mode="replace", drift="auto"))]


def _full_finetuning(run_dir: Path, scenario: str, k: int, at: dict[str, Any],
                     shot_idx: I64, names: tuple[str, ...], path: Path, norm: Normalizer,
                     recipe: Recipe, out: Path, reuse: dict[str, Any] | None
                     ) -> dict[str, Any]:
    """The fine-tuned bundle of ``(scenario, k)`` written to ``out``, and what it cost (an
    earlier run's figures when ``reuse`` holds them and its bundle is still there)."""
    if reuse is not None and out.exists():
        keep = ("fit_wall_s", "fit_cpu_s", "load_1min", "train_loss", "windows",
                "steps", "export_wall_s", "export_note")
        return {**{key: reuse[key] for key in keep if key in reuse}, "reused": True}
    ds, labels = at["dataset"], at["labels"]
    train = np.concatenate([at["train"], shot_idx])
    groups = labels[train].copy()
    if scenario == "drift":  # each recorded class on the new skin: its own group
        groups[at["train"].size:] += len(names)
    x = norm(windows(ds, train))
    model, fit = finetune(run_dir, x, labels[train], groups, len(names), recipe)
    del x
    cost: dict[str, Any] = dict(fit)
    cost.update(export_finetuned(run_dir, model, names, path, train,
                                 np.concatenate([at["test"], at["held"]]), out,
                                 {"scenario": scenario, "k": k, "recipe": asdict(recipe)}))
    return cost


def compare(run_dir: Path, bundle: Path, corpus: Corpus, ks: tuple[int, ...],
            recipe: Recipe, work: Path, parts: tuple[str, ...] = ("new", "drift"),
            repeats: int = 200, log: Any = None,
            reuse_ft: dict[tuple[str, int], dict[str, Any]] | None = None) -> dict[str, Any]:
    """Both arms, both scenarios, every k: the result document (see the module docstring).
    ``reuse_ft``: fine-tuning rows of an earlier run by ``(scenario, k)``, whose bundles are
    still in ``work``: not trained again (only the head-only arm reruns; accuracy and
    latency are measured again on the kept bundle)."""
    from tactedge.train.run import read_config  # torch: the run's module

    say = log or (lambda row: None)
    parent = bundle.read_bytes()
    pmeta = Bundle.from_bytes(parent).metadata
    if pmeta.class_memory is None:
        raise SystemExit(f"{bundle} carries no class memory: export it again with this "
                         "tactedge (the head-only arm learns against it)")
    norm = Normalizer.from_dict(read_config(run_dir)["normalization"])
    te = corpus.base_test
    test = (windows(te, np.arange(len(te.labels))), np.array(te.class_names)[te.labels])
    result: dict[str, Any] = {
        "cpu": f"{cpu_label()} ({os.cpu_count()} cores)", "ks": list(ks),
        "recipe": asdict(recipe), "base_old_accuracy": round(accuracy(parent, *test), 4)}
    for scenario in parts:
        path, names, at = _scenario_data(corpus, scenario, work)
        ds, labels = at["dataset"], at["labels"]
        held = (windows(ds, at["held"]), np.array(names)[labels[at["held"]]])
        rows: list[dict[str, Any]] = []
        if scenario == "drift":
            rows.append({"k": 0, "arm": "parent as is",
                         "accuracy": round(accuracy(parent, *held), 4),
                         "orig_accuracy": result["base_old_accuracy"]})
        for k in ks:
            shot_idx = _shots_of(at["pool"], labels, k)
            shots = Shots(windows(ds, shot_idx), tuple(names[i] for i in labels[shot_idx]),
                          f"{scenario} k={k}")
            bundles: dict[str, bytes] = {"base": parent}
            k_rows = []
            for arm, opts in _head_only_arms(scenario):
                t = clock()
                r = recalibrate(parent, shots, opts)
                bundles[arm] = r.data
                k_rows.append({"k": k, "arm": arm, **since(t),
                               "converged": r.report.get("convergence", {}).get("converged")})
            out = work / f"{scenario}_k{k}.onnx"
            cost = _full_finetuning(run_dir, scenario, k, at, shot_idx, names, path, norm,
                                    recipe, out, (reuse_ft or {}).get((scenario, k)))
            bundles["full fine-tuning"] = out.read_bytes()
            k_rows.append({"k": k, "arm": "full fine-tuning", **cost})
            lat = latency(bundles, pmeta.window.length, pmeta.geometry.taxels, repeats)
            result.setdefault("base_latency", []).append({"scenario": scenario, "k": k,
                                                          **lat["base"]})
            for row in k_rows:
                _score(row, bundles[row["arm"]], lat[row["arm"]], scenario, held, test)
                say(row)
            rows.extend(k_rows)
        result[scenario] = rows
    return result


def _score(row: dict[str, Any], data: bytes, lat: dict[str, float], scenario: str,
           held: tuple[npt.NDArray[Any], npt.NDArray[Any]],
           test: tuple[npt.NDArray[Any], npt.NDArray[Any]]) -> None:
    """An arm's bundle ``data`` scored on the held-out and the base's test windows."""
    row.update(bundle_size_bytes=len(data), latency_batch1=lat)
    if scenario == "new":
        row["new_accuracy"] = round(accuracy(data, *held), 4)
        row["old_accuracy"] = round(accuracy(data, *test), 4)
    else:
        row["accuracy"] = round(accuracy(data, *held), 4)
        row["orig_accuracy"] = round(accuracy(data, *test), 4)


def standard_corpus(run_dir: Path, new_per_class: int = 30) -> Corpus:
    """The page's corpus: the run's own dataset and split, 6 new materials, a second skin."""
    from tactedge.train.run import read_config  # torch: the run's module


    config = read_config(run_dir)
    base = load_dataset(config["data"]["path"])
    sp = Splits.from_dict(json.loads((run_dir / "split.json").read_text()))
    k = len(base.class_names)
    geometry = SensorGeometry.from_dict(config["geometry"])
    length = int(config["window"]["length"])
    new = synthesize(k + NEW_MATERIALS, new_per_class, seed=1, geometry=geometry, length=length)
    skin = synthesize(k, new_per_class, seed=2, skin=1, geometry=geometry, length=length)
    drift = tuple(int(c) for c in np.random.default_rng(0).choice(k, min(DRIFT_CLASSES, k),
                                                                   replace=False))
    return Corpus(subset(base, sp.train), subset(base, sp.test), new, skin,
                  tuple(range(k, k + NEW_MATERIALS)), drift, subset(base, sp.val))


# --- output ---------------------------------------------------------------------------------


def goal(result: dict[str, Any], k: int = 5) -> dict[str, Any] | None:
    """Head-only (logistic regression) within 5 pp of full fine-tuning on the new materials?"""
    rows = {r["arm"]: r for r in result.get("new", []) if r["k"] == k}
    if "head-only logreg" not in rows or "full fine-tuning" not in rows:
        return None
    head, full = rows["head-only logreg"]["new_accuracy"], rows["full fine-tuning"]["new_accuracy"]
    gap = 100 * (full - head)
    return {"k": k, "head_only_new": head, "full_ft_new": full, "gap_pp": round(gap, 1),
            "met": gap <= 5.0}


def merge(docs: list[dict[str, Any]]) -> dict[str, Any]:
    """One result from several (runs split by scenario or by k): every ``(k, arm)`` row of
    each scenario, the first document holding it wins; sorted by k."""
    result = {k: v for k, v in docs[0].items() if k not in ("new", "drift", "base_latency")}
    result["merged_from"] = len(docs)
    for scenario in ("new", "drift"):
        rows: dict[tuple[int, str], dict[str, Any]] = {}
        for doc in docs:
            for r in doc.get(scenario, []):
                rows.setdefault((r["k"], r["arm"]), r)
        if rows:
            result[scenario] = sorted(rows.values(), key=lambda r: r["k"])
    seen = {(r["scenario"], r["k"]): r for doc in reversed(docs)
            for r in doc.get("base_latency", [])}
    result["base_latency"] = sorted(seen.values(), key=lambda r: (r["scenario"], r["k"]))
    result["ks"] = sorted({r["k"] for sc in ("new", "drift") for r in result.get(sc, [])
                           if r["k"]})
    result["goal_5_shots"] = goal(result)
    return result


def tables(result: dict[str, Any]) -> str:
    """The page's tables, from a result document."""
    out = []

    def cost(r: dict[str, Any]) -> str:
        lat = r["latency_batch1"]
        ex = f" + {r['export_wall_s']:.0f} export" if "export_wall_s" in r else ""
        return (f"{r['fit_wall_s']:.1f}{ex} | {r['fit_cpu_s']:.1f} | {r['load_1min']:.1f} | "
                f"{lat['p50_ms']:.1f} / {lat['p90_ms']:.1f} | {r['bundle_size_bytes'] / 1e6:.2f}")

    if "new" in result:
        out += ["| k | arm | new 6 % | old 36 % | fit wall s | fit CPU s | load | "
                "latency p50 / p90 ms | MB |", "|---|---|---|---|---|---|---|---|---|"]
        for r in result["new"]:
            out.append(f"| {r['k']} | {r['arm']} | {100 * r['new_accuracy']:.1f} | "
                       f"{100 * r['old_accuracy']:.1f} | {cost(r)} |")
    if "drift" in result:
        out += ["", "| k per material (9 recorded) | arm | second skin % | original skin % | "
                "fit wall s | fit CPU s | load | latency p50 / p90 ms | MB |",
                "|---|---|---|---|---|---|---|---|---|"]
        for r in result["drift"]:
            tail = cost(r) if "fit_wall_s" in r else " | | | | "
            out.append(f"| {r['k']} | {r['arm']} | {100 * r['accuracy']:.1f} | "
                       f"{100 * r['orig_accuracy']:.1f} | {tail} |")
    g = goal(result)
    if g is not None:
        out += ["", f"Goal, k = {g['k']}: head-only {100 * g['head_only_new']:.1f} % against "
                f"full fine-tuning {100 * g['full_ft_new']:.1f} % on the new materials "
                f"(gap {g['gap_pp']:+.1f} pp): {'met' if g['met'] else 'not met'}."]
    return "\n".join(out)


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    styles = {"head-only logreg": "o-", "head-only prototype": "s--",
              "head-only offsets+scales": "s--", "head-only offsets+scales+head": "o-",
              "full fine-tuning": "D-"}
    colors = {"head-only logreg": "C0", "head-only prototype": "C2",
              "head-only offsets+scales": "C0", "head-only offsets+scales+head": "C2",
              "full fine-tuning": "C3"}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.3))
    ax1, ax2, ax3 = axes
    for arm in ("head-only logreg", "head-only prototype", "full fine-tuning"):
        rows = [r for r in result.get("new", []) if r["arm"] == arm]
        if rows:
            ks = [r["k"] for r in rows]
            ax1.plot(ks, [100 * r["new_accuracy"] for r in rows], styles[arm],
                     color=colors[arm], label=f"6 new, {arm}")
            ax1.plot(ks, [100 * r["old_accuracy"] for r in rows], styles[arm], alpha=0.35,
                     color=colors[arm], label=f"36 old, {arm}")
    if "base_old_accuracy" in result:
        ax1.axhline(100 * result["base_old_accuracy"], color="k", lw=0.8, ls=":",
                    label="36 old, base")
    ax1.set_title("new materials added")
    d = result.get("drift", [])
    for arm in ("head-only offsets+scales", "head-only offsets+scales+head", "full fine-tuning"):
        rows = [r for r in d if r["arm"] == arm]
        if rows:
            ax2.plot([r["k"] for r in rows], [100 * r["accuracy"] for r in rows], styles[arm],
                     color=colors[arm], label=arm)
    none = [r["accuracy"] for r in d if r["k"] == 0]
    if none:
        ax2.axhline(100 * none[0], color="r", lw=0.8, ls="--", label="second skin, base as is")
        ax2.axhline(100 * result["base_old_accuracy"], color="k", lw=0.8, ls=":",
                    label="original skin, base")
    ax2.set_title(f"drift: second skin, {DRIFT_CLASSES} materials recorded")
    for scenario, mark in (("new", "-"), ("drift", ":")):
        for arm in sorted({r["arm"] for r in result.get(scenario, []) if "fit_wall_s" in r}):
            rows = [r for r in result[scenario] if r["arm"] == arm]
            ax3.plot([r["k"] for r in rows], [r["fit_cpu_s"] for r in rows],
                     styles[arm][0] + mark, color=colors[arm], label=f"{scenario}: {arm}")
    ax3.set_yscale("log")
    ax3.set_ylabel("fit CPU s (1 thread)")
    ax3.set_title("fit time")
    for ax in axes:
        ax.set_xscale("log", base=2)
        ax.set_xlabel("k (shots per class)")
        ax.legend(fontsize=6)
    ax1.set_ylabel("accuracy % (held out)")
    ax2.set_ylabel("accuracy % on the second skin (held out)")
    fig.suptitle(f"head-only recalibration against full fine-tuning — {result.get('cpu', '')}",
                 fontsize=9)
    fig.tight_layout()
    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tactedge.bench.finetune_vs_head",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", help="the base's torch run (tactedge train)")
    ap.add_argument("--bundle", help="its int8 bundle (tactedge export; carries class memory)")
    ap.add_argument("--ks", default=",".join(map(str, KS)))
    ap.add_argument("--parts", default="new,drift")
    ap.add_argument("--work", default=None, help="keep the datasets, runs and bundles here")
    ap.add_argument("--repeats", type=int, default=200, help="latency calls per bundle")
    ap.add_argument("--epochs", type=int, default=Recipe.epochs)
    ap.add_argument("--per-group", type=int, default=Recipe.per_group)
    ap.add_argument("--new-per-class", type=int, default=30)
    ap.add_argument("--reuse", default=None, metavar="RESULT.json",
                    help="keep this earlier result's scenarios that --parts does not run")
    ap.add_argument("--reuse-ft", action="store_true",
                    help="with --reuse and the same --work: keep its fine-tuned bundles and "
                         "their fit figures, rerun only the head-only arm")
    ap.add_argument("--json", default=None, metavar="PATH", help="write the result here")
    ap.add_argument("--plot", default=None, metavar="PNG")
    ap.add_argument("--tables", default=None, nargs="+", metavar="RESULT.json",
                    help="only print the page's tables (and --plot, --json) from earlier "
                         "results (one per scenario, say: the first holding it wins)")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.tables:
        result = merge([json.loads(Path(p).read_text()) for p in args.tables])
    else:
        if not (args.run and args.bundle):
            ap.error("--run and --bundle are needed (or --tables)")
        run_dir = Path(args.run)
        recipe = Recipe(epochs=args.epochs, per_group=args.per_group)
        corpus = standard_corpus(run_dir, args.new_per_class)
        ks = tuple(int(k) for k in args.ks.split(","))
        parts = tuple(args.parts.split(","))

        def log(row: dict[str, Any]) -> None:
            print(json.dumps(row), file=sys.stderr, flush=True)

        reuse_ft = None
        if args.reuse_ft:
            if not (args.reuse and args.work):
                ap.error("--reuse-ft needs --reuse and --work")
            earlier = json.loads(Path(args.reuse).read_text())
            reuse_ft = {(sc, r["k"]): r for sc in ("new", "drift") for r in earlier.get(sc, [])
                        if r["arm"] == "full fine-tuning"}
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(args.work or tmp)
            work.mkdir(parents=True, exist_ok=True)
            result = compare(run_dir, Path(args.bundle), corpus, ks, recipe, work, parts,
                             args.repeats, log, reuse_ft)
        if args.reuse:
            old = json.loads(Path(args.reuse).read_text())
            for scenario in ("new", "drift"):
                if scenario not in result and scenario in old:
                    result[scenario] = old[scenario]
                    result.setdefault("reused", []).append(scenario)
        result["goal_5_shots"] = goal(result)
    if args.json:

        atomic_write_text(args.json, json.dumps(result, indent=1))
    print(tables(result))
    if args.plot:
        plot(result, Path(args.plot))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
