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
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.machine import cpu_label
from tactedge.recalibrate.core import Method
from tactedge.recalibrate.features import Features

KS = (1, 2, 4, 5, 8, 16)  # 5: the goal figure
GOAL_K = 5
NEW_PER_CLASS = 30  # k ≤ 16 shots, the rest (≥ 14 per material) held out
# Drift: k windows of each of DRIFT_CLASSES known materials recorded on the second skin.
DRIFT_CLASSES = 9
DRIFT_SEED, DRIFT_PER_CLASS = 2, 30  # days 0, 1, 2 (10 sweeps each); the goal's set
DRIFT_HELD_FROM = 16  # sweeps 16-29 of every class held out: days 1 and 2
DRIFT_CAMPAIGNS = (2, 5, 6)  # the goal figure on other campaigns of the same second skin
SAME_DAY_SEED, SAME_DAY_PER_CLASS = 4, 40  # 4 days × 10 sweeps
SAME_DAY_HELD_FROM = 5  # sweeps 5-9 of every class and day held out


def _windows(ds: Any, idx: npt.NDArray[np.int64]) -> npt.NDArray[Any]:
    s = np.asarray(ds.samples[idx])
    return s.reshape(s.shape[0], s.shape[1], -1)


def _accuracy(data: bytes, raw: npt.NDArray[Any], truth: npt.NDArray[Any]) -> float:
    from tactedge.runtime.bundle import Bundle
    from tactedge.runtime.classifier import Classifier

    clf = Classifier(Bundle.from_bytes(data))
    logits, _ = clf.predict(raw)
    return float((np.array(clf.class_names)[logits.argmax(1)] == truth).mean())


def _latency(datas: dict[str, bytes], length: int, taxels: int, repeats: int
             ) -> dict[str, dict[str, float]]:
    """Batch-1, 1-thread latency of each bundle's full Bundle.run, interleaved round-robin."""
    from tactedge.runtime.bundle import Bundle

    bundles = {k: Bundle.from_bytes(v) for k, v in datas.items()}
    x = np.random.default_rng(0).normal(0, 1, (1, 1, length, taxels)).astype(np.float32)
    times: dict[str, list[float]] = {k: [] for k in bundles}
    for b in bundles.values():
        b.run(x)
    for _ in range(repeats):
        for k, b in bundles.items():
            t0 = time.perf_counter()
            b.run(x)
            times[k].append((time.perf_counter() - t0) * 1e3)
    return {k: {"p50_ms": round(float(np.median(v)), 3),
                "p90_ms": round(float(np.percentile(v, 90)), 3)} for k, v in times.items()}


def _rewritten_graph(parent: bytes, new: bytes) -> bytes:
    """Design (a): the parent's last dense layer rewritten in the graph (needs onnx)."""
    import onnx
    from onnx import numpy_helper

    from tactedge.runtime import onnx_props
    from tactedge.runtime.bundle import Bundle
    from tactedge.runtime.metadata import METADATA_KEY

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
    from tactedge.runtime.bundle import Bundle

    meta = Bundle.from_bytes(parent).metadata
    a = _rewritten_graph(parent, new)
    lat = _latency({"parent": parent, "b_head_in_metadata": new, "a_graph_rewritten": a},
                   meta.window.length, meta.geometry.taxels, repeats)
    return {"geometry": f"{meta.geometry.rows}x{meta.geometry.cols}",
            "size_bytes": {"parent": len(parent), "b_head_in_metadata": len(new),
                           "a_graph_rewritten": len(a)},
            "latency_batch1": lat}


def _goal(out_dir: Path, parent_path: Path, ds: Any) -> dict[str, Any]:
    """36 × 5 in a fresh interpreter through the CLI; torch / onnx presence reported."""
    from tactedge.data import Dataset, save_dataset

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
    from tactedge.recalibrate import Options, Shots, memory_of, recalibrate

    names = base_train.class_names
    train_raw = _windows(base_train, np.arange(len(base_train.labels)))
    mem_shots = Shots(train_raw, tuple(names[i] for i in base_train.labels), "base train")
    test_raw = _windows(base_test, np.arange(len(base_test.labels)))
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
            shots = Shots(_windows(new, shot_idx),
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
                    "new_accuracy": round(_accuracy(r.data, _windows(new, held),
                                                    np.array(new.class_names)[new.labels[held]]),
                                          4),
                    "old_accuracy": round(_accuracy(r.data, test_raw, test_truth), 4),
                    "seconds": round(dt, 2), "converged": r.report["convergence"]["converged"],
                    "lambda": r.report["regularisation"].get("l2"),
                })
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def drift_materials() -> npt.NDArray[np.int64]:
    """The :data:`DRIFT_CLASSES` known materials a drift recording covers (fixed draw)."""
    return np.random.default_rng(0).choice(36, DRIFT_CLASSES, replace=False).astype(np.int64)


def drift_split(labels: npt.NDArray[Any], k: int, held_from: int = DRIFT_HELD_FROM
                ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``(shots, held)`` indices into a second-skin set: the first ``k`` sweeps of each
    drift material are the recording, sweeps ``held_from..`` of every class are held out
    (in :func:`second_skin`'s set, the recording is day 0, the held-out windows days 1-2)."""
    if not 1 <= k <= held_from:
        raise ValueError(f"k must be in 1..{held_from}, got {k}")
    shots = np.concatenate([np.flatnonzero(labels == c)[:k] for c in drift_materials()])
    held = np.concatenate([np.flatnonzero(labels == c)[held_from:] for c in np.unique(labels)])
    return shots.astype(np.int64), held.astype(np.int64)


def same_day_split(labels: npt.NDArray[Any], days: npt.NDArray[Any], day: int, k: int,
                   held_from: int = SAME_DAY_HELD_FROM
                   ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``(shots, held_same_day, held_other_days)``: the recording is the first ``k`` sweeps
    of each drift material on ``day``; held out are the sweeps ``held_from..`` of every
    class within each day, split into that day and the other days."""
    if not 1 <= k <= held_from:
        raise ValueError(f"k must be in 1..{held_from}, got {k}")
    pos = np.zeros(len(labels), np.int64)  # position of each sweep within its class and day
    for c in np.unique(labels):
        for d in np.unique(days):
            i = np.flatnonzero((labels == c) & (days == d))
            pos[i] = np.arange(i.size)
    shots = np.concatenate([np.flatnonzero((labels == c) & (days == day) & (pos < k))
                            for c in drift_materials()])
    held = pos >= held_from
    return (shots.astype(np.int64), np.flatnonzero(held & (days == day)).astype(np.int64),
            np.flatnonzero(held & (days != day)).astype(np.int64))


def second_skin(seed: int = DRIFT_SEED, per_class: int = DRIFT_PER_CLASS, skin: int = 1,
                day_changes: tuple[str, ...] | None = None) -> Any:
    """The drift benchmark's recording campaign on skin ``skin`` (``skin=0``: the same
    touches on the original skin, the paired reference; ``day_changes``: fewer of the
    synthetic days' changes, the same touches otherwise)."""
    from tactedge.data.synth import DAY_CHANGES, synthesize

    return synthesize(36, per_class, seed=seed, skin=skin,
                      day_changes=DAY_CHANGES if day_changes is None else day_changes)


# The paired references of the later-days set: its touches on the original skin, with all,
# all but the per-taxel offsets, or none of the days' changes.
TWINS: dict[str, tuple[str, ...] | None] = {
    "original_skin_same_touches": None,
    "original_skin_same_touches_no_day_offsets": ("gain", "hardness", "force"),
    "original_skin_same_touches_no_day_changes": (),
}


def drift_memory(parent: bytes, base_train: Any) -> Any:
    """The class memory (hidden layer, with taxel levels) of the base's training split."""
    from tactedge.recalibrate import Shots, memory_of

    names = base_train.class_names
    return memory_of(parent, Shots(_windows(base_train, np.arange(len(base_train.labels))),
                                   tuple(names[i] for i in base_train.labels), "base train"),
                     "hidden")


def drift_refit(parent: bytes, skin: Any, idx: npt.NDArray[np.int64], memory: Any,
                refit: str = "offsets+scales") -> Any:
    """The robot-side drift recalibration on the windows ``idx`` of ``skin``: what
    ``tactedge recalibrate --drift offsets|auto [--drift-only]`` does (a ``Result``)."""
    from tactedge.recalibrate import Options, Shots, recalibrate

    # As this page's drift tables measured it: the recording's day fitted exactly, and
    # measured even where the comparison with the parent would refuse it.
    opts = replace({"offsets": Options(mode="replace", drift="offsets", fit_head=False),
                    "offsets+scales": Options(mode="replace", drift="auto", fit_head=False),
                    "offsets+scales+head": Options(mode="replace", drift="auto")}[refit],
                   drift_today=True, accept_worse=True)
    names = skin.class_names
    shots = Shots(_windows(skin, idx), tuple(names[i] for i in skin.labels[idx]),
                  f"second skin, {len(idx)} windows")
    return recalibrate(parent, shots, opts, memory=memory)


def _accuracy_under(parent: bytes, normalization: dict[str, Any], raw: npt.NDArray[Any],
                    truth: npt.NDArray[Any]) -> float:
    """The parent's graph under another normalizer (the oracles: no bundle written)."""
    from tactedge.preprocess import Normalizer
    from tactedge.runtime.bundle import Bundle

    b = Bundle.from_bytes(parent)
    x = Normalizer.from_dict(normalization)(raw)
    logits = np.concatenate([b.run(np.ascontiguousarray(x[i:i + 128])[:, None])[0]
                             for i in range(0, len(x), 128)])
    return float((np.array(b.metadata.class_names)[logits.argmax(1)] == truth).mean())


def _with(normalization: dict[str, Any], offset: Any, scale: Any) -> dict[str, Any]:
    out = dict(normalization)
    out["offset"] = [float(v) for v in offset]
    out["scale"] = [float(v) for v in scale]
    return out


def oracle_true_skin(normalization: dict[str, Any], taxels: int, skin: int = 1
                     ) -> dict[str, Any]:
    """The normalizer that maps skin ``skin`` exactly onto the original skin, from the
    synthetic skins' true per-taxel gains and offsets (not available on a robot)."""
    from tactedge.data.synth import skin_gain_offset

    g0, o0 = skin_gain_offset(taxels, 0)
    g1, o1 = skin_gain_offset(taxels, skin)
    off, sc = np.asarray(normalization["offset"]), np.asarray(normalization["scale"])
    r = g1 / g0
    return _with(normalization, o1 - r * (o0 - off), sc * r)


def oracle_statistics(normalization: dict[str, Any], train_raw: npt.NDArray[Any],
                      raw: npt.NDArray[Any]) -> dict[str, Any]:
    """The normalizer under which ``raw`` (every class, evenly) has the training windows'
    per-taxel mean level and within-window spread: the most a per-taxel affine refit can
    take from that data; an oracle (it needs a recording of all classes)."""
    off, sc = np.asarray(normalization["offset"]), np.asarray(normalization["scale"])

    def stats(a: npt.NDArray[Any]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        f = a.astype(np.float64)
        return f.mean(axis=(0, 1)), f.std(axis=1).mean(axis=0)

    tm, ts = stats(train_raw)
    rm, rs = stats(raw)
    ratio = rs / ts
    return _with(normalization, rm - ratio * (tm - off), sc * ratio)


def drift(parent: bytes, base_train: Any, skin: Any, ks: tuple[int, ...],
          memory: Any = None, twins: dict[str, Any] | None = None,
          tracked: Any = None) -> dict[str, Any]:
    """Later days: the recording on day 0 of the second skin, the held-out windows days
    1-2. The k table, and the references and oracles it is read against; ``tracked``:
    the same campaign without the days' per-taxel offset changes (what a runtime that
    followed each taxel's no-contact baseline exactly would see)."""
    from tactedge.runtime.bundle import Bundle

    names = np.array(base_train.class_names)
    memory = memory if memory is not None else drift_memory(parent, base_train)
    _, held = drift_split(skin.labels, 1)
    truth = names[skin.labels[held]]
    held_raw = _windows(skin, held)
    norm = Bundle.from_bytes(parent).metadata.normalization
    train_raw = _windows(base_train, np.arange(len(base_train.labels)))
    day0 = np.flatnonzero(np.asarray(skin.provenance["day"]) == 0)
    refs: dict[str, Any] = {
        "parent": round(_accuracy(parent, held_raw, truth), 4),
        "oracle_true_skin": round(_accuracy_under(
            parent, oracle_true_skin(norm, held_raw.shape[2]), held_raw, truth), 4),
        "oracle_recording_day_statistics": round(_accuracy_under(
            parent, oracle_statistics(norm, train_raw, _windows(skin, day0)), held_raw,
            truth), 4),
        "recording_day_windows": int(day0.size),
    }
    for name, twin in (twins or {}).items():
        refs[name] = round(_accuracy(parent, _windows(twin, held), truth), 4)
    if tracked is not None:
        idx, _ = drift_split(tracked.labels, GOAL_K)
        r = drift_refit(parent, tracked, idx, memory, "offsets+scales")
        refs["oracle_k5_refit_with_baseline_tracking"] = round(
            _accuracy(r.data, _windows(tracked, held), truth), 4)
    print(json.dumps(refs), file=sys.stderr, flush=True)
    rows: list[dict[str, Any]] = [{"k": 0, "method": "none (parent)",
                                   "accuracy": refs["parent"]}]
    for k in ks:
        idx, _ = drift_split(skin.labels, k)
        for label in ("offsets", "offsets+scales", "offsets+scales+head"):
            t0 = time.perf_counter()
            r = drift_refit(parent, skin, idx, memory, label)
            rows.append({"k": k, "windows": len(idx),
                         "seconds_of_touch": round(len(idx) * 1000 / 750.0, 1),
                         "method": label, "accuracy": round(_accuracy(r.data, held_raw, truth), 4),
                         "seconds": round(time.perf_counter() - t0, 2)})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
        if k == GOAL_K:
            shift = _hidden_shift_analysis(parent, skin, idx, memory, held_raw, truth)
            if shift is not None:
                refs["hidden_layer_recentred_k5"] = shift
    return {"references": refs, "rows": rows}


def _hidden_shift_analysis(parent: bytes, skin: Any, idx: npt.NDArray[np.int64], memory: Any,
                           held_raw: npt.NDArray[Any], truth: npt.NDArray[Any]
                           ) -> dict[str, float] | None:
    """Feature-level alignment, measured (needs the onnx package to read the last layer):
    after the normalizer refit, the hidden layer re-centred by the recording's mean offset
    from the memory's class means, ``h − δ``, fed to the trained last layer."""
    try:
        import onnx
        from onnx import numpy_helper
    except ImportError:
        return None
    from tactedge.preprocess import Normalizer
    from tactedge.recalibrate.features import FeatureGraph
    from tactedge.runtime import onnx_props
    from tactedge.runtime.bundle import Bundle

    g = onnx.load_from_string(parent).graph
    inits = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    node = next(n for n in g.node if "logits" in n.output)
    wname = node.input[1]
    if wname not in inits:  # a Cast of a float16 initializer
        wname = next(n for n in g.node if wname in n.output).input[0]
    w = inits[wname].astype(np.float64)
    w = w if any(a.name == "transB" and a.i == 1 for a in node.attribute) else w.T
    b = inits[node.input[2]].astype(np.float64)
    r = drift_refit(parent, skin, idx, memory, "offsets+scales")
    pm = Bundle.from_bytes(parent).metadata
    graph = FeatureGraph.of(parent, pm, "hidden")
    assert graph.tensor == onnx_props.last_layer_input(parent)
    norm = Normalizer.from_dict(r.metadata.normalization)
    h_shots = graph(norm(_windows(skin, idx)))
    mu = np.asarray(memory.mean, np.float64)
    names = list(memory.class_names)
    delta = (h_shots - mu[[names.index(skin.class_names[i]) for i in skin.labels[idx]]]).mean(0)
    h = graph(norm(held_raw))
    cls = np.array(pm.class_names)
    return {"without": float((cls[(h @ w.T + b).argmax(1)] == truth).mean()),
            "recentred": float((cls[((h - delta) @ w.T + b).argmax(1)] == truth).mean())}


def drift_same_day(parent: bytes, base_train: Any, ks: tuple[int, ...], memory: Any
                   ) -> dict[str, Any]:
    """The recording and the held-out windows on the same day (4 days, each in turn)."""
    from tactedge.runtime.bundle import Bundle

    skin = second_skin(SAME_DAY_SEED, SAME_DAY_PER_CLASS)
    twin = second_skin(SAME_DAY_SEED, SAME_DAY_PER_CLASS, skin=0)
    names = np.array(base_train.class_names)
    days = np.asarray(skin.provenance["day"])
    norm = Bundle.from_bytes(parent).metadata.normalization
    train_raw = _windows(base_train, np.arange(len(base_train.labels)))
    all_held = np.sort(np.concatenate([same_day_split(skin.labels, days, int(d), 1)[1]
                                       for d in np.unique(days)]))
    truth = names[skin.labels[all_held]]
    refs: dict[str, Any] = {
        "parent": round(_accuracy(parent, _windows(skin, all_held), truth), 4),
        "original_skin_same_touches": round(_accuracy(parent, _windows(twin, all_held), truth),
                                            4),
    }
    oracle = []
    for d in np.unique(days):
        _, hs, _ = same_day_split(skin.labels, days, int(d), 1)
        rec = np.flatnonzero((days == d) & ~np.isin(np.arange(len(days)), hs))
        oracle.append(_accuracy_under(parent, oracle_statistics(norm, train_raw,
                                                                _windows(skin, rec)),
                                      _windows(skin, hs), names[skin.labels[hs]]))
    refs["oracle_day_statistics"] = round(float(np.mean(oracle)), 4)
    print(json.dumps(refs), file=sys.stderr, flush=True)
    rows = []
    for k in [k for k in ks if k <= SAME_DAY_HELD_FROM]:
        same, other = [], []
        t0 = time.perf_counter()
        for d in np.unique(days):
            idx, hs, ho = same_day_split(skin.labels, days, int(d), k)
            r = drift_refit(parent, skin, idx, memory, "offsets+scales")
            same.append(_accuracy(r.data, _windows(skin, hs), names[skin.labels[hs]]))
            other.append(_accuracy(r.data, _windows(skin, ho), names[skin.labels[ho]]))
        rows.append({"k": k, "windows": k * DRIFT_CLASSES,
                     "seconds_of_touch": round(k * DRIFT_CLASSES * 1000 / 750.0, 1),
                     "method": "offsets+scales", "same_day": round(float(np.mean(same)), 4),
                     "other_days": round(float(np.mean(other)), 4),
                     "same_day_by_day": [round(a, 4) for a in same],
                     "seconds_per_refit": round((time.perf_counter() - t0) / len(same), 2)})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return {"seed": SAME_DAY_SEED, "per_class": SAME_DAY_PER_CLASS, "references": refs,
            "rows": rows}


def drift_campaigns(parent: bytes, base_train: Any, seeds: tuple[int, ...], memory: Any
                    ) -> list[dict[str, Any]]:
    """The goal's figure (k = 5, later days) on other recording campaigns of the second skin."""
    names = np.array(base_train.class_names)
    out = []
    for seed in seeds:
        skin, twin = second_skin(seed), second_skin(seed, skin=0)
        idx, held = drift_split(skin.labels, GOAL_K)
        truth = names[skin.labels[held]]
        r = drift_refit(parent, skin, idx, memory, "offsets+scales")
        out.append({"seed": seed,
                    "parent": round(_accuracy(parent, _windows(skin, held), truth), 4),
                    "original_skin_same_touches": round(
                        _accuracy(parent, _windows(twin, held), truth), 4),
                    "offsets+scales": round(_accuracy(r.data, _windows(skin, held), truth), 4)})
        print(json.dumps(out[-1]), file=sys.stderr, flush=True)
    return out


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
    from tactedge._atomic import atomic_file

    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)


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
    from tactedge.data.splits import make_splits
    from tactedge.data.synth import synthesize
    from tactedge.recalibrate import Options, Shots, recalibrate
    from tactedge.runtime.bundle import default_model_path

    parts = set(args.parts.split(","))
    ks = tuple(int(k) for k in args.ks.split(","))
    parent_path = default_model_path()
    parent = parent_path.read_bytes()
    result: dict[str, Any] = {"cpu": f"{cpu_label()} ({os.cpu_count()} cores)", "ks": list(ks)}
    base = synthesize(36, 100, seed=0)  # the shipped model's corpus (its provenance)
    sp = make_splits(base.labels, "full", seed=0)
    base_train, base_test = _subset(base, sp.train), _subset(base, sp.test)
    result["base_old_accuracy"] = round(_accuracy(
        parent, _windows(base_test, np.arange(len(base_test.labels))),
        np.array(base.class_names)[base_test.labels]), 4)
    with tempfile.TemporaryDirectory() as tmp:
        if "goal" in parts:
            result["goal"] = _goal(Path(tmp), parent_path, base_train)
            print(json.dumps(result["goal"]), file=sys.stderr, flush=True)
        if "design" in parts:
            result["onnx_cost"] = _onnx_cost()
            result["design"] = []
            for path in [parent_path, *([Path(args.geometry_bundle)]
                                        if args.geometry_bundle else [])]:
                pdata = path.read_bytes()
                from tactedge.runtime.bundle import Bundle

                pm = Bundle.from_bytes(pdata).metadata
                rng = np.random.default_rng(0)
                raw = rng.integers(30, 200, (4 * pm.num_classes, pm.window.length,
                                             pm.geometry.taxels)).astype(np.uint8)
                labs = tuple(pm.class_names[i % pm.num_classes] for i in range(len(raw)))
                fresh = recalibrate(pdata, Shots(raw, labs), Options(  # random shots: the
                    mode="fresh", method="logreg", accept_worse=True)).data  # size, not the fit
                result["design"].append(design(pdata, fresh, args.repeats))
                print(json.dumps(result["design"][-1]), file=sys.stderr, flush=True)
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
        from tactedge._atomic import atomic_write_text

        atomic_write_text(args.json, text)
    print(text)
    if args.plot and "new" in result and "drift" in result:
        plot(result, Path(args.plot))
    return 0


def _subset(ds: Any, idx: npt.NDArray[np.int64]) -> Any:
    from tactedge.data import Dataset

    return Dataset(samples=np.asarray(ds.samples[idx]), labels=ds.labels[idx],
                   class_names=ds.class_names, geometry=ds.geometry)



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


def _share(acc: float, none: float, ref: float | None) -> str:
    """The share of the loss ``ref − none`` that ``acc`` recovers."""
    if ref is None or ref == none:
        return ""
    return f"{(acc - none) / (ref - none):.0%}"


def drift_tables(result: dict[str, Any]) -> list[str]:
    """The page's drift tables: references, later days by k, same day by k, campaigns."""
    base = result.get("base_old_accuracy")
    d = result["drift"]
    refs = d["references"]
    none = refs["parent"]
    paired = refs.get("original_skin_same_touches")
    out = ["| second skin, later days (set seed 2) | accuracy % | share of the loss, "
           "against the original skin's test split | against the original skin, same touches |",
           "|---|---|---|---|"]
    lines = [("original skin, the training campaign's test split", base),
             ("original skin, the same touches", paired),
             ("original skin, the same touches without the days' per-taxel offsets",
              refs.get("original_skin_same_touches_no_day_offsets")),
             ("original skin, the same touches without any day-to-day change",
              refs.get("original_skin_same_touches_no_day_changes")),
             ("second skin, the parent as is", none),
             ("oracle: the true per-taxel gains and offsets", refs.get("oracle_true_skin")),
             (f"oracle: the whole recording day's per-taxel statistics "
              f"({refs.get('recording_day_windows')} windows, all 36 classes)",
              refs.get("oracle_recording_day_statistics")),
             ("oracle: the k = 5 refit, and each later day's per-taxel offset change followed "
              "exactly (the same touches without the days' offset changes)",
              refs.get("oracle_k5_refit_with_baseline_tracking"))]
    shift = refs.get("hidden_layer_recentred_k5")
    if shift:
        lines += [("k = 5 offsets+scales, the trained last layer in numpy", shift["without"]),
                  ("… and the hidden layer re-centred on the memory", shift["recentred"])]
    for name, acc in lines:
        if acc is not None:
            out.append(f"| {name} | {100 * acc:.1f} | {_share(acc, none, base)} | "
                       f"{_share(acc, none, paired)} |")
    out += ["", "| windows per material (9 recorded) | touch s | refit | accuracy % | share "
            "(test split) | share (same touches) | s |", "|---|---|---|---|---|---|---|"]
    for r in d["rows"]:
        if r["k"] == 0:
            continue
        out.append(f"| {r['k']} | {r['seconds_of_touch']} | {r['method']} | "
                   f"{100 * r['accuracy']:.1f} | {_share(r['accuracy'], none, base)} | "
                   f"{_share(r['accuracy'], none, paired)} | {r['seconds']:.1f} |")
    same = result.get("drift_same_day")
    if same:
        sr = same["references"]
        out += ["", f"| same day (set seed {same['seed']}, 4 days) | touch s | same day % | "
                "share (test split) | share (same touches) | other days % | "
                "share (test split) |", "|---|---|---|---|---|---|---|",
                f"| parent as is | 0 | {100 * sr['parent']:.1f} | | | | |",
                f"| original skin, same touches | | {100 * sr['original_skin_same_touches']:.1f}"
                " | | | | |",
                f"| oracle: the day's per-taxel statistics (180 windows, 36 classes) | | "
                f"{100 * sr['oracle_day_statistics']:.1f} | "
                f"{_share(sr['oracle_day_statistics'], sr['parent'], base)} | | | |"]
        for r in same["rows"]:
            out.append(f"| k = {r['k']} | {r['seconds_of_touch']} | {100 * r['same_day']:.1f} | "
                       f"{_share(r['same_day'], sr['parent'], base)} | "
                       f"{_share(r['same_day'], sr['parent'], sr['original_skin_same_touches'])}"
                       f" | {100 * r['other_days']:.1f} | "
                       f"{_share(r['other_days'], sr['parent'], base)} |")
    camp = result.get("drift_campaigns")
    if camp:
        out += ["", "| campaign (seed) | parent % | original skin, same touches % | "
                "k = 5 offsets+scales % | share (test split) | share (same touches) |",
                "|---|---|---|---|---|---|"]
        for c in camp:
            a = c["offsets+scales"]
            out.append(f"| {c['seed']} | {100 * c['parent']:.1f} | "
                       f"{100 * c['original_skin_same_touches']:.1f} | {100 * a:.1f} | "
                       f"{_share(a, c['parent'], base)} | "
                       f"{_share(a, c['parent'], c['original_skin_same_touches'])} |")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
