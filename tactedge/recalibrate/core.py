"""One recalibration: a parent bundle and labelled shots in, a new bundle's bytes out.

The road, in named steps over a parent parsed once (:class:`.parent.Parent`):
check the shots and normalize them as the parent does → drift (:func:`.drift.refit`:
the normalizer and gate, refitted or kept) → features from the parent's graph →
the training set (:func:`.trainingset.training_set`: the label set of the mode,
``fresh``, ``add`` or ``replace``, with the class memory standing in for known
classes; classes the shots cannot tell apart refused) → fit the head
(:mod:`.heads`) → report (:mod:`.heldout`: held-out predictions, the candidate
against the parent) → lineage and metadata version 2 → seal and verify
(:mod:`.writer`). Nothing is written here; the parent is only read.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import RecalibrationError, ShotError
from tactedge.recalibrate import drift
from tactedge.recalibrate.blas import single_threaded
from tactedge.recalibrate.copies import jittered
from tactedge.recalibrate.heads import Anchor, HeadFit, fit_linear_head, fit_prototype_head
from tactedge.recalibrate.heldout import held_out, known_estimate, report_accuracy
from tactedge.recalibrate.options import MODES, Drift, Method, Mode, Options
from tactedge.recalibrate.parent import Parent
from tactedge.recalibrate.shots import Shots, problems
from tactedge.recalibrate.trainingset import TrainingSet, training_set
from tactedge.recalibrate.writer import bundle_bytes
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.features import Features
from tactedge.runtime.head import ClassMemory, Head
from tactedge.runtime.memory import class_memory, level_and_spread, pooled_std
from tactedge.runtime.metadata import BundleMetadata, plain_json

__all__ = ["MODES", "Drift", "Method", "Mode", "Options", "Result", "class_memory",
           "memory_from_dataset", "memory_of", "recalibrate"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
# A new head may cost the known classes this much on the memory's draws (--add must
# make room for the new ones); more is refused like a worse head on the shots.
KNOWN_LOSS_MAX = 0.02
# Jittered copies of new-class shots, in all (5 new materials × 5 shots × 8 fit within)
MAX_COPIES = 256
DEFAULT_OPTIONS = Options()


@dataclass(frozen=True, eq=False)
class Result:
    data: bytes
    metadata: BundleMetadata
    report: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class _Fitted:
    """The fit step's outcome: the head as the new bundle serves it and how it was made."""

    method: str
    fit: HeadFit
    head: Head
    weight: F64 | None
    anchor: Anchor | None
    parent_head: tuple[F64, F64] | None
    counts: I64  # shots per class of the new head


def recalibrate(parent_data: bytes, shots: Shots, options: Options = DEFAULT_OPTIONS,
                memory_from: Shots | None = None, memory: ClassMemory | None = None) -> Result:
    """Fit a new head for ``parent_data`` on ``shots``; the new bundle's bytes and a report.

    ``memory_from``: labelled windows of the parent's classes (e.g. its training split)
    from which a class memory is computed when the parent carries none; ``memory``: one
    computed before (:func:`memory_of`). Either replaces the parent's own.
    """
    with single_threaded():  # small products: one BLAS thread is the fast way (blas.py)
        return _recalibrate(parent_data, shots, options, memory_from, memory)


def _recalibrate(parent_data: bytes, shots: Shots, options: Options,
                 memory_from: Shots | None, memory: ClassMemory | None) -> Result:
    t0 = time.perf_counter()
    options.check()
    parent = Parent.load(parent_data, options.features, shots)
    memory, fits = _memory(parent, options, memory_from, memory)
    x_parent = parent.normalized(shots)
    # The shots are checked as the parent sees them, whatever the refit makes of them: a
    # normalizer refitted on a recording out of contact would call that recording contact.
    warnings = _shot_warnings(parent, shots, x_parent)
    refit = drift.refit(parent, shots, x_parent, memory, options)
    if options.drift == "offsets" and parent.meta.baseline_tracking is not None:
        warnings.append("the bundle tracks its no-contact baseline, which follows every "
                        "offset at run time: --drift offsets leaves the normalizer as it was "
                        "(--drift auto fits the gains)")
    feat = _features(parent, shots, refit.x)
    if not options.fit_head:
        return _drift_only(parent, shots, x_parent, refit, warnings, t0,
                           parent.carried(memory if fits else None), options.accept_worse)
    copies, copied = _copies(parent, shots, refit.x, refit.normalization, options)
    ts = training_set(parent.meta.class_names, shots, feat, memory, options, copies)
    warnings += ts.warnings
    fitted = _fit(parent, ts, options, warnings)
    report = _report(parent, shots, feat, x_parent, ts, fitted, memory, options, warnings,
                     refit.report)
    n_new = sum(s in copied for s in shots.labels)
    report["shot_copies"] = {"classes": copied, "copies": int(len(copies[1])),
                             "per_shot": len(copies[1]) // n_new if n_new else 0,
                             "jitter": options.shot_jitter}
    new_memory = _merge_memory(memory, ts.feat[ts.is_shot], ts.y_shot, ts.names,
                               ts.from_memory, refit.x)
    lineage = {**parent.lineage(shots, options.mode, _k(fitted.counts, shots), fitted.method,
                                fitted.fit.regularisation),
               "features": parent.graph.features}
    meta = replace(
        parent.meta,
        normalization=refit.normalization,
        contact=refit.contact,
        class_names=ts.names,
        format_version=2,
        head=fitted.head.to_dict(),
        memory=None if new_memory is None else new_memory.to_dict(),
        provenance={**parent.kept_provenance(), "method": f"recalibrated ({fitted.method})",
                    "lineage": lineage},
        report={"recalibration": plain_json(report), "parent": parent.kept_report()},
    )
    data = bundle_bytes(parent.graph.data, meta)
    report["seconds"] = round(time.perf_counter() - t0, 3)
    report["size_bytes"] = {"parent": len(parent_data), "new": len(data)}
    return Result(data=data, metadata=meta, report=report)


def _memory(parent: Parent, options: Options, memory_from: Shots | None,
            memory: ClassMemory | None) -> tuple[ClassMemory | None, bool]:
    """The class memory the steps use, and whether it is of the graph's features."""
    graph = parent.graph
    if memory is None:
        memory = parent.meta.class_memory
    if memory_from is not None:
        memory = parent.memory_of(memory_from)
    fits = memory is not None and memory.dim == graph.dim and memory.tensor in (None,
                                                                                graph.tensor)
    if memory is not None and not fits and options.fit_head:
        memory = None  # fitted on other features: unusable here (a drift refit reads only
        # the memory's taxel levels: it uses it, and carries it only where it fits)
    return memory, fits


def _shot_warnings(parent: Parent, shots: Shots, x: npt.NDArray[np.float32]) -> list[str]:
    meta = parent.meta
    out = []
    for i in range(len(shots)):
        prev = shots.raw[i - 1] if i and shots.labels[i - 1] == shots.labels[i] else None
        for p in problems(shots.raw[i], x[i], meta.contact_gate, meta.geometry.adc_max, prev):
            out.append(f"{shots.describe(i)}: {p}")
    return out


def _copies(parent: Parent, shots: Shots, x: npt.NDArray[np.float32],
            normalization: dict[str, Any], options: Options
            ) -> tuple[tuple[F64, I64], list[str]]:
    """Features of the jittered copies of the shots of classes the parent does not know
    (copies.py), with the shot each is of; and those classes. The known classes have
    the parent's head and the class memory to stand for their other days. At most
    MAX_COPIES in all: copies matter where shots are few, and every one is paid for in
    each held-out refit."""
    known = set(parent.meta.class_names)
    which = np.array([i for i, s in enumerate(shots.labels) if s not in known], np.int64)
    clip = normalization.get("clip")
    per_shot = min(options.shot_copies, MAX_COPIES // max(1, len(which)))
    xc, src = jittered(x, which, per_shot, options.shot_jitter, options.seed,
                       None if clip is None else float(clip))
    if not len(src):
        return (np.zeros((0, parent.graph.dim)), src), []
    classes = list(dict.fromkeys(shots.labels[i] for i in which))
    return (_features(parent, shots, xc, src), src), classes


def _features(parent: Parent, shots: Shots, x: npt.NDArray[np.float32],
              of: I64 | None = None) -> F64:
    feat = parent.graph(x)
    if not np.isfinite(feat).all():
        i = int(np.flatnonzero(~np.isfinite(feat).all(axis=1))[0])
        raise ShotError(f"{shots.describe(i if of is None else int(of[i]))} gives non-finite "
                        "features" + ("" if of is None else " (a jittered copy of it)"))
    return feat


def _fit(parent: Parent, ts: TrainingSet, options: Options, warnings: list[str]) -> _Fitted:
    """The fit step: the method (``auto``: logistic regression from two shots of every
    class with shots, else prototypes), pulled toward the parent's head (L2-SP)."""
    pmeta, graph = parent.meta, parent.graph
    counts = np.bincount(ts.y_shot, minlength=ts.k)
    method = options.method
    if method == "auto":  # what --help and the docs promise
        method = "logreg" if int(counts[counts > 0].min()) >= 2 else "prototype"
    weight = ts.weights(options) if method == "logreg" else None
    parent_head = parent.linear_head()
    anchor = parent.anchor(parent_head, ts.names) if options.toward_parent else None
    fit = (fit_linear_head(ts.feat, ts.y, ts.k, pmeta.graph_classes, weight=weight,
                           anchor=anchor, holdable=ts.is_shot, group=ts.group)
           if method == "logreg" else fit_prototype_head(ts.feat, ts.y, ts.k,
                                                         pmeta.graph_classes))
    if not fit.convergence["converged"]:
        warnings.append(
            f"the solver stopped after {fit.convergence['iterations']} iterations without "
            f"converging (gradient {fit.convergence['grad_max']:.2e}); the head may be poor"
        )
    head = replace(fit.head, input=graph.features, tensor=graph.tensor)
    return _Fitted(method, fit, head, weight, anchor, parent_head, counts)


def _k(counts: I64, shots: Shots) -> dict[str, Any]:
    return {"min": int(counts[counts > 0].min()), "max": int(counts.max()),
            "per_class": shots.counts()}


def _report(parent: Parent, shots: Shots, feat: F64, x_parent: npt.NDArray[np.float32],
            ts: TrainingSet, fitted: _Fitted, memory: ClassMemory | None, options: Options,
            warnings: list[str], drift_report: dict[str, Any] | None) -> dict[str, Any]:
    """The report step: held-out predictions of every shot, the candidate against the
    parent (refused when worse, unless ``accept_worse``), what changed."""
    pmeta, fit, names = parent.meta, fitted.fit, ts.names
    pred, how, refits = held_out(fit, ts.feat, ts.y, ts.k, ts.is_shot, fitted.weight,
                                 ts.group)
    if refits and refits["converged"] < refits["refits"]:
        warnings.append(f"{refits['refits'] - refits['converged']} of {refits['refits']} "
                        "leave-one-out refits stopped before converging")
    acc = report_accuracy(pred, ts.y, names, ts.is_shot)
    ph = fitted.parent_head
    parent_logits = (feat @ ph[0].T + ph[1] if ph is not None and options.drift == "none"
                     else parent.logits(x_parent))
    against = _against_parent(pred[ts.is_shot], ts.y_shot, parent_logits, names,
                              pmeta.class_names)
    if memory is not None and ts.from_memory:
        against["known_classes"] = known_estimate(fitted.head, memory, ts.from_memory, names,
                                                  fitted.anchor, options.seed + 1)
    refusal = _worse(against)
    if refusal and not options.accept_worse:
        raise RecalibrationError(f"the new head would be worse than the parent: {refusal}; "
                                 "nothing written (--force writes it anyway)")
    if refusal:
        warnings.append(f"written although worse than the parent (--force): {refusal}")
    changed = {
        "added": [c for c in names if c not in pmeta.class_names],
        "removed": [c for c in pmeta.class_names if c not in names],
        "refitted": [c for c in names if c in pmeta.class_names and c in ts.shot_names],
        "kept_from_memory": ts.from_memory,
        "head": f"{fitted.method} on {parent.graph.features} [{parent.graph.dim}] (was: "
                + ("the graph's own head" if pmeta.head_model is None
                   else f"{pmeta.head_model.fit.get('method', '?')} head") + ")",
    }
    return {
        **acc,
        "held_out_method": how,
        "held_out_refits": refits,
        "method": fitted.method,
        "mode": options.mode,
        "classes": len(names),
        "shots": len(shots),
        "convergence": fit.convergence,
        "regularisation": fit.regularisation,
        "cv": fit.cv,
        "changed": changed,
        "warnings": warnings,
        "fit_seconds": round(fit.seconds, 3),
        "drift": drift_report,
        "against_parent": against,
    }


def _against_parent(pred: I64, y: I64, parent_logits: F64, names: tuple[str, ...],
                    parent_names: tuple[str, ...]) -> dict[str, Any]:
    """The candidate's held-out predictions of the shots against the parent's, on the
    shots of classes the parent knows (the parent never saw any shot: its predictions
    are held out by construction)."""
    known = np.array([names[c] in parent_names for c in y])
    pnames = [c for c in parent_names]
    ppred = np.array([names.index(pnames[j]) if pnames[j] in names else -1
                      for j in parent_logits.argmax(1)], np.int64)
    sel = known & (pred >= 0)
    out: dict[str, Any] = {"shots": int(sel.sum())}
    if sel.any():
        out["parent"] = round(float((ppred[sel] == y[sel]).mean()), 4)
        out["candidate"] = round(float((pred[sel] == y[sel]).mean()), 4)
    return out


def _worse(against: dict[str, Any]) -> str:
    """Why the candidate is worse than the parent ('' when it is not)."""
    why = []
    if "parent" in against and against["candidate"] < against["parent"]:
        why.append(f"{against['candidate']:.1%} of {against['shots']} held-out shots against "
                   f"the parent's {against['parent']:.1%}")
    kn = against.get("known_classes", {})
    if "parent" in kn and kn["candidate"] < kn["parent"] - KNOWN_LOSS_MAX:
        why.append(f"the known classes' estimate {kn['candidate']:.1%} against the parent's "
                   f"{kn['parent']:.1%}")
    return "; ".join(why)


def _merge_memory(old: ClassMemory | None, feat: F64, y: I64, names: tuple[str, ...],
                  from_memory: list[str], x: npt.NDArray[np.float32]) -> ClassMemory | None:
    """The new bundle's memory: for a class with shots, their means pooled with the old
    memory's (weighted by the windows behind each: a few touches of one day refine what
    training knew, they do not replace it); the old entries for the others; the old
    pooled std and day spread when there were."""
    k = len(names)
    counts = np.bincount(y, minlength=k)
    mean = np.zeros((k, feat.shape[1]), np.float32)
    level: npt.NDArray[np.float32] | None = np.zeros((k, x.shape[2]), np.float32)
    spread: npt.NDArray[np.float32] | None = np.zeros((k, x.shape[2]), np.float32)
    count = []
    for c, name in enumerate(names):
        if counts[c]:
            mean[c] = feat[y == c].mean(axis=0)
            count.append(int(counts[c]))
            if level is not None and spread is not None:
                level[c], spread[c] = level_and_spread(x[y == c])
            if old is not None and name in old.class_names:
                j = old.class_names.index(name)
                n_old, n_new = old.count[j], int(counts[c])
                a, b = n_old / (n_old + n_new), n_new / (n_old + n_new)
                mean[c] = a * old.mean[j] + b * mean[c]
                count[-1] = n_old + n_new
                if level is not None and spread is not None and old.level is not None \
                        and old.spread is not None:
                    level[c] = a * old.level[j] + b * level[c]
                    spread[c] = a * old.spread[j] + b * spread[c]
        elif old is not None and name in old.class_names:
            j = old.class_names.index(name)
            mean[c] = old.mean[j]
            count.append(old.count[j])
            if level is not None and spread is not None:
                if old.level is None or old.spread is None:
                    level = spread = None
                else:
                    level[c], spread[c] = old.level[j], old.spread[j]
        else:
            return None
    std = old.std if old is not None else pooled_std(feat, mean[y],
                                                     len(y) - int((counts > 0).sum()))
    day = old.day_spread if old is not None and level is not None else None
    return ClassMemory(names, mean, std.astype(np.float32), tuple(count), level, spread,
                       None, day, "f32" if old is None else old.encoding)  # kept as stored


def _drift_only(parent: Parent, shots: Shots, x_parent: npt.NDArray[np.float32],
                refit: drift.Refit, warnings: list[str], t0: float,
                memory: ClassMemory | None = None, accept_worse: bool = False) -> Result:
    """A new bundle whose only change is the normalizer and gate: the parent's head kept;
    it carries ``memory`` (the one the refit used, on the features of the bundle's head)
    or else the parent's."""
    if refit.report is None:
        raise RecalibrationError("nothing to do: no head fit and no drift refit asked for")
    pmeta = parent.meta
    names = pmeta.class_names
    lineage = parent.lineage(shots, "drift", {"per_class": shots.counts()}, "normalizer refit",
                             None)
    meta = replace(
        pmeta,
        normalization=refit.normalization,
        contact=refit.contact,
        format_version=2,
        # features unchanged: the memory in the parent's normalized units still holds
        memory=pmeta.memory if memory is None else memory.to_dict(),
        provenance={**parent.kept_provenance(), "lineage": lineage},
        report={"recalibration": plain_json({"drift": refit.report}),
                "parent": parent.kept_report()},
    )
    data = bundle_bytes(parent.data, meta)
    accuracy = _drift_accuracy(parent, shots, x_parent, refit.x, data)
    if accuracy.get("shots_accuracy_after", 1.0) < accuracy.get("shots_accuracy_before", 0.0):
        known = int(np.isin(np.array(shots.labels), names).sum())
        why = (f"the refitted normalizer scores {accuracy['shots_accuracy_after']:.1%} of "
               f"{known} shots against the parent's "
               f"{accuracy['shots_accuracy_before']:.1%}")
        if not accept_worse:
            raise RecalibrationError(f"the drift refit would be worse than the parent: "
                                     f"{why}; nothing written (--force writes it anyway)")
        warnings = [*warnings, f"written although worse than the parent (--force): {why}"]
    report = {"mode": "drift", "method": "normalizer refit", "drift": refit.report, **accuracy,
              "classes": len(names), "shots": len(shots), "warnings": warnings,
              "seconds": round(time.perf_counter() - t0, 3),
              "size_bytes": {"parent": len(parent.data), "new": len(data)}}
    return Result(data=data, metadata=meta, report=report)


def _drift_accuracy(parent: Parent, shots: Shots, x_parent: npt.NDArray[np.float32],
                    x: npt.NDArray[np.float32], data: bytes) -> dict[str, Any]:
    """The parent's and the new bundle's accuracy on the shots of classes they know."""
    names = parent.meta.class_names
    lab = np.array(shots.labels)
    known = np.isin(lab, names)
    if not known.any():
        return {}
    idx = np.array([names.index(s) for s in lab[known]])
    before = parent.bundle.run(x_parent[known][:, None])[0]
    after = Bundle.from_bytes(data).run(x[known][:, None])[0]
    return {"shots_accuracy_before": round(float((before.argmax(1) == idx).mean()), 4),
            "shots_accuracy_after": round(float((after.argmax(1) == idx).mean()), 4)}


def memory_of(parent_data: bytes, shots: Shots, features: Features = "hidden",
              days: npt.ArrayLike | None = None) -> ClassMemory:
    """The class memory of labelled windows ``shots`` under the parent's graph and
    normalizer (e.g. from its training split, for a bundle that carries none); ``days``:
    each window's recording day or session, for the memory's ``day_spread``."""
    return Parent.load(parent_data, features).memory_of(shots, days)


def memory_from_dataset(parent_data: bytes, dataset: Any, features: Features = "hidden"
                        ) -> ClassMemory:
    """:func:`memory_of` a labelled :class:`tactedge.data.Dataset` (the parent's training
    split), its days from the dataset's provenance (``day``, else ``session``) when it
    has them. The one-time step a bundle without memory needs; the result is kept in
    every bundle recalibration writes."""
    prov = getattr(dataset, "provenance", None) or {}
    days = prov.get("day", prov.get("session"))
    shots = Shots.from_dataset(dataset, source="class memory")
    return memory_of(parent_data, shots, features,
                     None if days is None else np.asarray(days))
