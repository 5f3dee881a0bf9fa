"""Multinomial logistic regression with L2, solved by L-BFGS on numpy.

The objective, on standardised features ``x: [N, D]`` and labels ``y: [N]``::

    f(W, b) = mean_i CE(softmax(W x_i + b), y_i) + λ/2 ‖W‖² + λ_b/2 ‖b‖²

is smooth and strongly convex, so a quasi-Newton method converges to the one
optimum. With few shots ``N ≪ D``: the optimal ``W`` lies in the row space of
``x`` (the gradient of the data term does, and the L2 term keeps nothing
outside it), so the fit is done exactly in ``r = rank(x) ≤ N`` coordinates
``z = x V`` from one thin SVD, and mapped back ``W = A Vᵀ``. A 36-class,
5-shot problem in D = 2048 becomes one of 180 × 36 parameters.

Convergence is checked, not assumed: :class:`FitResult` says whether the
gradient's max-norm fell below ``tol`` and after how many iterations, and the
recalibration report carries it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["FitResult", "Projection", "fit_logreg", "log_loss", "prototype_init"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
_HISTORY = 12  # L-BFGS memory
_BIAS_L2 = 1e-4  # × λ: keeps the bias (shift-invariant under softmax) determined


@dataclass(frozen=True)
class Projection:
    """``z = x · basis``; the row space of the features the head is fitted on."""

    basis: F64  # [D, r], orthonormal columns

    @classmethod
    def of(cls, x: F64, rtol: float = 1e-10) -> Projection:
        _, s, vt = np.linalg.svd(x, full_matrices=False)
        keep = s > rtol * (s[0] if s.size else 0.0)
        if not keep.any():  # every feature zero: one direction, nothing to learn on it
            keep[:1] = True
        return cls(np.ascontiguousarray(vt[keep].T))

    def __call__(self, x: F64) -> F64:
        out: F64 = x @ self.basis
        return out


@dataclass(frozen=True)
class FitResult:
    weight: F64  # [K, r] in projected coordinates
    bias: F64  # [K]
    loss: float
    grad_max: float
    iterations: int
    converged: bool


def _softmax(z: F64) -> F64:
    p: F64 = z - z.max(axis=1, keepdims=True)
    np.exp(p, out=p)
    p /= p.sum(axis=1, keepdims=True)
    return p


def log_loss(z: F64, y: I64) -> float:
    """Mean cross-entropy of logits ``z [N, K]`` against ``y``."""
    zm = z - z.max(axis=1, keepdims=True)
    lse = np.log(np.exp(zm).sum(axis=1))
    return float(np.mean(lse - zm[np.arange(len(y)), y]))


def _objective(theta: F64, x: F64, onehot: F64, lam: float | F64, w: F64,
               offset: F64 | None = None) -> tuple[float, F64]:
    n, r = x.shape
    k = onehot.shape[1]
    a = theta[: k * r].reshape(k, r)
    b = theta[k * r:]
    z = x @ a.T + b
    if offset is not None:
        z += offset
    zm = z - z.max(axis=1, keepdims=True)
    lse = np.log(np.exp(zm).sum(axis=1))
    nll = lse - (zm * onehot).sum(axis=1)
    # lam: one λ, or one per class row [K, 1] (the rows the parent knows held closer)
    lam_b = float(np.mean(lam))
    f = (float(w @ nll) + 0.5 * float((lam * a * a).sum())
         + 0.5 * lam_b * _BIAS_L2 * float(b @ b))
    g = (_softmax(z) - onehot) * w[:, None]  # [N, K]
    ga = g.T @ x + lam * a
    gb = g.sum(axis=0) + lam_b * _BIAS_L2 * b
    return f, np.concatenate([ga.ravel(), gb])


def prototype_init(x: F64, y: I64, k: int) -> tuple[F64, F64]:
    """``(A [K, r], b [K])``: the nearest-class-mean rule as logits, ``a_k = μ_k``,
    ``b_k = −‖μ_k‖²/2`` (an LDA with identity covariance), scaled to unit logit spread."""
    r = x.shape[1]
    mu = np.zeros((k, r))
    for c in range(k):
        sel = y == c
        if sel.any():
            mu[c] = x[sel].mean(axis=0)
    b = -0.5 * (mu * mu).sum(axis=1)
    z = x @ mu.T + b
    spread = float(np.std(z)) or 1.0
    return mu / spread, b / spread


def fit_logreg(
    x: F64, y: I64, k: int, lam: float, *, sample_weight: F64 | None = None,
    init: tuple[F64, F64] | None = None, tol: float = 1e-5, max_iter: int = 500,
    offset: F64 | None = None, row_scale: F64 | None = None,
) -> FitResult:
    """L-BFGS (two-loop recursion, Armijo backtracking) from ``init`` (default: prototypes;
    zero with an ``offset``).

    ``x: [N, r]`` (already projected), ``y`` in ``0..k-1``. ``sample_weight`` sums to 1
    (default uniform). ``tol`` bounds the gradient's max-norm at convergence.
    ``offset [N, K]``: fixed logits the fit adds to (the parent head's, L2-SP): the
    penalty then pulls the solution toward that head instead of toward zero.
    ``row_scale [K]``: each class row's λ is ``λ · row_scale[k]``.
    """
    if lam <= 0 or not np.isfinite(lam):
        raise ValueError(f"λ must be a positive number, got {lam}")
    n, r = x.shape
    onehot = np.zeros((n, k))
    onehot[np.arange(n), y] = 1.0
    w = np.full(n, 1.0 / n) if sample_weight is None else sample_weight / sample_weight.sum()
    if init is None:
        init = (np.zeros((k, r)), np.zeros(k)) if offset is not None else prototype_init(x, y, k)
    theta = np.concatenate([init[0].ravel(), init[1]])
    lam_rows = np.full(k, lam) if row_scale is None else lam * np.asarray(row_scale, float)
    diag = _preconditioner(x, w, lam_rows)
    lam_arg: float | F64 = lam if row_scale is None else lam_rows[:, None]

    def objective(t: F64) -> tuple[float, F64]:
        return _objective(t, x, onehot, lam_arg, w, offset)

    f, g = objective(theta)
    s_hist: list[F64] = []
    y_hist: list[F64] = []
    it = 0
    converged = float(np.abs(g).max()) <= tol
    while not converged and it < max_iter:
        it += 1
        d = _direction(g, s_hist, y_hist, diag)
        slope = float(g @ d)
        if slope >= 0:  # not a descent direction (numerical trouble): restart on -g
            s_hist.clear()
            y_hist.clear()
            d, slope = -g, -float(g @ g)
        step, theta_new, f_new, g_new = _backtrack(objective, theta, d, f, slope)
        _remember(s_hist, y_hist, theta_new - theta, g_new - g)
        stalled = step < 1e-12
        theta, f, g = theta_new, f_new, g_new
        converged = float(np.abs(g).max()) <= tol
        if stalled:
            break
    kr = k * r
    return FitResult(
        weight=theta[:kr].reshape(k, r),
        bias=theta[kr:],
        loss=f,
        grad_max=float(np.abs(g).max()),
        iterations=it,
        converged=converged,
    )


def _preconditioner(x: F64, w: F64, lam_rows: F64) -> F64:
    """Diagonal preconditioner: the data term's curvature per coordinate is at most
    ~¼·mean(x_j²) (softmax), plus λ. In the projected coordinates xᵀx is diagonal, so
    this is most of the Hessian's conditioning; L-BFGS corrects the rest."""
    k = lam_rows.shape[0]
    col = (w[:, None] * x * x).sum(axis=0)
    return np.concatenate([(1.0 / (0.25 * col[None, :] + lam_rows[:, None])).ravel(),
                           np.full(k, 1.0 / (0.25 + float(np.mean(lam_rows)) * _BIAS_L2))])


def _direction(g: F64, s_hist: list[F64], y_hist: list[F64], diag: F64) -> F64:
    """Two-loop recursion: ``d = -H g`` of the L-BFGS history, scaled by ``diag``."""
    q = g.copy()
    alphas = []
    for s, yv in zip(reversed(s_hist), reversed(y_hist), strict=True):
        rho = 1.0 / float(yv @ s)
        al = rho * float(s @ q)
        alphas.append((rho, al))
        q -= al * yv
    if y_hist:
        yl = y_hist[-1]
        q *= diag * (float(s_hist[-1] @ yl) / float(yl @ (diag * yl)))
    else:
        q *= diag
    for (rho, al), s, yv in zip(reversed(alphas), s_hist, y_hist, strict=True):
        q += s * (al - rho * float(yv @ q))
    return -q


def _remember(s_hist: list[F64], y_hist: list[F64], s_vec: F64, y_vec: F64) -> None:
    """Keep the step and gradient change where the curvature is positive (the last
    :data:`_HISTORY` pairs)."""
    if float(s_vec @ y_vec) > 1e-12 * float(y_vec @ y_vec):
        s_hist.append(s_vec)
        y_hist.append(y_vec)
        if len(s_hist) > _HISTORY:
            s_hist.pop(0)
            y_hist.pop(0)


def _backtrack(objective: Callable[[F64], tuple[float, F64]], theta: F64, d: F64, f: float,
               slope: float) -> tuple[float, F64, float, F64]:
    """Armijo backtracking from a unit step: ``(step, theta, f, g)`` where it stopped."""
    step = 1.0
    while True:
        theta_new = theta + step * d
        f_new, g_new = objective(theta_new)
        if f_new <= f + 1e-4 * step * slope or step < 1e-12:
            return step, theta_new, f_new, g_new
        step *= 0.5
