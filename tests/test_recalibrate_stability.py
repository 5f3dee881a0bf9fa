"""Numerical stability of the head fitting on stiff and extreme cases (issue 11, item 6).

Each case must end in a finite, loadable head (or a clear refusal), with the solver's
convergence reported rather than assumed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from recal_fixtures import class_windows
from runtime_bundles import make_metadata, model_bytes

from tactedge.errors import RecalibrationError, ShotError
from tactedge.recalibrate import Options, Shots, recalibrate
from tactedge.recalibrate.heads import fit_linear_head, fit_prototype_head
from tactedge.recalibrate.logreg import Projection, fit_logreg
from tactedge.runtime.bundle import Bundle

LABELS = ["oak", "felt", "steel", "foam"]


def _parent() -> bytes:
    return model_bytes(make_metadata(dim=8, classes=3))


def _emb(k: int = 4, n: int = 5, d: int = 16, seed: int = 0, sep: float = 3.0
         ) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    mu = rng.normal(0, sep, (k, d))
    y = np.repeat(np.arange(k), n)
    return mu[y] + rng.normal(0, 1, (k * n, d)), y


def _accuracy(head: object, e: np.ndarray, y: np.ndarray) -> float:
    return float((head.logits(e).argmax(1) == y).mean())  # type: ignore[attr-defined]


def _load(data: bytes) -> Bundle:
    b = Bundle.from_bytes(data)
    logits, _ = b.run(np.zeros((2, 1, 20, 16), np.float32))
    assert np.isfinite(logits).all()
    return b


def test_one_shot_per_class_uses_the_prototype_head_and_loads() -> None:
    r = recalibrate(_parent(), class_windows(LABELS, 1), Options(mode="fresh"))
    assert r.report["method"] == "prototype"
    assert r.report["held_out_accuracy"] is None  # nothing to hold out with one shot
    b = _load(r.data)
    assert b.metadata.class_names == tuple(LABELS)
    test = class_windows(LABELS, 3, seed=5)
    from tactedge.runtime.classifier import Classifier

    logits, _ = Classifier(b).predict(test.raw)
    assert (np.array(LABELS)[logits.argmax(1)] == np.array(test.labels)).mean() >= 0.75


def test_identical_shots_give_a_finite_converged_head() -> None:
    one = class_windows(LABELS, 1)
    raw = np.repeat(one.raw, 3, axis=0)
    shots = Shots(raw, tuple(s for s in one.labels for _ in range(3)))
    r = recalibrate(_parent(), shots, Options(mode="fresh", method="logreg"))
    assert r.report["convergence"]["converged"] is True
    assert any("near-duplicate" in w for w in r.report["warnings"])
    _load(r.data)


def test_a_constant_dimension_is_kept_at_zero_and_the_fit_is_finite() -> None:
    e, y = _emb()
    e[:, 3] = 42.0
    fit = fit_linear_head(e, y, 4, graph_classes=4)
    assert fit.regularisation["constant_dims"] == 1
    assert fit.convergence["converged"]
    assert np.isfinite(fit.head.weight).all() and fit.head.weight[:, 3].max() == 0.0
    assert _accuracy(fit.head, e, y) == 1.0


def test_near_collinear_classes_converge_and_are_reported() -> None:
    e, y = _emb(k=3, sep=1.0)
    e[y == 2] = e[y == 1] + 1e-2 * np.random.default_rng(3).normal(0, 1, e[y == 1].shape)
    fit = fit_linear_head(e, y, 3, graph_classes=3)
    assert fit.convergence["converged"], fit.convergence
    assert np.isfinite(fit.head.weight).all()
    # the distinct class is still told apart
    assert (fit.head.logits(e[y == 0]).argmax(1) == 0).all()


def test_a_new_class_equal_to_a_known_one_is_refused() -> None:
    shots = class_windows(["oak", "felt"], 3)
    copy = Shots(np.concatenate([shots.raw, shots.raw[:3]]),
                 shots.labels + ("oak-again",) * 3)
    with pytest.raises(RecalibrationError, match="cannot be told apart"):
        recalibrate(_parent(), copy, Options(mode="fresh"))


def test_a_new_class_equal_to_a_class_in_memory_is_refused_and_old_classes_keep() -> None:
    first = recalibrate(_parent(), class_windows(LABELS, 4), Options(mode="fresh"))
    parent = first.data
    oak = [i for i, s in enumerate(class_windows(LABELS, 4).labels) if s == "oak"]
    same = Shots(class_windows(LABELS, 4).raw[oak], ("cork",) * len(oak))
    with pytest.raises(RecalibrationError, match="cannot be told apart"):
        recalibrate(parent, same, Options(mode="add"))
    # a genuinely new class is added without flipping the memory's own class means
    r = recalibrate(parent, class_windows(["cork"], 4, seed=9), Options(mode="add"))
    b = _load(r.data)
    mem = Bundle.from_bytes(parent).metadata.class_memory
    assert mem is not None
    head = b.metadata.head_model
    assert head is not None
    assert list(head.logits(mem.mean).argmax(1)) == list(range(len(LABELS)))


def test_huge_magnitude_embeddings_stay_finite() -> None:
    e, y = _emb()
    e = e * 1e30 + 1e31
    for fitter in (fit_linear_head, fit_prototype_head):
        fit = fitter(e, y, 4, graph_classes=4)
        assert np.isfinite(fit.head.weight).all() and np.isfinite(fit.head.bias).all()
        z = fit.head.logits(e.astype(np.float32))
        assert np.isfinite(z).all()
        assert _accuracy(fit.head, e.astype(np.float32), y) == 1.0


def test_more_classes_than_shots() -> None:
    parent = recalibrate(_parent(), class_windows(LABELS, 3), Options(mode="fresh")).data
    r = recalibrate(parent, class_windows(["cork"], 1, seed=4), Options(mode="add"))
    assert r.metadata.num_classes == 5 and r.report["shots"] == 1
    _load(r.data)


def test_a_single_class_is_refused_in_a_fresh_label_set() -> None:
    with pytest.raises(RecalibrationError, match="at least two classes"):
        recalibrate(_parent(), class_windows(["oak"], 3), Options(mode="fresh"))


def test_a_nan_in_a_recorded_sample_is_refused_naming_it() -> None:
    shots = class_windows(LABELS, 2)
    raw = shots.raw.astype(np.float32)
    raw[5, 7, 2] = np.nan
    with pytest.raises(ShotError, match=r"sample 5 \('steel'\).*step 7, taxel 2"):
        recalibrate(_parent(), replace(shots, raw=raw), Options(mode="fresh"))


def test_unequal_shots_and_the_report_names_convergence() -> None:
    shots = class_windows(LABELS, [1, 2, 5, 8])
    r = recalibrate(_parent(), shots, Options(mode="fresh", method="logreg"))
    conv = r.report["convergence"]
    assert conv["solver"] == "L-BFGS" and conv["converged"] and conv["iterations"] > 0
    assert r.metadata.provenance["lineage"]["k"]["per_class"] == dict(zip(LABELS, [1, 2, 5, 8],
                                                                              strict=True))


def test_the_solver_reports_non_convergence_instead_of_assuming_it() -> None:
    e, y = _emb(k=3, d=40, sep=0.5)
    z = Projection.of(e)(e)
    r = fit_logreg(z, y, 3, 1e-6, max_iter=2)
    assert not r.converged and r.iterations == 2 and r.grad_max > 1e-5


def test_logreg_reaches_the_optimum_gradient_zero() -> None:
    e, y = _emb(k=3, d=6)
    r = fit_logreg(e, y, 3, 0.1, tol=1e-8, max_iter=2000)
    assert r.converged and r.grad_max <= 1e-8
    # any perturbation raises the objective: it is the minimum
    from tactedge.recalibrate.logreg import _objective

    onehot = np.eye(3)[y]
    w = np.full(len(y), 1 / len(y))
    theta = np.concatenate([r.weight.ravel(), r.bias])
    f0, _ = _objective(theta, e, onehot, 0.1, w)
    rng = np.random.default_rng(0)
    for _ in range(5):
        f1, _ = _objective(theta + 1e-3 * rng.normal(size=theta.shape), e, onehot, 0.1, w)
        assert f1 > f0
