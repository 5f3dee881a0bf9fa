"""One recalibration: a parent bundle and labelled shots in, a new bundle's bytes out.

The road, in named steps: check the shots → normalize them as the parent does →
features from the parent's graph → the label set of the mode (``fresh``,
``add``, ``replace``), with the class memory standing in for known classes that
have no shots → refuse classes the shots cannot tell apart → fit the head
(:mod:`.heads`) → leave-one-out report → metadata version 2 with lineage →
seal and verify (:mod:`.writer`). Nothing is written here; the parent is only read.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError, PreprocessError, RecalibrationError, ShotError
from tactedge.recalibrate.drift import refit_gate, refit_normalization
from tactedge.recalibrate.features import FeatureGraph, Features
from tactedge.recalibrate.heads import HeadFit, fit_linear_head, fit_prototype_head
from tactedge.recalibrate.logreg import Projection, fit_logreg
from tactedge.recalibrate.shots import Shots, problems
from tactedge.recalibrate.writer import bundle_bytes
from tactedge.runtime import integrity
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.head import ClassMemory
from tactedge.runtime.metadata import BundleMetadata, plain_json

__all__ = ["MODES", "Options", "Result", "class_memory", "memory_of", "recalibrate"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Mode = Literal["fresh", "add", "replace"]
Method = Literal["auto", "logreg", "prototype"]
Drift = Literal["none", "offsets", "auto"]
MODES: tuple[Mode, ...] = ("fresh", "add", "replace")
# Two classes whose mean features differ by less than this (RMS over standardised
# dimensions) cannot be told apart: the recalibration is refused.
SAME_CLASS_RMS = 1e-3
# Exact leave-one-out refits for the report up to this many shots; beyond, the held-out
# predictions of the λ search's k-fold (already paid for) are reported, and said so.
_LOO_MAX = 100
# Each leave-one-out refit starts at the full optimum, one sample away. A looser stop
# (1e-3, 50 iterations) was measured to flip 4 of 180 held-out predictions (36 × 5, an
# optimistic 87.8 % instead of 85.6 %): the report pays for converged refits.
_LOO_TOL, _LOO_ITER = 1e-5, 500


@dataclass(frozen=True)
class Options:
    mode: Mode = "fresh"
    method: Method = "auto"
    features: Features = "hidden"
    memory_per_class: int = 10  # pseudo-samples per known class drawn from the memory
    seed: int = 0
    drift: Drift = "none"  # refit the normalizer: offsets, or "auto" (scales too, given data)
    fit_head: bool = True  # False: only the normalizer and gate (drift) change
    balance: bool = True  # logistic regression weighs every class alike, whatever its shots


@dataclass(frozen=True, eq=False)
class Result:
    data: bytes
    metadata: BundleMetadata
    report: dict[str, Any] = field(default_factory=dict)


def _normalized(parent: Bundle, shots: Shots, normalization: dict[str, Any] | None = None
                ) -> npt.NDArray[np.float32]:
    from tactedge.preprocess import Normalizer

    meta = parent.metadata
    want = (meta.window.length, meta.geometry.taxels)
    if shots.raw.shape[1:] != want:
        raise ShotError(
            f"shots are windows {list(shots.raw.shape[1:])}; the bundle needs {list(want)} "
            "(window length × taxels)"
        )
    try:
        norm = Normalizer.from_dict(normalization or meta.normalization)
        out: npt.NDArray[np.float32] = norm(shots.raw)
    except (ConfigError, PreprocessError) as exc:
        raise RecalibrationError(f"cannot normalize the shots: {exc}") from exc
    return out


def _shot_warnings(parent: Bundle, shots: Shots, x: npt.NDArray[np.float32]) -> list[str]:
    meta = parent.metadata
    out = []
    for i in range(len(shots)):
        prev = shots.raw[i - 1] if i and shots.labels[i - 1] == shots.labels[i] else None
        for p in problems(shots.raw[i], x[i], meta.contact_gate, meta.geometry.adc_max, prev):
            out.append(f"{shots.describe(i)}: {p}")
    return out


def class_memory(feat: F64, labels: I64, names: tuple[str, ...],
                 x: npt.NDArray[np.float32] | None = None,
                 tensor: str | None = None) -> ClassMemory:
    """Per-class means and the pooled within-class std of ``feat`` (labels index names);
    with the normalized windows ``x [N, L, T]``, each class's mean level per taxel too.
    ``tensor``: the graph tensor ``feat`` is of (``ClassMemory.tensor``)."""
    k = len(names)
    counts = np.bincount(labels, minlength=k)
    if (counts == 0).any():
        raise RecalibrationError(f"no samples of {[names[c] for c in np.flatnonzero(counts == 0)]}")
    mean = np.stack([feat[labels == c].mean(axis=0) for c in range(k)])
    resid = feat - mean[labels]
    dof = len(labels) - k
    std = np.sqrt((resid**2).sum(axis=0) / dof) if dof > 0 else feat.std(axis=0)
    level = spread = None
    if x is not None:
        level = np.stack([x[labels == c].mean(axis=(0, 1), dtype=np.float64)
                          for c in range(k)]).astype(np.float32)
        spread = np.stack([x[labels == c].std(axis=1, dtype=np.float64).mean(axis=0)
                           for c in range(k)]).astype(np.float32)
    return ClassMemory(names, mean.astype(np.float32), std.astype(np.float32),
                       tuple(int(c) for c in counts), level, spread, tensor)


def _label_set(mode: Mode, parent: tuple[str, ...], shot_names: list[str],
               memory: ClassMemory | None) -> tuple[tuple[str, ...], list[str]]:
    """``(class names, names that come from the memory)``."""
    new = [s for s in shot_names if s not in parent]
    if mode == "fresh":
        return tuple(shot_names), []
    if mode == "replace" and new:
        raise RecalibrationError(
            f"--replace only refits known classes; {new} are not in the bundle (use --add)"
        )
    names = parent + tuple(new)
    from_memory = [c for c in parent if c not in shot_names]
    if from_memory:
        known = set(memory.class_names) if memory is not None else set()
        lacking = [c for c in from_memory if c not in known]
        if lacking:
            raise RecalibrationError(
                f"{len(lacking)} known classes have no shots and the bundle carries no class "
                f"memory for them (e.g. {lacking[:3]}); record them too, use a fresh label "
                "set, or give --memory-from a labelled dataset of them"
            )
    return names, from_memory


def _refuse_indistinct(feat: F64, y: I64, names: tuple[str, ...], new: set[str],
                       means: dict[int, F64]) -> list[str]:
    """Refuse a new class the features cannot tell from another; warn when it lies
    closer to one than the classes' own spread. ``means``: exact class means (memory)."""
    mu = np.stack([means[c] if c in means else feat[y == c].mean(axis=0)
                   for c in range(len(names))])
    spread = feat.std(axis=0)
    spread[spread == 0] = 1.0
    u = mu / spread
    resid = (feat - mu[y]) / spread
    within = float(np.sqrt(np.mean(resid**2)))
    warnings = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            if names[a] not in new and names[b] not in new:
                continue
            rms = float(np.sqrt(np.mean((u[a] - u[b]) ** 2)))
            if rms < within:
                warnings.append(
                    f"classes {names[a]!r} and {names[b]!r} lie closer together ({rms:.2f}) "
                    f"than a class's own spread ({within:.2f}); expect confusions"
                )
            if rms < SAME_CLASS_RMS:
                raise RecalibrationError(
                    f"classes {names[a]!r} and {names[b]!r} cannot be told apart "
                    f"(their shots give the same features, RMS difference {rms:.1e}); "
                    "record the new material again or drop one label"
                )
    return warnings


def _loo(fit: HeadFit, feat: F64, y: I64, k: int, is_shot: npt.NDArray[np.bool_],
         weight: F64 | None) -> tuple[I64, str, dict[str, int]]:
    """Held-out prediction of every shot: exact leave-one-out (warm-started refits of the
    chosen model) up to _LOO_MAX shots, otherwise the λ search's k-fold predictions."""
    idx = np.flatnonzero(is_shot)
    pred = np.full(len(y), -1, np.int64)
    counts = np.bincount(y, minlength=k)
    if fit.method == "prototype":
        for i in idx:
            if counts[y[i]] < 2:
                continue
            keep = np.arange(len(y)) != i
            h = fit_prototype_head(feat[keep], y[keep], k, fit.head.graph_classes)
            pred[i] = int(h.head.logits(feat[i : i + 1]).argmax())
        return pred, "leave-one-out", {}
    if len(idx) > _LOO_MAX and fit.cv_pred is not None:
        pred[idx] = fit.cv_pred[idx]
        n_folds = fit.cv[0]["folds"] if fit.cv else 0
        return pred, f"{n_folds}-fold cross-validation (more than {_LOO_MAX} shots)", {}
    lam = float(fit.regularisation["l2"])
    head = fit.head
    u = (feat - head.mean) / head.scale
    # The row space of all samples contains every leave-one-out problem's: the refits are
    # exact in those r ≤ N coordinates, warm-started from the full fit.
    proj = Projection.of(u)
    z = proj(u)
    init = (head.weight.astype(np.float64) @ proj.basis, head.bias.astype(np.float64))
    refits = {"refits": 0, "converged": 0}
    for i in idx:
        if counts[y[i]] < 2:
            continue
        keep = np.arange(len(y)) != i
        w = None if weight is None else weight[keep]
        r = fit_logreg(z[keep], y[keep], k, lam, sample_weight=w, init=init,
                       tol=_LOO_TOL, max_iter=_LOO_ITER)
        pred[i] = int((z[i] @ r.weight.T + r.bias).argmax())
        refits["refits"] += 1
        refits["converged"] += int(r.converged)
    return pred, "leave-one-out", refits


def _parent_report(pmeta: BundleMetadata) -> dict[str, Any]:
    """What a recalibrated bundle keeps of its parent's report. The quantization stays
    because the parent's graph still runs: the runtime reads it to tell whether this
    CPU's int8 kernels saturate on it (``tactedge.runtime.saturation``)."""
    return {k: pmeta.report[k] for k in ("accuracy", "latency_ms", "size_bytes", "quantization")
            if k in pmeta.report}


def _report_accuracy(pred: I64, y: I64, names: tuple[str, ...], is_shot: npt.NDArray[np.bool_]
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


def memory_of(parent_data: bytes, shots: Shots, features: Features = "hidden") -> ClassMemory:
    """The class memory of labelled windows ``shots`` under the parent's graph and
    normalizer (e.g. from its training split, for a bundle that carries none)."""
    parent = Bundle.from_bytes(parent_data)
    graph = FeatureGraph.of(parent_data, parent.metadata, features)
    shots.refuse_nonfinite()
    x = _normalized(parent, shots)
    names = tuple(dict.fromkeys(shots.labels))
    labels = np.array([names.index(s) for s in shots.labels], np.int64)
    return class_memory(graph(x), labels, names, x, graph.tensor)


def recalibrate(parent_data: bytes, shots: Shots, options: Options = Options(),
                memory_from: Shots | None = None, memory: ClassMemory | None = None) -> Result:
    """Fit a new head for ``parent_data`` on ``shots``; the new bundle's bytes and a report.

    ``memory_from``: labelled windows of the parent's classes (e.g. its training split)
    from which a class memory is computed when the parent carries none; ``memory``: one
    computed before (:func:`memory_of`). Either replaces the parent's own.
    """
    t0 = time.perf_counter()
    if options.mode not in MODES:
        raise ConfigError(f"mode must be one of {MODES}, got {options.mode!r}")
    if options.method not in ("auto", "logreg", "prototype"):
        raise ConfigError(f"method must be auto, logreg or prototype, got {options.method!r}")
    parent = Bundle.from_bytes(parent_data)
    pmeta = parent.metadata
    shots.refuse_nonfinite()
    graph = FeatureGraph.of(parent_data, pmeta, options.features)
    if memory is None:
        memory = pmeta.class_memory
    if memory_from is not None:
        memory = memory_of(parent_data, memory_from, options.features)
    fits = memory is not None and memory.dim == graph.dim and memory.tensor in (None,
                                                                                graph.tensor)
    if memory is not None and not fits and options.fit_head:
        memory = None  # fitted on other features: unusable here (a drift refit reads only
        # the memory's taxel levels: it uses it, and carries it only where it fits)

    normalization, contact, drift_report = pmeta.normalization, pmeta.contact, None
    if options.drift != "none":
        if memory is None:
            raise RecalibrationError("a drift refit needs class memory (--memory-from)")
        normalization, drift_report = refit_normalization(
            pmeta.normalization, shots.raw, shots.labels, memory, scales=options.drift == "auto")
        x = _normalized(parent, shots, normalization)
        gate = refit_gate(pmeta.contact_gate, x)
        contact = None if gate is None else plain_json(gate.to_dict())
        drift_report["gate_threshold"] = {
            "old": None if pmeta.contact_gate is None else pmeta.contact_gate.frame_threshold,
            "new": None if gate is None else gate.frame_threshold}
    else:
        x = _normalized(parent, shots)
    warnings = _shot_warnings(parent, shots, x)
    feat = graph(x)
    if not np.isfinite(feat).all():
        i = int(np.flatnonzero(~np.isfinite(feat).all(axis=1))[0])
        raise ShotError(f"{shots.describe(i)} gives non-finite features")
    if not options.fit_head:
        return _drift_only(parent_data, parent, shots, x, normalization, contact, drift_report,
                           warnings, t0, _carried(memory if fits else None, graph.tensor,
                                                  pmeta))

    shot_names = list(dict.fromkeys(shots.labels))
    names, from_memory = _label_set(options.mode, pmeta.class_names, shot_names, memory)
    if len(names) < 2:
        raise RecalibrationError(
            f"a head needs at least two classes; the shots name only {shot_names}"
        )
    y_shot = np.array([names.index(s) for s in shots.labels], np.int64)
    feats, ys = [feat], [y_shot]
    if from_memory:
        assert memory is not None
        rng = np.random.default_rng(options.seed)
        m = options.memory_per_class
        for c in from_memory:
            j = memory.class_names.index(c)
            draw = memory.mean[j] + memory.std * rng.standard_normal((m, memory.dim))
            feats.append(draw.astype(np.float64))
            ys.append(np.full(m, names.index(c), np.int64))
    all_feat = np.concatenate(feats)
    y = np.concatenate(ys)
    is_shot = np.zeros(len(y), bool)
    is_shot[: len(y_shot)] = True
    new = set(names) - (set(pmeta.class_names) - set(shot_names)) if options.mode != "fresh" \
        else set(names)
    exact = {}
    if memory is not None:
        exact = {names.index(c): memory.mean[memory.class_names.index(c)].astype(np.float64)
                 for c in from_memory}
    warnings += _refuse_indistinct(all_feat, y, names, new, exact)

    counts = np.bincount(y_shot, minlength=len(names))
    shot_min = int(counts[counts > 0].min())
    method = options.method
    if method == "auto":
        method = "logreg" if shot_min >= 2 or from_memory else "prototype"
    weight = None
    if method == "logreg" and options.balance:
        # One shot of a new material against 10 memory samples of each known one would
        # otherwise count a tenth as much: each class gets the same total weight.
        per = np.bincount(y, minlength=len(names)).astype(np.float64)
        weight = 1.0 / (len(names) * per[y])
    fit = (fit_linear_head(all_feat, y, len(names), pmeta.graph_classes, weight=weight)
           if method == "logreg" else fit_prototype_head(all_feat, y, len(names),
                                                         pmeta.graph_classes))
    if not fit.convergence["converged"]:
        warnings.append(
            f"the solver stopped after {fit.convergence['iterations']} iterations without "
            f"converging (gradient {fit.convergence['grad_max']:.2e}); the head may be poor"
        )
    head = replace(fit.head, input=graph.features, tensor=graph.tensor)
    pred, how, refits = _loo(fit, all_feat, y, len(names), is_shot, weight)
    if refits and refits["converged"] < refits["refits"]:
        warnings.append(f"{refits['refits'] - refits['converged']} of {refits['refits']} "
                        "leave-one-out refits stopped before converging")
    acc = _report_accuracy(pred, y, names, is_shot)

    new_memory = _merge_memory(memory, all_feat[is_shot], y_shot, names, from_memory, x)
    lineage = {
        "parent": {"sha256": integrity.file_digest(parent_data),
                   "format_version": pmeta.format_version,
                   "classes": len(pmeta.class_names)},
        "shots": {"sha256": shots.digest(), "source": shots.source, "windows": len(shots)},
        "mode": options.mode,
        "k": {"min": shot_min, "max": int(counts.max()), "per_class": shots.counts()},
        "method": method,
        "regularisation": fit.regularisation,
        "features": graph.features,
    }
    parent_prov = {k: v for k, v in pmeta.provenance.items() if k != "lineage"}
    changed = {
        "added": [c for c in names if c not in pmeta.class_names],
        "removed": [c for c in pmeta.class_names if c not in names],
        "refitted": [c for c in names if c in pmeta.class_names and c in shot_names],
        "kept_from_memory": from_memory,
        "head": f"{method} on {graph.features} [{graph.dim}] (was: "
                + ("the graph's own head" if pmeta.head_model is None
                   else f"{pmeta.head_model.fit.get('method', '?')} head") + ")",
    }
    report = {
        **acc,
        "held_out_method": how,
        "held_out_refits": refits,
        "method": method,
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
    }
    meta = replace(
        pmeta,
        normalization=normalization,
        contact=contact,
        class_names=names,
        format_version=2,
        head=head.to_dict(),
        memory=None if new_memory is None else new_memory.to_dict(),
        provenance={**parent_prov, "method": f"recalibrated ({method})", "lineage": lineage},
        report={"recalibration": plain_json(report),
                "parent": _parent_report(pmeta)},
    )
    data = bundle_bytes(graph.data, meta)
    report["seconds"] = round(time.perf_counter() - t0, 3)
    report["size_bytes"] = {"parent": len(parent_data), "new": len(data)}
    return Result(data=data, metadata=meta, report=report)


def _merge_memory(old: ClassMemory | None, feat: F64, y: I64, names: tuple[str, ...],
                  from_memory: list[str], x: npt.NDArray[np.float32]) -> ClassMemory | None:
    """The new bundle's memory: shot means for classes with shots, the old memory's
    entries for the others; the old pooled std when there was one."""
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
                level[c] = x[y == c].mean(axis=(0, 1), dtype=np.float64)
                spread[c] = x[y == c].std(axis=1, dtype=np.float64).mean(axis=0)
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
    if old is not None:
        std = old.std
    else:
        resid = feat - mean[y]
        dof = len(y) - int((counts > 0).sum())
        std = (np.sqrt((resid**2).sum(axis=0) / dof) if dof > 0 else feat.std(axis=0))
    return ClassMemory(names, mean, std.astype(np.float32), tuple(count), level, spread)


def _carried(memory: ClassMemory | None, tensor: str, pmeta: BundleMetadata
             ) -> ClassMemory | None:
    """``memory`` (of the graph tensor ``tensor``) with its tensor named, if a bundle with
    the parent's head can carry it; else None."""
    if memory is None:
        return None
    named = replace(memory, tensor=memory.tensor or tensor)
    head = pmeta.head_model
    if head is not None and named.tensor != head.tensor:
        return None
    return named


def _drift_only(parent_data: bytes, parent: Bundle, shots: Shots,
                x: npt.NDArray[np.float32], normalization: dict[str, Any],
                contact: dict[str, Any] | None, drift: dict[str, Any] | None,
                warnings: list[str], t0: float, memory: ClassMemory | None = None) -> Result:
    """A new bundle whose only change is the normalizer and gate: the parent's head kept;
    it carries ``memory`` (the one the refit used, on the features of the bundle's head)
    or else the parent's."""
    if drift is None:
        raise RecalibrationError("nothing to do: no head fit and no drift refit asked for")
    pmeta = parent.metadata
    names = pmeta.class_names
    lab = np.array(shots.labels)
    known = np.isin(lab, names)
    meta = replace(
        pmeta,
        normalization=normalization,
        contact=contact,
        format_version=2,
        # features unchanged: the memory in the parent's normalized units still holds
        memory=pmeta.memory if memory is None else memory.to_dict(),
        provenance={**{k: v for k, v in pmeta.provenance.items() if k != "lineage"},
                    "lineage": {
                        "parent": {"sha256": integrity.file_digest(parent_data),
                                   "format_version": pmeta.format_version,
                                   "classes": len(names)},
                        "shots": {"sha256": shots.digest(), "source": shots.source,
                                  "windows": len(shots)},
                        "mode": "drift", "k": {"per_class": shots.counts()},
                        "method": "normalizer refit", "regularisation": None}},
        report={"recalibration": plain_json({"drift": drift}),
                "parent": _parent_report(pmeta)},
    )
    data = bundle_bytes(parent_data, meta)
    accuracy: dict[str, Any] = {}
    if known.any():
        idx = np.array([names.index(s) for s in lab[known]])
        before = parent.run(_normalized(parent, shots)[known][:, None])[0]
        after = Bundle.from_bytes(data).run(x[known][:, None])[0]
        accuracy = {"shots_accuracy_before": round(float((before.argmax(1) == idx).mean()), 4),
                    "shots_accuracy_after": round(float((after.argmax(1) == idx).mean()), 4)}
    report = {"mode": "drift", "method": "normalizer refit", "drift": drift, **accuracy,
              "classes": len(names), "shots": len(shots), "warnings": warnings,
              "seconds": round(time.perf_counter() - t0, 3),
              "size_bytes": {"parent": len(parent_data), "new": len(data)}}
    return Result(data=data, metadata=meta, report=report)
