"""Fitting a head on embeddings: standardisation, logistic regression with its λ chosen
on the shots, and the nearest-prototype head.

Everything here is numpy in float64 (embeddings of very large magnitude are
centred before anything is squared) and returns a :class:`tactedge.runtime.head.Head`
that the runtime applies as it is.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import RecalibrationError
from tactedge.recalibrate.logreg import FitResult, Projection, fit_logreg, log_loss, prototype_init
from tactedge.runtime.head import Head

__all__ = [
    "ANCHORED_LAMBDAS",
    "LAMBDAS",
    "PARENT",
    "Anchor",
    "HeadFit",
    "Standardizer",
    "choose_lambda",
    "fit_linear_head",
    "fit_prototype_head",
    "folds",
    "training_without",
]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
# λ grid (per-sample objective), searched by k-fold on the shots; warm-started from the largest.
LAMBDAS = (1.0, 0.1, 0.03, 0.01, 0.003, 0.001)
# λ grid of a fit toward the parent's head (L2-SP): from "the parent, barely moved" down to
# the plain grid's range; the parent itself (λ = ∞) is scored by the same folds.
ANCHORED_LAMBDAS = (10.0, 1.0, 0.1, 0.01)
PARENT = float("inf")
# L2-SP with new classes: the rows of classes the parent knows take λ × this, the new
# rows λ (L2-SP's α and β: the known decision regions move less than the new ones grow;
# 1, 10 and 100 were compared on the --add benchmark, docs/results/recalibration-days.md).
KNOWN_ROW_SCALE = 10.0
# One-sided 95 %: a refit must beat the parent's held-out predictions by this sign-test z.
GAIN_Z = 1.645
_MAX_FOLDS = 5
# A dimension whose spread is below this fraction of the typical one is constant: kept at 0.
_CONST_RTOL = 1e-6
# Shrinkage of the class means toward the grand mean, in shots (prototype head).
SHRINK = 1.0
# Cosine temperature of a 1-shot prototype head (no held-out shot to fit it on).
TAU_ONE_SHOT = 16.0


@dataclass(frozen=True)
class Standardizer:
    """``u = (e − mean) / scale`` per dimension; constant dimensions get scale 1 (u = 0)."""

    mean: F64
    scale: F64
    constant_mask: npt.NDArray[np.bool_]  # dimensions constant on the shots

    @property
    def constant(self) -> int:
        return int(self.constant_mask.sum())

    @classmethod
    def fit(cls, e: F64) -> Standardizer:
        mean = e.mean(axis=0)
        std = (e - mean).std(axis=0)
        typical = float(np.median(std[std > 0])) if (std > 0).any() else 1.0
        const = std <= _CONST_RTOL * typical
        scale = np.where(const, 1.0, std)
        # float32 at runtime: a scale below float32's range would turn u into inf
        scale = np.maximum(scale, np.finfo(np.float32).tiny * 1e6)
        return cls(mean, scale, const)

    def __call__(self, e: F64) -> F64:
        out: F64 = (e - self.mean) / self.scale
        return out


@dataclass(frozen=True)
class Anchor:
    """A linear head ``logits = h · weightᵀ + bias`` on the raw features (the parent's last
    layer, or its recalibrated head, mapped to the new label set): the point an L2-SP fit
    is pulled toward. Rows of classes the parent does not know are zero and ``known`` False."""

    weight: F64  # [K, D]
    bias: F64  # [K]
    known: npt.NDArray[np.bool_]  # [K]

    def standardised(self, std: Standardizer) -> tuple[F64, F64]:
        """The same head on ``u = (h − mean) / scale``:
        ``(weight · scale, bias + weight · mean)``."""
        return self.weight * std.scale, self.bias + self.weight @ std.mean

    def logits(self, e: F64) -> F64:
        out: F64 = e @ self.weight.T + self.bias
        return out


@dataclass(frozen=True)
class HeadFit:
    head: Head
    method: str  # "logreg" | "prototype"
    regularisation: dict[str, Any]
    convergence: dict[str, Any]
    cv: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0
    cv_pred: I64 | None = None  # held-out prediction of each sample at the chosen λ
    anchor: tuple[F64, F64] | None = None  # the L2-SP anchor on the head's standardised input
    row_scale: F64 | None = None  # per-row λ factor of the fit (L2-SP with new classes)


def folds(y: I64, k: int, seed: int = 0, holdable: npt.NDArray[np.bool_] | None = None
          ) -> list[I64]:
    """Stratified fold index of each sample: ``min(5, fewest shots of a class)`` folds.

    Classes with a single sample are never held out (no fold without them would
    know the class); an empty list means no cross-validation is possible.
    ``holdable``: only these samples are ever held out (the shots; memory draws always train).
    """
    if holdable is not None:
        y = np.where(holdable, y, -1)
    counts = np.bincount(y[y >= 0], minlength=k)
    n_folds = min(_MAX_FOLDS, int(counts[counts > 1].min()) if (counts > 1).any() else 0)
    if n_folds < 2:
        return []
    rng = np.random.default_rng(seed)
    fold = np.full(len(y), -1, np.int64)
    for c in range(k):
        idx = np.flatnonzero(y == c)
        if idx.size < 2:
            continue
        fold[rng.permutation(idx)] = np.arange(idx.size) % n_folds
    return [np.flatnonzero(fold == f) for f in range(n_folds)]


def _sign_test(parent: I64, candidate: I64, y: I64) -> float:
    """z of the paired sign test that ``candidate`` predicts the held-out samples better
    than ``parent`` (samples never held out, -1, are left out)."""
    held = candidate >= 0
    wins = int(((candidate == y) & (parent != y) & held).sum())
    losses = int(((candidate != y) & (parent == y) & held).sum())
    return 0.0 if wins + losses == 0 else (wins - losses) / float(np.sqrt(wins + losses))


def choose_lambda(
    z: F64, y: I64, k: int, weight: F64 | None = None, lambdas: tuple[float, ...] = LAMBDAS,
    offset: F64 | None = None, holdable: npt.NDArray[np.bool_] | None = None,
    known: npt.NDArray[np.bool_] | None = None, row_scale: F64 | None = None,
    group: I64 | None = None,
) -> tuple[float, list[dict[str, Any]], I64 | None]:
    """λ with the lowest held-out log-loss over :func:`folds` (ties: the larger λ), the
    table, and the held-out predictions at that λ (-1 where a sample was never held out).

    With ``offset`` (the parent's logits, L2-SP), :data:`PARENT` — the parent's head
    unchanged — is scored first on the same folds, and a refit competes only where the
    paired sign test on those held-out shots says it predicts better (z ≥ :data:`GAIN_Z`):
    shots of one day cannot show what a refit costs on other days, so a departure from
    the parent must be earned, not merely not lost. ``group``: samples that share a
    group with a held-out one (a shot's jittered copies) leave the fold's training too."""
    parts = folds(y, k, holdable=holdable)
    if not parts:
        return (PARENT if offset is not None else lambdas[len(lambdas) // 2]), [], None
    table = []
    best = (np.inf, PARENT if offset is not None else lambdas[0])
    preds: dict[float, I64] = {}
    cv = _FoldFits(z, y, k, weight, offset, known, row_scale, parts, group)
    grid = ((PARENT,) if offset is not None else ()) + tuple(lambdas)
    for lam in grid:
        loss, accuracy, pred = cv.score(lam)
        row: dict[str, Any] = {"lambda": "parent" if lam == PARENT else lam,
                               "cv_log_loss": round(loss, 5) if np.isfinite(loss) else None,
                               "cv_accuracy": accuracy, "folds": len(parts)}
        preds[lam] = pred
        if lam == PARENT:
            table.append(row)
            continue  # the fallback, not a competitor: chosen when no refit earns its place
        if offset is not None:
            z_gain = _sign_test(preds[PARENT], pred, y)
            row["gain_z"] = round(z_gain, 2)
            if z_gain < GAIN_Z:
                table.append(row)
                continue  # not shown better than the parent on the same held-out shots
        table.append(row)
        if loss < best[0] - 1e-9:
            best = (loss, lam)
    if offset is not None and best[1] not in preds:
        best = (np.inf, PARENT)
    return best[1], table, preds[best[1]]


@dataclass(eq=False)
class _FoldFits:
    """The λ search's k-fold: each fold's fit warm-starts from the previous λ's."""

    z: F64
    y: I64
    k: int
    weight: F64 | None
    offset: F64 | None
    known: npt.NDArray[np.bool_] | None
    row_scale: F64 | None
    parts: list[I64]
    group: I64 | None = None  # a held-out sample's group leaves the training with it
    inits: dict[int, tuple[F64, F64]] = field(default_factory=dict)

    def score(self, lam: float) -> tuple[float, float, I64]:
        """Held-out log-loss and accuracy at ``lam`` over the folds, and the held-out
        predictions (-1 where a sample was never held out)."""
        y = self.y
        losses, correct = [], 0
        pred = np.full(len(y), -1, np.int64)
        for f, held in enumerate(self.parts):
            logits = self._logits(lam, f, held)
            losses.append(log_loss(logits, y[held]) * len(held))
            correct += int((logits.argmax(1) == y[held]).sum())
            pred[held] = logits.argmax(1)
        n_held = sum(len(h) for h in self.parts)
        return float(sum(losses) / n_held), round(correct / n_held, 4), pred

    def _logits(self, lam: float, f: int, held: I64) -> F64:
        z, y, k, offset = self.z, self.y, self.k, self.offset
        if lam == PARENT:
            assert offset is not None
            logits: F64 = offset[held].copy()
            if self.known is not None:
                logits[:, ~self.known] = -np.inf  # the parent cannot name a new class
            return logits
        train = training_without(held, len(y), self.group)
        w = None if self.weight is None else self.weight[train]
        init = self.inits.get(f) or (
            (np.zeros((k, z.shape[1])), np.zeros(k)) if offset is not None
            else prototype_init(z[train], y[train], k))
        fit = fit_logreg(z[train], y[train], k, lam, sample_weight=w, init=init,
                         tol=1e-4, max_iter=200,
                         offset=None if offset is None else offset[train],
                         row_scale=self.row_scale)
        self.inits[f] = (fit.weight, fit.bias)
        logits = z[held] @ fit.weight.T + fit.bias
        if offset is not None:
            logits = logits + offset[held]
        return logits


def training_without(held: I64, n: int, group: I64 | None) -> npt.NDArray[np.bool_]:
    """The samples that train when ``held`` are held out (a mask): all others, less those
    that share a group with a held one (``group`` -1: a sample of no group)."""
    out = np.ones(n, bool)
    out[held] = False
    if group is not None:
        gone = np.unique(group[held])
        out &= ~np.isin(group, gone[gone >= 0])
    return out


def _check(e: F64, y: I64, k: int) -> None:
    if e.ndim != 2 or e.shape[0] != y.shape[0] or e.shape[0] == 0:
        raise RecalibrationError(f"need embeddings [N, D] for N labels, got {list(e.shape)}")
    if not np.isfinite(e).all():
        bad = int(np.flatnonzero(~np.isfinite(e).all(axis=1))[0])
        raise RecalibrationError(f"embedding of sample {bad} is not finite")
    if k < 2:
        raise RecalibrationError("a classification head needs at least two classes")
    missing = sorted(set(range(k)) - set(np.unique(y).tolist()))
    if missing:
        raise RecalibrationError(f"classes {missing} have no samples")


def fit_linear_head(
    e: F64, y: I64, k: int, graph_classes: int, *, weight: F64 | None = None,
    lam: float | None = None, tol: float = 1e-5, max_iter: int = 1000,
    anchor: Anchor | None = None, holdable: npt.NDArray[np.bool_] | None = None,
    group: I64 | None = None,
) -> HeadFit:
    """Multinomial logistic regression on standardised ``e [N, D]``; λ from
    :func:`choose_lambda` unless given. ``weight`` (sums to 1): per-sample weights.
    ``anchor``: L2-SP (Li, Grandvalet & Davoine 2018), the penalty on the distance to the
    parent's head, ``λ/2 ‖W − W₀‖²``, not on ``‖W‖``; rows of new classes have
    ``W₀ = 0`` (plain L2, as L2-SP treats a new layer). In the row space of the
    samples this is a logistic regression on ``Δ = W − W₀`` with the parent's logits as
    a fixed offset, so it is solved exactly like the plain fit. ``holdable``, ``group``:
    the samples the λ search may hold out, and what leaves the training with each."""
    t0 = time.perf_counter()
    _check(e, y, k)
    std = Standardizer.fit(e)
    u = std(e)
    proj = Projection.of(u)
    z = proj(u)
    a0 = b0 = offset = row_scale = None
    if anchor is not None:
        a0, b0 = anchor.standardised(std)
        offset = u @ a0.T + b0
        if not anchor.known.all():
            row_scale = np.where(anchor.known, KNOWN_ROW_SCALE, 1.0)
    table: list[dict[str, Any]] = []
    how = "given"
    cv_pred = None
    if lam is None:
        lam, table, cv_pred = choose_lambda(
            z, y, k, weight, ANCHORED_LAMBDAS if anchor is not None else LAMBDAS,
            offset=offset, holdable=holdable, known=None if anchor is None else anchor.known,
            row_scale=row_scale, group=group)
        how = f"{table[0]['folds']}-fold cross-validation on the shots" if table else (
            "default (too few shots per class to cross-validate)")
    if lam == PARENT:
        assert a0 is not None and b0 is not None
        fit = FitResult(np.zeros((k, z.shape[1])), np.zeros(k), float("nan"), 0.0, 0, True)
    else:
        fit = fit_logreg(z, y, k, lam, sample_weight=weight, tol=tol, max_iter=max_iter,
                         offset=offset, row_scale=row_scale)
    head = _linear_head(fit, proj, std, a0, b0, None if lam == PARENT else lam, graph_classes,
                        anchor is not None)
    return HeadFit(
        head=head,
        method="logreg",
        regularisation={"l2" if anchor is None else "l2_sp": None if lam == PARENT else lam,
                        "chosen_by": how, "rank": int(z.shape[1]),
                        "constant_dims": std.constant,
                        **({"parent_kept": lam == PARENT} if anchor is not None else {})},
        convergence={"solver": "L-BFGS", "converged": fit.converged,
                     "iterations": fit.iterations, "grad_max": fit.grad_max,
                     "tol": tol, "loss": fit.loss},
        cv=table,
        seconds=time.perf_counter() - t0,
        cv_pred=cv_pred,
        anchor=None if a0 is None or b0 is None else (a0, b0),
        row_scale=row_scale,
    )


def _linear_head(fit: FitResult, proj: Projection, std: Standardizer, a0: F64 | None,
                 b0: F64 | None, lam: float | None, graph_classes: int, toward_parent: bool
                 ) -> Head:
    """The head the runtime serves: the fit in the samples' row space brought back to
    standardised coordinates, plus the parent's head it was anchored to."""
    w_full = fit.weight @ proj.basis.T  # [K, D] in standardised coordinates
    # A dimension constant on the shots carries no evidence: exactly no change (live data
    # may vary there; rounding in the basis must not make it count).
    w_full[:, std.constant_mask] = 0.0
    bias = fit.bias
    if a0 is not None and b0 is not None:
        w_full += a0
        bias = bias + b0
    return Head(
        kind="linear",
        mean=std.mean.astype(np.float32),
        scale=std.scale.astype(np.float32),
        weight=w_full.astype(np.float32),
        bias=bias.astype(np.float32),
        graph_classes=graph_classes,
        fit={"method": "logreg", "lambda": lam,
             **({"toward": "parent"} if toward_parent else {})},
    )


def _unit(a: F64) -> F64:
    n = np.sqrt((a * a).sum(axis=-1, keepdims=True))
    out: F64 = a / np.maximum(n, 1e-300)
    return out


def _prototypes(u: F64, y: I64, k: int, shrink: float) -> F64:
    v = _unit(u)
    grand = v.mean(axis=0)
    protos = np.empty((k, u.shape[1]))
    for c in range(k):
        sel = v[y == c]
        protos[c] = (sel.sum(axis=0) + shrink * grand) / (len(sel) + shrink)
    return _unit(protos)


def fit_prototype_head(
    e: F64, y: I64, k: int, graph_classes: int, *, shrink: float = SHRINK
) -> HeadFit:
    """Nearest prototype by cosine on standardised ``e``: class means of unit vectors,
    shrunk toward the grand mean by ``shrink`` shots. The temperature is fitted by
    leave-one-out log-loss when every class has two shots or more."""
    t0 = time.perf_counter()
    _check(e, y, k)
    std = Standardizer.fit(e)
    u = std(e)
    protos = _prototypes(u, y, k, shrink)
    protos[:, std.constant_mask] = 0.0
    counts = np.bincount(y, minlength=k)
    tau, how = TAU_ONE_SHOT, "fixed (a class has a single shot)"
    if counts.min() >= 2:
        # Leave-one-out cosines: each shot against prototypes without itself.
        v = _unit(u)
        grand = v.mean(axis=0)
        sums = np.stack([v[y == c].sum(axis=0) for c in range(k)])
        cos = np.empty((len(y), k))
        for i in range(len(y)):
            s = sums.copy()
            s[y[i]] -= v[i]
            n = counts.astype(np.float64).copy()
            n[y[i]] -= 1
            p = _unit((s + shrink * grand) / (n + shrink)[:, None])
            cos[i] = p @ v[i]
        taus = np.geomspace(1.0, 100.0, 25)
        losses = [log_loss(t * cos, y) for t in taus]
        tau, how = float(taus[int(np.argmin(losses))]), "leave-one-out log-loss"
    head = Head(
        kind="cosine",
        mean=std.mean.astype(np.float32),
        scale=std.scale.astype(np.float32),
        weight=protos.astype(np.float32),
        bias=np.zeros(k, np.float32),
        graph_classes=graph_classes,
        temperature=tau,
        fit={"method": "prototype", "shrink": shrink},
    )
    return HeadFit(
        head=head,
        method="prototype",
        regularisation={"shrink": shrink, "temperature": tau, "chosen_by": how,
                        "constant_dims": std.constant},
        convergence={"solver": "closed form", "converged": True, "iterations": 0},
        seconds=time.perf_counter() - t0,
    )
