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

from tactedge.errors import (
    BundleError,
    ConfigError,
    PreprocessError,
    RecalibrationError,
    ShotError,
)
from tactedge.recalibrate.blas import single_threaded
from tactedge.recalibrate.drift import refit_gate, refit_normalization
from tactedge.recalibrate.heads import (
    Anchor,
    HeadFit,
    fit_linear_head,
    fit_prototype_head,
)
from tactedge.recalibrate.logreg import Projection, fit_logreg
from tactedge.recalibrate.shots import WHOLE_WINDOW, Shots, problems
from tactedge.recalibrate.writer import bundle_bytes
from tactedge.runtime import integrity, onnx_props
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.features import FeatureGraph, Features
from tactedge.runtime.head import ClassMemory
from tactedge.runtime.memory import class_memory, level_and_spread, pooled_std
from tactedge.runtime.metadata import BundleMetadata, plain_json

__all__ = ["MODES", "Options", "Result", "class_memory", "memory_from_dataset", "memory_of",
           "recalibrate"]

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
    memory_per_shot_class: int = 3  # ... and per class that has shots (beside them)
    memory_spread: float = 1.0  # the draws' spread × the memory's std
    seed: int = 0
    drift: Drift = "none"  # refit the normalizer: offsets, or "auto" (scales too, given data)
    fit_head: bool = True  # False: only the normalizer and gate (drift) change
    drift_today: bool = False  # drift refit exact for the recording's day (not other days)
    balance: bool = True  # logistic regression weighs every class alike, whatever its shots
    toward_parent: bool = True  # L2-SP: known classes' rows pulled toward the parent's head
    memory_share: float = 0.5  # of a class with shots, the weight its memory draws carry
    accept_worse: bool = False  # write a candidate that scores below the parent (--force)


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
        keep = np.arange(len(y)) != i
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


# A new head may cost the known classes this much on the memory's draws (--add must
# make room for the new ones); more is refused like a worse head on the shots.
KNOWN_LOSS_MAX = 0.02
_KNOWN_DRAWS = 50  # fresh memory draws per known class for the known classes' estimate


# More than this share of the shots out of contact (as the parent sees them): a drift
# refit would match idle frames to touches, and is refused.
IDLE_SHARE_MAX = 0.5


# A sliding touch's texture: a shot whose temporal spread is under this share of its
# class's in the memory is no touch (idle frames are the sensor's noise only).
TEXTURE_SHARE_MIN = 0.25


def _refuse_idle(parent: Bundle, shots: Shots, x: npt.NDArray[np.float32],
                 memory: ClassMemory | None) -> None:
    """Refuse a drift refit on a recording mostly out of contact. The texture's spread
    is the test where the memory has it: unlike the gate's level it does not move with
    the offsets the refit is there to find (a replaced skin's touches pass)."""
    if memory is not None and memory.spread is not None:
        ref = np.array([float(np.median(memory.spread[memory.class_names.index(c)]))
                        if c in memory.class_names else np.nan for c in shots.labels])
        seen = np.median(x.std(axis=1), axis=1)
        in_contact = ~(seen < TEXTURE_SHARE_MIN * ref)  # a class the memory lacks passes
    else:
        gate = parent.metadata.contact_gate
        if gate is None:
            return
        stat = gate.frame_statistic(x)  # [N, L]
        in_contact = (stat > gate.frame_threshold).mean(axis=1) >= WHOLE_WINDOW
    idle = 1.0 - float(in_contact.mean())
    if idle > IDLE_SHARE_MAX:
        raise ShotError(
            f"{idle:.0%} of the {len(shots)} shots are not in contact for the whole window "
            "(the bundle's contact gate): a drift refit needs touches, not idle frames — "
            "record with `tactedge record --touches` (docs/recording.md)")


def _weights(y: I64, is_shot: npt.NDArray[np.bool_], k: int, options: Options) -> F64 | None:
    """Per-sample weights (sum 1). Balanced: every class the same total, whatever its
    shots; within a class with shots and memory draws, the draws carry ``memory_share``."""
    if not options.balance:
        return None
    w = np.zeros(len(y))
    for c in range(k):
        shot, mem = (y == c) & is_shot, (y == c) & ~is_shot
        share = options.memory_share if shot.any() and mem.any() else (0.0 if shot.any()
                                                                       else 1.0)
        if shot.any():
            w[shot] = (1 - share) / shot.sum()
        if mem.any():
            w[mem] = share / mem.sum()
    out: F64 = w / w.sum()
    return out


def _parent_head(parent_data: bytes, pmeta: BundleMetadata, graph: FeatureGraph
                 ) -> tuple[F64, F64] | None:
    """The parent's head as a linear map ``(weight [K_parent, D], bias)`` of the features
    fitted on; None where it is none (a prototype head, or features below a non-linear
    layer)."""
    head = pmeta.head_model
    if head is not None:
        if head.kind != "linear" or head.tensor != graph.tensor:
            return None
        w = head.weight.astype(np.float64) / head.scale.astype(np.float64)
        b = head.bias.astype(np.float64) - w @ head.mean.astype(np.float64)
    else:
        try:
            if onnx_props.last_layer_input(parent_data, "logits") != graph.tensor:
                return None
            w32, b32 = onnx_props.dense_layer(parent_data, "logits")
        except BundleError:
            return None
        w, b = w32.astype(np.float64), b32.astype(np.float64)
    if w.shape != (len(pmeta.class_names), graph.dim):
        return None
    return w, b


def _anchor(parent_head: tuple[F64, F64] | None, pmeta: BundleMetadata,
            names: tuple[str, ...]) -> Anchor | None:
    """The parent's head with rows in ``names``' order (zero for classes it does not
    know); None without a linear parent head or a class in common."""
    if parent_head is None or not any(c in pmeta.class_names for c in names):
        return None
    w, b = parent_head
    weight = np.zeros((len(names), w.shape[1]))
    bias = np.zeros(len(names))
    known = np.array([c in pmeta.class_names for c in names])
    for i, c in enumerate(names):
        if known[i]:
            j = pmeta.class_names.index(c)
            weight[i], bias[i] = w[j], b[j]
    return Anchor(weight, bias, known)


def _parent_logits(parent: Bundle, x: npt.NDArray[np.float32]) -> F64:
    """The parent bundle's own logits of the normalized shots ``x`` (its classes)."""
    out = [parent.run(x[i:i + 64][:, None])[0] for i in range(0, len(x), 64)]
    return np.concatenate(out).astype(np.float64)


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


def _known_estimate(head: Any, memory: ClassMemory, from_memory: list[str],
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


def memory_of(parent_data: bytes, shots: Shots, features: Features = "hidden",
              days: npt.ArrayLike | None = None) -> ClassMemory:
    """The class memory of labelled windows ``shots`` under the parent's graph and
    normalizer (e.g. from its training split, for a bundle that carries none); ``days``:
    each window's recording day or session, for the memory's ``day_spread``."""
    parent = Bundle.from_bytes(parent_data)
    graph = FeatureGraph.of(parent_data, parent.metadata, features)
    shots.refuse_nonfinite()
    x = _normalized(parent, shots)
    names = tuple(dict.fromkeys(shots.labels))
    labels = np.array([names.index(s) for s in shots.labels], np.int64)
    return class_memory(graph(x), labels, names, x, graph.tensor, days)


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


def recalibrate(parent_data: bytes, shots: Shots, options: Options = Options(),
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
    x_parent = _normalized(parent, shots)
    # The shots are checked as the parent sees them, whatever the refit makes of them: a
    # normalizer refitted on a recording out of contact would call that recording contact.
    warnings = _shot_warnings(parent, shots, x_parent)
    if options.drift != "none":
        _refuse_idle(parent, shots, x_parent, memory)
        if memory is None:
            raise RecalibrationError("a drift refit needs class memory (--memory-from)")
        normalization, drift_report = refit_normalization(
            pmeta.normalization, shots.raw, shots.labels, memory, scales=options.drift == "auto",
            carry_over=not options.drift_today)
        x = _normalized(parent, shots, normalization)
        gate = refit_gate(pmeta.contact_gate, x)
        contact = None if gate is None else plain_json(gate.to_dict())
        drift_report["gate_threshold"] = {
            "old": None if pmeta.contact_gate is None else pmeta.contact_gate.frame_threshold,
            "new": None if gate is None else gate.frame_threshold}
    else:
        x = x_parent
    feat = graph(x)
    if not np.isfinite(feat).all():
        i = int(np.flatnonzero(~np.isfinite(feat).all(axis=1))[0])
        raise ShotError(f"{shots.describe(i)} gives non-finite features")
    if not options.fit_head:
        return _drift_only(parent_data, parent, shots, x, normalization, contact, drift_report,
                           warnings, t0, _carried(memory if fits else None, graph.tensor,
                                                  pmeta), options.accept_worse)

    shot_names = list(dict.fromkeys(shots.labels))
    names, from_memory = _label_set(options.mode, pmeta.class_names, shot_names, memory)
    if len(names) < 2:
        raise RecalibrationError(
            f"a head needs at least two classes; the shots name only {shot_names}"
        )
    y_shot = np.array([names.index(s) for s in shots.labels], np.int64)
    feats, ys = [feat], [y_shot]
    # The memory stands in for the training windows of every known class it holds — those
    # with shots too: a class's few shots of one day then refine what training knew of it
    # instead of replacing it.
    drawn: list[str] = []
    if memory is not None:
        rng = np.random.default_rng(options.seed)
        drawn = [c for c in names if c in memory.class_names
                 and (c in from_memory or options.memory_share > 0)]
        for c in drawn:
            j = memory.class_names.index(c)
            m = (options.memory_per_class if c in from_memory
                 else options.memory_per_shot_class)
            draw = memory.mean[j] + (options.memory_spread * memory.std
                                     * rng.standard_normal((m, memory.dim)))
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
    if method == "auto":  # what --help and the docs promise
        method = "logreg" if shot_min >= 2 else "prototype"
    weight = _weights(y, is_shot, len(names), options) if method == "logreg" else None
    parent_head = _parent_head(parent_data, pmeta, graph)
    anchor = _anchor(parent_head, pmeta, names) if options.toward_parent else None
    fit = (fit_linear_head(all_feat, y, len(names), pmeta.graph_classes, weight=weight,
                           anchor=anchor, holdable=is_shot)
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
    parent_logits = (feat @ parent_head[0].T + parent_head[1]
                     if parent_head is not None and options.drift == "none"
                     else _parent_logits(parent, x_parent))
    against = _against_parent(pred[is_shot], y_shot, parent_logits, names, pmeta.class_names)
    if memory is not None and from_memory:
        against["known_classes"] = _known_estimate(head, memory, from_memory, names, anchor,
                                                   options.seed + 1)
    refusal = _worse(against)
    if refusal and not options.accept_worse:
        raise RecalibrationError(f"the new head would be worse than the parent: {refusal}; "
                                 "nothing written (--force writes it anyway)")
    if refusal:
        warnings.append(f"written although worse than the parent (--force): {refusal}")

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
        "against_parent": against,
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
                warnings: list[str], t0: float, memory: ClassMemory | None = None,
                accept_worse: bool = False) -> Result:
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
        if accuracy["shots_accuracy_after"] < accuracy["shots_accuracy_before"]:
            why = (f"the refitted normalizer scores {accuracy['shots_accuracy_after']:.1%} of "
                   f"{int(known.sum())} shots against the parent's "
                   f"{accuracy['shots_accuracy_before']:.1%}")
            if not accept_worse:
                raise RecalibrationError(f"the drift refit would be worse than the parent: "
                                         f"{why}; nothing written (--force writes it anyway)")
            warnings = [*warnings, f"written although worse than the parent (--force): {why}"]
    report = {"mode": "drift", "method": "normalizer refit", "drift": drift, **accuracy,
              "classes": len(names), "shots": len(shots), "warnings": warnings,
              "seconds": round(time.perf_counter() - t0, 3),
              "size_bytes": {"parent": len(parent_data), "new": len(data)}}
    return Result(data=data, metadata=meta, report=report)
