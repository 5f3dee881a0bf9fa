#!/usr/bin/env python3
"""Variants of the drift refit's estimator, compared away from the goal's data set.

    python -m tactedge.bench.drift_estimators            # about 3 min on 2 shared cores

``--drift auto`` (tactedge/recalibrate/drift.py) takes each taxel's new scale as the
median over the recorded classes of the ratio of the recording's within-window spread
to the memory's, and the offset as the mean over the classes of ``r − scale · level``.
Here three variants are measured beside it, with the shipped model, on data the
benchmark's goal figure does not use: two other recording campaigns of the second skin
(seeds 5 and 6, recorded on day 0, held out days 1-2) and the same-day set (seed 4,
each of its 4 days recorded and held out in turn):

* ``pooled``: the scale ratio as the ratio of the sums over the classes;
* ``shrunk``: the square root of the median ratio (half-way to the old scale);
* ``median offsets``: the median over the classes instead of the mean.

Prints one JSON line per data set and k: accuracy on the held-out windows per variant.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.bench.bundle_scores import accuracy_under, subset, windows
from tactedge.bench.recalibration_drift import (
    _with,
    drift_memory,
    drift_split,
    same_day_split,
    second_skin,
)
from tactedge.data.splits import make_splits
from tactedge.data.synth import synthesize
from tactedge.runtime.bundle import Bundle, default_model_path

VARIANTS = ("auto", "pooled", "shrunk", "median offsets")


def refit(norm: dict[str, Any], memory: Any, raw: npt.NDArray[Any], labels: npt.NDArray[Any],
          variant: str) -> dict[str, Any]:
    known = list(dict.fromkeys(labels.tolist()))
    ci = [memory.class_names.index(c) for c in known]
    lv, sp = memory.level[ci].astype(np.float64), memory.spread[ci].astype(np.float64)
    r = np.stack([raw[labels == c].astype(np.float64).mean(axis=(0, 1)) for c in known])
    rec = np.stack([raw[labels == c].astype(np.float64).std(axis=1).mean(axis=0) for c in known])
    sc = np.asarray(norm["scale"], np.float64)
    if variant == "pooled":
        ratio = rec.sum(0) / (sp * sc).sum(0)
    else:
        ratio = np.median(rec / (sp * sc), axis=0)
        if variant == "shrunk":
            ratio = np.sqrt(ratio)
    ratio = np.where((ratio > 0.25) & (ratio < 4), ratio, 1.0)
    new_sc = sc * ratio
    pick = np.median if variant == "median offsets" else np.mean
    out: dict[str, Any] = _with(norm, pick(r - new_sc * lv, axis=0), new_sc)
    return out


def main() -> None:
    parent = default_model_path().read_bytes()
    norm = Bundle.from_bytes(parent).metadata.normalization
    base = synthesize(36, 100, seed=0)
    memory = drift_memory(parent, subset(base, make_splits(base.labels, "full", seed=0).train))
    names = np.array(base.class_names)
    for seed in (5, 6):
        skin = second_skin(seed)
        for k in (1, 2, 5):
            idx, held = drift_split(skin.labels, k)
            raw, lab = windows(skin, idx), names[skin.labels[idx]]
            acc = {v: round(accuracy_under(parent, refit(norm, memory, raw, lab, v),
                                            windows(skin, held), names[skin.labels[held]]), 4)
                   for v in VARIANTS}
            print(json.dumps({"set": f"later days, seed {seed}", "k": k, **acc}), flush=True)
    skin = second_skin(4, 40)
    days = np.asarray(skin.provenance["day"])
    for k in (1, 5):
        per: dict[str, list[float]] = {v: [] for v in VARIANTS}
        for d in range(4):
            idx, hs, _ = same_day_split(skin.labels, days, d, k)
            raw, lab = windows(skin, idx), names[skin.labels[idx]]
            for v in VARIANTS:
                per[v].append(accuracy_under(parent, refit(norm, memory, raw, lab, v),
                                              windows(skin, hs), names[skin.labels[hs]]))
        print(json.dumps({"set": "same day, seed 4", "k": k,
                          **{v: round(float(np.mean(a)), 4) for v, a in per.items()}}),
              flush=True)


if __name__ == "__main__":
    main()
