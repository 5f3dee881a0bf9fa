"""Held-out figures of a candidate head: every shot predicted by a head fitted
without it, the report's accuracy and confusions from those predictions, and what
the head costs the known classes that have no shots (fresh draws from the memory).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.recalibrate.heads import Anchor, HeadFit, fit_prototype_head, training_without
from tactedge.recalibrate.logreg import Projection, fit_logreg
from tactedge.runtime.head import ClassMemory

__all__ = ["LOO_MAX", "held_out", "known_estimate", "report_accuracy"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
# Exact leave-one-out refits for the report up to this many shots; beyond, the held-out
# predictions of the λ search's k-fold (already paid for) are reported, and said so.
LOO_MAX = 100
# Each leave-one-out refit starts at the full optimum, one sample away. A looser stop
# (1e-3, 50 iterations) was measured to flip 4 of 180 held-out predictions (36 × 5, an
# optimistic 87.8 % instead of 85.6 %): the report pays for converged refits.
_LOO_TOL, _LOO_ITER = 1e-5, 500
_KNOWN_DRAWS = 50  # fresh memory draws per known class for the known classes' estimate


def held_out(fit: HeadFit, feat: F64, y: I64, k: int, is_shot: npt.NDArray[np.bool_],
             weight: F64 | None, group: I64 | None = None) -> tuple[I64, str, dict[str, int]]:
    """Held-out prediction of every shot: exact leave-one-out (warm-started refits of the
    chosen model) up to LOO_MAX shots, otherwise the λ search's k-fold predictions.
    ``group``: samples that leave with a held-out shot (its jittered copies)."""
    idx = np.flatnonzero(is_shot)
    pred = np.full(len(y), -1, np.int64)
    # held out only where something of its class is left: a memory draw or another shot
    counts = np.bincount(y if group is None else y[(group < 0) | is_shot], minlength=k)

    def keep_of(i: Any) -> npt.NDArray[np.bool_]:
        return training_without(np.array([i]), len(y), group)

    if fit.method == "prototype":
        for i in idx:
            if counts[y[i]] < 2:
                continue
            keep = keep_of(i)
            h = fit_prototype_head(feat[keep], y[keep], k, fit.head.graph_classes)
            pred[i] = int(h.head.logits(feat[i : i + 1]).argmax())
        return pred, "leave-one-out", {}
    if len(idx) > LOO_MAX and fit.cv_pred is not None:
        pred[idx] = fit.cv_pred[idx]
        n_folds = fit.cv[0]["folds"] if fit.cv else 0
        return pred, f"{n_folds}-fold cross-validation (more than {LOO_MAX} shots)", {}
    head = fit.head
    u = (feat - head.mean) / head.scale
    offset = None
    w0 = head.weight.astype(np.float64)
    b0 = head.bias.astype(np.float64)
    if fit.anchor is not None:
        a0, c0 = fit.anchor
        offset = u @ a0.T + c0
        if fit.regularisation.get("parent_kept"):
            pred[idx] = offset[idx].argmax(1)  # the parent's head: nothing fitted to hold out
            return pred, "leave-one-out", {}
        w0, b0 = w0 - a0, b0 - c0
    lam = float(fit.regularisation["l2" if fit.anchor is None else "l2_sp"])
    # The row space of all samples contains every leave-one-out problem's: the refits are
    # exact in those r ≤ N coordinates, warm-started from the full fit.
    proj = Projection.of(u)
    z = proj(u)
    init = (w0 @ proj.basis, b0)
    refits = {"refits": 0, "converged": 0}
    for i in idx:
        if counts[y[i]] < 2:
            continue
        keep = keep_of(i)
        w = None if weight is None else weight[keep]
        r = fit_logreg(z[keep], y[keep], k, lam, sample_weight=w, init=init,
                       tol=_LOO_TOL, max_iter=_LOO_ITER,
                       offset=None if offset is None else offset[keep],
                       row_scale=fit.row_scale)
        pred[i] = int((z[i] @ r.weight.T + r.bias + (0 if offset is None else offset[i])
                       ).argmax())
        refits["refits"] += 1
        refits["converged"] += int(r.converged)
    return pred, "leave-one-out", refits

def report_accuracy(pred: I64, y: I64, names: tuple[str, ...], is_shot: npt.NDArray[np.bool_]
                     ) -> dict[str, Any]:
    held = is_shot & (pred >= 0)
    per_class: dict[str, Any] = {}
    pairs: dict[tuple[str, str], int] = {}
    for c, name in enumerate(names):
        sel = held & (y == c)
        if sel.any():
            per_class[name] = round(float((pred[sel] == c).mean()), 4)
    for i in np.flatnonzero(held & (pred != y)):
        a, b = sorted((names[y[i]], names[pred[i]]))
        pairs[(a, b)] = pairs.get((a, b), 0) + 1
    confusable = [{"classes": [a, b], "confusions": n}
                  for (a, b), n in sorted(pairs.items(), key=lambda kv: -kv[1])]
    return {
        "held_out_accuracy": (round(float((pred[held] == y[held]).mean()), 4)
                              if held.any() else None),
        "held_out_samples": int(held.sum()),
        "per_class_accuracy": per_class,
        "confusable_pairs": confusable[:10],
    }


def known_estimate(head: Any, memory: ClassMemory, from_memory: list[str],
                    names: tuple[str, ...], anchor: Anchor | None, seed: int) -> dict[str, Any]:
    """What the new head costs the known classes without shots, on fresh draws from the
    memory (not those it was fitted on): accuracy of the candidate and of the parent,
    and the share of the known classes' draws taken by a class the parent did not know."""
    rng = np.random.default_rng(seed)
    feats, ys = [], []
    for c in from_memory:
        j = memory.class_names.index(c)
        feats.append(memory.mean[j] + memory.std * rng.standard_normal((_KNOWN_DRAWS,
                                                                         memory.dim)))
        ys.append(np.full(_KNOWN_DRAWS, names.index(c)))
    e, y = np.concatenate(feats), np.concatenate(ys)
    cand = head.logits(e.astype(np.float32)).argmax(1)
    out: dict[str, Any] = {"classes": len(from_memory), "draws": int(len(y)),
                           "candidate": round(float((cand == y).mean()), 4)}
    if anchor is not None:
        pl = anchor.logits(e)
        pl[:, ~anchor.known] = -np.inf
        out["parent"] = round(float((pl.argmax(1) == y).mean()), 4)
        out["taken_by_new"] = round(float((~anchor.known[cand]).mean()), 4)
    out["caveat"] = ("draws from the memory's diagonal Gaussians: an optimistic stand-in "
                     "for the known classes' real windows")
    return out
