"""The drift figures of the recalibration benchmark: a second skin, the normalizer refit.

A second synthetic skin (``synthesize(skin=1)``), k windows of each of 9 known
materials recorded on its first day: accuracy on its later days restored by the
normalizer refit with and without a new head, read against the parent as is, the
oracles (the true skin's normalizer; the recording day's statistics) and twins of the
campaign; the same on the recording day itself, and on other campaigns of the same
skin. ``drift_tables`` prints the page's tables.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.bench.bundle_scores import accuracy, accuracy_under, windows
from tactedge.data.synth import DAY_CHANGES, skin_gain_offset, synthesize
from tactedge.preprocess import Normalizer
from tactedge.recalibrate import Options, Shots, memory_of, recalibrate
from tactedge.recalibrate.features import FeatureGraph
from tactedge.runtime import onnx_props
from tactedge.runtime.bundle import Bundle

__all__ = ["DRIFT_CAMPAIGNS", "DRIFT_CLASSES", "GOAL_K", "TWINS", "drift", "drift_campaigns",
           "drift_materials", "drift_memory", "drift_refit", "drift_same_day", "drift_split",
           "drift_tables", "oracle_statistics", "oracle_true_skin", "same_day_split",
           "second_skin"]

GOAL_K = 5
# Drift: k windows of each of DRIFT_CLASSES known materials recorded on the second skin.
DRIFT_CLASSES = 9
DRIFT_SEED, DRIFT_PER_CLASS = 2, 30  # days 0, 1, 2 (10 sweeps each); the goal's set
DRIFT_HELD_FROM = 16  # sweeps 16-29 of every class held out: days 1 and 2
DRIFT_CAMPAIGNS = (2, 5, 6)  # the goal figure on other campaigns of the same second skin
SAME_DAY_SEED, SAME_DAY_PER_CLASS = 4, 40  # 4 days × 10 sweeps
SAME_DAY_HELD_FROM = 5  # sweeps 5-9 of every class and day held out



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

    names = base_train.class_names
    return memory_of(parent, Shots(windows(base_train, np.arange(len(base_train.labels))),
                                   tuple(names[i] for i in base_train.labels), "base train"),
                     "hidden")


def drift_refit(parent: bytes, skin: Any, idx: npt.NDArray[np.int64], memory: Any,
                refit: str = "offsets+scales") -> Any:
    """The robot-side drift recalibration on the windows ``idx`` of ``skin``: what
    ``tactedge recalibrate --drift offsets|auto [--drift-only]`` does (a ``Result``)."""

    # As this page's drift tables measured it: the recording's day fitted exactly, and
    # measured even where the comparison with the parent would refuse it.
    opts = replace({"offsets": Options(mode="replace", drift="offsets", fit_head=False),
                    "offsets+scales": Options(mode="replace", drift="auto", fit_head=False),
                    "offsets+scales+head": Options(mode="replace", drift="auto")}[refit],
                   drift_today=True, accept_worse=True)
    names = skin.class_names
    shots = Shots(windows(skin, idx), tuple(names[i] for i in skin.labels[idx]),
                  f"second skin, {len(idx)} windows")
    return recalibrate(parent, shots, opts, memory=memory)



def _with(normalization: dict[str, Any], offset: Any, scale: Any) -> dict[str, Any]:
    out = dict(normalization)
    out["offset"] = [float(v) for v in offset]
    out["scale"] = [float(v) for v in scale]
    return out


def oracle_true_skin(normalization: dict[str, Any], taxels: int, skin: int = 1
                     ) -> dict[str, Any]:
    """The normalizer that maps skin ``skin`` exactly onto the original skin, from the
    synthetic skins' true per-taxel gains and offsets (not available on a robot)."""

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

    names = np.array(base_train.class_names)
    memory = memory if memory is not None else drift_memory(parent, base_train)
    _, held = drift_split(skin.labels, 1)
    truth = names[skin.labels[held]]
    held_raw = windows(skin, held)
    norm = Bundle.from_bytes(parent).metadata.normalization
    train_raw = windows(base_train, np.arange(len(base_train.labels)))
    day0 = np.flatnonzero(np.asarray(skin.provenance["day"]) == 0)
    refs: dict[str, Any] = {
        "parent": round(accuracy(parent, held_raw, truth), 4),
        "oracle_true_skin": round(accuracy_under(
            parent, oracle_true_skin(norm, held_raw.shape[2]), held_raw, truth), 4),
        "oracle_recording_day_statistics": round(accuracy_under(
            parent, oracle_statistics(norm, train_raw, windows(skin, day0)), held_raw,
            truth), 4),
        "recording_day_windows": int(day0.size),
    }
    for name, twin in (twins or {}).items():
        refs[name] = round(accuracy(parent, windows(twin, held), truth), 4)
    if tracked is not None:
        idx, _ = drift_split(tracked.labels, GOAL_K)
        r = drift_refit(parent, tracked, idx, memory, "offsets+scales")
        refs["oracle_k5_refit_with_baseline_tracking"] = round(
            accuracy(r.data, windows(tracked, held), truth), 4)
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
                         "method": label, "accuracy": round(accuracy(r.data, held_raw, truth), 4),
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
    h_shots = graph(norm(windows(skin, idx)))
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

    skin = second_skin(SAME_DAY_SEED, SAME_DAY_PER_CLASS)
    twin = second_skin(SAME_DAY_SEED, SAME_DAY_PER_CLASS, skin=0)
    names = np.array(base_train.class_names)
    days = np.asarray(skin.provenance["day"])
    norm = Bundle.from_bytes(parent).metadata.normalization
    train_raw = windows(base_train, np.arange(len(base_train.labels)))
    all_held = np.sort(np.concatenate([same_day_split(skin.labels, days, int(d), 1)[1]
                                       for d in np.unique(days)]))
    truth = names[skin.labels[all_held]]
    refs: dict[str, Any] = {
        "parent": round(accuracy(parent, windows(skin, all_held), truth), 4),
        "original_skin_same_touches": round(accuracy(parent, windows(twin, all_held), truth),
                                            4),
    }
    oracle = []
    for d in np.unique(days):
        _, hs, _ = same_day_split(skin.labels, days, int(d), 1)
        rec = np.flatnonzero((days == d) & ~np.isin(np.arange(len(days)), hs))
        oracle.append(accuracy_under(parent, oracle_statistics(norm, train_raw,
                                                                windows(skin, rec)),
                                      windows(skin, hs), names[skin.labels[hs]]))
    refs["oracle_day_statistics"] = round(float(np.mean(oracle)), 4)
    print(json.dumps(refs), file=sys.stderr, flush=True)
    rows = []
    for k in [k for k in ks if k <= SAME_DAY_HELD_FROM]:
        same, other = [], []
        t0 = time.perf_counter()
        for d in np.unique(days):
            idx, hs, ho = same_day_split(skin.labels, days, int(d), k)
            r = drift_refit(parent, skin, idx, memory, "offsets+scales")
            same.append(accuracy(r.data, windows(skin, hs), names[skin.labels[hs]]))
            other.append(accuracy(r.data, windows(skin, ho), names[skin.labels[ho]]))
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
                    "parent": round(accuracy(parent, windows(skin, held), truth), 4),
                    "original_skin_same_touches": round(
                        accuracy(parent, windows(twin, held), truth), 4),
                    "offsets+scales": round(accuracy(r.data, windows(skin, held), truth), 4)})
        print(json.dumps(out[-1]), file=sys.stderr, flush=True)
    return out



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
    return out + _same_day_table(result.get("drift_same_day"), base) \
        + _campaign_table(result.get("drift_campaigns"), base)


def _same_day_table(same: dict[str, Any] | None, base: float | None) -> list[str]:
    if not same:
        return []
    sr = same["references"]
    out = ["", f"| same day (set seed {same['seed']}, 4 days) | touch s | same day % | "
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
    return out


def _campaign_table(camp: list[dict[str, Any]] | None, base: float | None) -> list[str]:
    if not camp:
        return []
    out = ["", "| campaign (seed) | parent % | original skin, same touches % | "
           "k = 5 offsets+scales % | share (test split) | share (same touches) |",
           "|---|---|---|---|---|---|"]
    for c in camp:
        a = c["offsets+scales"]
        out.append(f"| {c['seed']} | {100 * c['parent']:.1f} | "
                   f"{100 * c['original_skin_same_touches']:.1f} | {100 * a:.1f} | "
                   f"{_share(a, c['parent'], base)} | "
                   f"{_share(a, c['parent'], c['original_skin_same_touches'])} |")
    return out
