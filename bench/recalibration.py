"""Recalibration figures, reproducible: ``python -m tactedge.bench.recalibration``.

Everything in one run on the synthetic skin and the shipped model (``docs/recalibration.md``
quotes its output):

* ``goal``: 36 classes × 5 shots → a new bundle, in a subprocess with the robot-side
  install only (reports whether torch or onnx were imported);
* ``design``: size and latency of the two ways to carry a new head — (a) the graph's
  last-layer initializers rewritten with the ``onnx`` package, (b) the head in the
  metadata, applied in numpy — against the parent, interleaved; plus what ``onnx``
  adds to the install and to import time; on the shipped 4×4 model and, with
  ``--geometry-bundle``, another grid's bundle;
* ``new``: 6 materials the base never saw, added with k = 1, 2, 4, 8, 16 shots each
  (class memory from the base's training split): accuracy on the new and on the 36 old,
  fit time, for both heads and both feature layers;
* ``drift``: a second synthetic skin (``synthesize(skin=1)``), k windows of each of 9
  known materials recorded: accuracy restored by the normalizer refit (with and
  without a new head).

Full fine-tuning of the whole network in torch is not part of this script (see the page).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from tactedge._atomic import atomic_file, atomic_write_text
from tactedge.bench.bundle_scores import accuracy, latency, subset, windows
from tactedge.bench.recalibration_drift import (
    DRIFT_CAMPAIGNS,
    DRIFT_CLASSES,
    TWINS,
    drift,
    drift_campaigns,
    drift_materials,
    drift_memory,
    drift_same_day,
    drift_split,
    drift_tables,
    oracle_statistics,
    oracle_true_skin,
    same_day_split,
    second_skin,
)
from tactedge.data import Dataset, save_dataset
from tactedge.data.splits import make_splits
from tactedge.data.synth import synthesize
from tactedge.machine import cpu_label
from tactedge.recalibrate import Options, Shots, memory_of, recalibrate
from tactedge.recalibrate.core import Method
from tactedge.recalibrate.features import Features
from tactedge.runtime import onnx_props
from tactedge.runtime.bundle import Bundle, default_model_path
from tactedge.runtime.metadata import METADATA_KEY

__all__ = [  # the drift figures' names too: tests and drift_estimators read them from here
    "DRIFT_CLASSES", "KS", "design", "drift_materials", "drift_split", "drift_tables",
    "main", "new_materials", "oracle_statistics", "oracle_true_skin", "plot", "same_day_split",
    "tables"]

KS = (1, 2, 4, 5, 8, 16)  # 5: the goal figure
NEW_PER_CLASS = 30  # k ≤ 16 shots, the rest (≥ 14 per material) held out

def _rewritten_graph(parent: bytes, new: bytes) -> bytes:
    """Design (a): the parent's last dense layer rewritten in the graph (needs onnx)."""
    import onnx
    from onnx import numpy_helper


    meta = Bundle.from_bytes(new).metadata
    head = meta.head_model
    assert head is not None and head.kind == "linear"
    model = onnx.load_from_string(parent)
    g = model.graph
    node = next(n for n in g.node if "logits" in n.output)
    if node.op_type != "Gemm":
        raise SystemExit("design (a) is measured on a Gemm last layer only")
    w = head.weight / head.scale  # fold the standardisation into the layer
    b = head.bias - w @ head.mean
    trans_b = any(a.name == "transB" and a.i == 1 for a in node.attribute)
    g.initializer.extend([
        numpy_helper.from_array((w if trans_b else w.T).astype(np.float32), "recal.weight"),
        numpy_helper.from_array(b.astype(np.float32), "recal.bias")])
    node.input[1], node.input[2] = "recal.weight", "recal.bias"
    # Drop what fed the old weights (an fp16 initializer and its Cast, say).
    while True:
        used = {t for n in g.node for t in n.input} | {o.name for o in g.output}
        dead = [n for n in g.node if not any(o in used for o in n.output)]
        if not dead:
            break
        for n in dead:
            g.node.remove(n)
    used = {t for n in g.node for t in n.input}
    for init in [i for i in g.initializer if i.name not in used]:
        g.initializer.remove(init)
    out = next(o for o in g.output if o.name == "logits")
    out.type.tensor_type.shape.dim[1].dim_value = head.num_classes
    data = model.SerializeToString()
    doc = json.loads(onnx_props.read_props(new)[METADATA_KEY])
    doc.pop("head")
    doc.pop("memory", None)
    doc["outputs"]["logits"] = ["N", head.num_classes]
    doc["report"].pop("integrity")
    return onnx_props.with_props(data, {METADATA_KEY: json.dumps(doc)})


def _onnx_cost() -> dict[str, Any]:
    import importlib.util

    spec = importlib.util.find_spec("onnx")
    if spec is None or spec.origin is None:
        return {"installed": False}
    root = Path(spec.origin).parent
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    code = "import time; t=time.perf_counter(); import onnx; print(time.perf_counter()-t)"
    runs = [float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 check=True).stdout) for _ in range(5)]
    code2 = ("import time; t=time.perf_counter(); import tactedge.recalibrate.core; "
             "print(time.perf_counter()-t)")
    ours = [float(subprocess.run([sys.executable, "-c", code2], capture_output=True, text=True,
                                 check=True).stdout) for _ in range(5)]
    deps = {}
    for dep in ("protobuf", "ml_dtypes"):
        s2 = importlib.util.find_spec(dep if dep != "protobuf" else "google.protobuf")
        if s2 is not None and s2.origin is not None:
            r2 = Path(s2.origin).parent
            deps[dep] = round(sum(p.stat().st_size for p in r2.rglob("*") if p.is_file()) / 1e6,
                              1)
    return {"installed": True, "onnx_package_mb": round(size / 1e6, 1), "dependencies_mb": deps,
            "import_onnx_s_median": round(float(np.median(runs)), 3),
            "import_recalibrate_s_median": round(float(np.median(ours)), 3)}


def design(parent: bytes, new: bytes, repeats: int) -> dict[str, Any]:
    meta = Bundle.from_bytes(parent).metadata
    a = _rewritten_graph(parent, new)
    lat = latency({"parent": parent, "b_head_in_metadata": new, "a_graph_rewritten": a},
                   meta.window.length, meta.geometry.taxels, repeats)
    return {"geometry": f"{meta.geometry.rows}x{meta.geometry.cols}",
            "size_bytes": {"parent": len(parent), "b_head_in_metadata": len(new),
                           "a_graph_rewritten": len(a)},
            "latency_batch1": lat}


def _goal(out_dir: Path, parent_path: Path, ds: Any) -> dict[str, Any]:
    """36 × 5 in a fresh interpreter through the CLI; torch / onnx presence reported."""

    idx = np.concatenate([np.flatnonzero(ds.labels == c)[:5] for c in range(36)])
    shots = Dataset(samples=np.asarray(ds.samples[idx]), labels=ds.labels[idx],
                    class_names=ds.class_names, geometry=ds.geometry)
    data = out_dir / "goal_shots.tedata"
    save_dataset(shots, data)
    code = (
        "import sys, time, json, resource\n"
        "t0 = time.perf_counter()\n"
        "from tactedge.cli import main\n"
        f"rc = main(['recalibrate', '--model', {str(parent_path)!r}, '--out', "
        f"{str(out_dir / 'goal.onnx')!r}, '--data', {str(data)!r}, '--force', '--json'])\n"
        "t1 = time.perf_counter()\n"
        "from tactedge.runtime.bundle import Bundle\n"
        f"b = Bundle.load({str(out_dir / 'goal.onnx')!r})\n"
        "print(json.dumps({'rc': rc, 'seconds_to_loadable_bundle': time.perf_counter() - t0,"
        " 'seconds_command': t1 - t0, 'classes': b.metadata.num_classes,"
        " 'cpu_seconds': sum(resource.getrusage(resource.RUSAGE_SELF)[:2]),"
        " 'load_average_1min': __import__('os').getloadavg()[0],"
        " 'torch_imported': 'torch' in sys.modules, 'onnx_imported': 'onnx' in sys.modules}),"
        " file=sys.stderr)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True)
    status: dict[str, Any] = json.loads(proc.stderr.strip().splitlines()[-1])
    rep = json.loads(proc.stdout)
    status.update({"held_out_accuracy": rep["held_out_accuracy"],
                   "held_out_method": rep["held_out_method"], "convergence": rep["convergence"],
                   "regularisation": rep["regularisation"]})
    return status


def new_materials(parent: bytes, base_train: Any, base_test: Any, new: Any,
                  ks: tuple[int, ...]) -> list[dict[str, Any]]:
    names = base_train.class_names
    train_raw = windows(base_train, np.arange(len(base_train.labels)))
    mem_shots = Shots(train_raw, tuple(names[i] for i in base_train.labels), "base train")
    test_raw = windows(base_test, np.arange(len(base_test.labels)))
    test_truth = np.array(names)[base_test.labels]
    rows = []
    features: Features
    method: Method
    for features in ("hidden", "embedding"):
        memory = memory_of(parent, mem_shots, features)
        for k in ks:
            shot_idx = np.concatenate([np.flatnonzero(new.labels == c)[:k]
                                       for c in range(36, 42)])
            held = np.concatenate([np.flatnonzero(new.labels == c)[16:] for c in range(36, 42)])
            shots = Shots(windows(new, shot_idx),
                          tuple(new.class_names[i] for i in new.labels[shot_idx]), f"new k={k}")
            for method in ("logreg", "prototype"):
                t0 = time.perf_counter()
                # accept_worse: this table measures the fit; the comparison with the
                # parent (which may refuse it) is recalibration_days.py's
                r = recalibrate(parent, shots, Options(mode="add", method=method,
                                                       features=features, accept_worse=True),
                                memory=memory)
                dt = time.perf_counter() - t0
                rows.append({
                    "k": k, "features": features, "method": method,
                    "new_accuracy": round(accuracy(r.data, windows(new, held),
                                                    np.array(new.class_names)[new.labels[held]]),
                                          4),
                    "old_accuracy": round(accuracy(r.data, test_raw, test_truth), 4),
                    "seconds": round(dt, 2), "converged": r.report["convergence"]["converged"],
                    "lambda": r.report["regularisation"].get("l2"),
                })
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows



def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for (features, method), style in {("hidden", "logreg"): "o-", ("hidden", "prototype"): "s--",
                                      ("embedding", "logreg"): "o:",
                                      ("embedding", "prototype"): "s:"}.items():
        rows = [r for r in result["new"] if r["features"] == features and r["method"] == method]
        if rows:
            ax1.plot([r["k"] for r in rows], [100 * r["new_accuracy"] for r in rows], style,
                     label=f"new, {method} on {features}")
    base_old = result.get("base_old_accuracy")
    rows = [r for r in result["new"] if r["features"] == "hidden" and r["method"] == "logreg"]
    ax1.plot([r["k"] for r in rows], [100 * r["old_accuracy"] for r in rows], "k^-",
             label="36 old, logreg on hidden")
    if base_old is not None:
        ax1.axhline(100 * base_old, color="k", lw=0.8, ls="--", label="36 old, parent")
    ax1.set_xscale("log", base=2)
    ax1.set_xlabel("shots per new material (k)")
    ax1.set_ylabel("accuracy %")
    ax1.set_title("6 new materials added (head only, numpy)")
    ax1.legend(fontsize=7)
    d = result["drift"]["rows"]
    none = next(r["accuracy"] for r in d if r["k"] == 0)
    for method, style in (("offsets", "o-"), ("offsets+scales", "s-"),
                          ("offsets+scales+head", "^--")):
        rows = [r for r in d if r["method"] == method]
        ax2.plot([r["k"] for r in rows], [100 * r["accuracy"] for r in rows], style,
                 label=f"{method}, later days")
    sd = result.get("drift_same_day", {})
    same = sd.get("rows", [])
    if same:
        p0 = 100 * sd["references"]["parent"]
        ax2.plot([r["k"] for r in same], [100 * r["same_day"] for r in same], "D-",
                 label=f"offsets+scales, same day (set seed {sd['seed']}, 4 days; "
                       f"parent {p0:.0f} %)")
    ax2.axhline(100 * none, color="r", lw=0.8, ls="--",
                label="later days: second skin, parent as is")
    paired = result["drift"]["references"].get("original_skin_same_touches")
    if paired is not None:
        ax2.axhline(100 * paired, color="g", lw=0.8, ls=":",
                    label="later days: original skin, same touches")
    if base_old is not None:
        ax2.axhline(100 * base_old, color="k", lw=0.8, ls="--", label="original skin (test split)")
        ax2.axhline(50 * (base_old + none), color="k", lw=0.6, ls="-.",
                    label="later days: half the loss recovered (goal)")
    ax2.set_xscale("log", base=2)
    ax2.set_xlabel(f"windows per material ({DRIFT_CLASSES} materials recorded)")
    ax2.set_ylabel("accuracy %")
    ax2.set_title("drift: a second skin, normalizer refit")
    ax2.legend(fontsize=6)
    fig.tight_layout()

    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)


def _design_of(path: Path, repeats: int) -> dict[str, Any]:
    """:func:`design` on the bundle at ``path``, its new head fitted on random shots (what
    is measured is the size and the latency, not the fit)."""
    pdata = path.read_bytes()
    pm = Bundle.from_bytes(pdata).metadata
    rng = np.random.default_rng(0)
    raw = rng.integers(30, 200, (4 * pm.num_classes, pm.window.length,
                                 pm.geometry.taxels)).astype(np.uint8)
    labs = tuple(pm.class_names[i % pm.num_classes] for i in range(len(raw)))
    fresh = recalibrate(pdata, Shots(raw, labs), Options(
        mode="fresh", method="logreg", accept_worse=True)).data
    row = design(pdata, fresh, repeats)
    print(json.dumps(row), file=sys.stderr, flush=True)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tactedge.bench.recalibration")
    ap.add_argument("--parts", default="goal,design,new,drift")
    ap.add_argument("--geometry-bundle", default=None, help="another grid's int8 bundle")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--json", default=None, help="write the figures here")
    ap.add_argument("--plot", default=None, help="write the PNG here")
    ap.add_argument("--ks", default=",".join(map(str, KS)))
    ap.add_argument("--drift-campaigns", default=",".join(map(str, DRIFT_CAMPAIGNS)),
                    help="seeds of the second skin's recording campaigns for the goal figure")
    ap.add_argument("--tables", default=None, metavar="RESULT.json",
                    help="only print the page's tables from an earlier --json result")
    args = ap.parse_args(argv)
    if args.tables:
        print(tables(json.loads(Path(args.tables).read_text())))
        return 0
    parts = set(args.parts.split(","))
    ks = tuple(int(k) for k in args.ks.split(","))
    parent_path = default_model_path()
    parent = parent_path.read_bytes()
    result: dict[str, Any] = {"cpu": f"{cpu_label()} ({os.cpu_count()} cores)", "ks": list(ks)}
    base = synthesize(36, 100, seed=0)  # the shipped model's corpus (its provenance)
    sp = make_splits(base.labels, "full", seed=0)
    base_train, base_test = subset(base, sp.train), subset(base, sp.test)
    result["base_old_accuracy"] = round(accuracy(
        parent, windows(base_test, np.arange(len(base_test.labels))),
        np.array(base.class_names)[base_test.labels]), 4)
    with tempfile.TemporaryDirectory() as tmp:
        if "goal" in parts:
            result["goal"] = _goal(Path(tmp), parent_path, base_train)
            print(json.dumps(result["goal"]), file=sys.stderr, flush=True)
        if "design" in parts:
            result["onnx_cost"] = _onnx_cost()
            result["design"] = [_design_of(path, args.repeats) for path in [
                parent_path, *([Path(args.geometry_bundle)] if args.geometry_bundle else [])]]
    if "new" in parts:
        new = synthesize(42, NEW_PER_CLASS, seed=1)
        result["new"] = new_materials(parent, base_train, base_test, new, ks)
    if "drift" in parts:
        memory = drift_memory(parent, base_train)
        result["drift"] = drift(parent, base_train, second_skin(), ks, memory, twins={
            name: second_skin(skin=0, day_changes=dc) for name, dc in TWINS.items()},
            tracked=second_skin(day_changes=("gain", "hardness", "force")))
        result["drift_same_day"] = drift_same_day(parent, base_train, ks, memory)
        seeds = tuple(int(v) for v in args.drift_campaigns.split(",") if v)
        result["drift_campaigns"] = drift_campaigns(parent, base_train, seeds, memory)
    text = json.dumps(result, indent=1)
    if args.json:
        atomic_write_text(args.json, text)
    print(text)
    if args.plot and "new" in result and "drift" in result:
        plot(result, Path(args.plot))
    return 0


def tables(result: dict[str, Any]) -> str:
    """The page's tables, from a result JSON (``--tables result.json``)."""
    out = []
    if "new" in result:
        out.append("| k | head | features | new 6 % | old 36 % | Δ old pp | fit + write s |")
        out.append("|---|---|---|---|---|---|---|")
        base = result.get("base_old_accuracy")
        for r in result["new"]:
            d = "" if base is None else f"{100 * (r['old_accuracy'] - base):+.1f}"
            out.append(f"| {r['k']} | {r['method']} | {r['features']} | "
                       f"{100 * r['new_accuracy']:.1f} | {100 * r['old_accuracy']:.1f} | {d} | "
                       f"{r['seconds']:.1f} |")
    if "drift" in result:
        out.extend(["", *drift_tables(result)])
    return "\n".join(out)


if __name__ == "__main__":
    raise SystemExit(main())
