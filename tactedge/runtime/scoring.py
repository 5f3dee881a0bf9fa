"""Scores on the fixed test set: accuracy, per-class accuracy, confusion matrix, Fig. 4 plot.

Torch-free: the robot side (``tactedge eval BUNDLE``) scores bundles with it.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge._atomic import atomic_write_bytes
from tactedge.errors import ConfigError, require

__all__ = ["classification_report", "plot_confusion"]


def classification_report(
    y_true: npt.ArrayLike, y_pred: npt.ArrayLike, class_names: tuple[str, ...] | list[str]
) -> dict[str, Any]:
    """Accuracy, per-class accuracy (recall) and the confusion matrix, as plain JSON.

    ``confusion[i][j]`` counts samples of true class ``i`` predicted as ``j``;
    ``confusion_normalized`` divides each row by its count (rows of absent classes stay 0).
    """
    t = np.asarray(y_true, dtype=np.int64)
    p = np.asarray(y_pred, dtype=np.int64)
    k = len(class_names)
    if t.shape != p.shape or t.ndim != 1:
        raise ConfigError(f"y_true {t.shape} and y_pred {p.shape} must be equal 1-D shapes")
    if t.size and (min(t.min(), p.min()) < 0 or max(t.max(), p.max()) >= k):
        raise ConfigError(f"labels must lie in 0..{k - 1}")
    cm = np.zeros((k, k), dtype=np.int64)
    np.add.at(cm, (t, p), 1)
    support = cm.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        norm = np.where(support[:, None] > 0, cm / np.maximum(support[:, None], 1), 0.0)
    per_class = {
        name: (float(norm[i, i]) if support[i] else None) for i, name in enumerate(class_names)
    }
    return {
        "n": int(t.size),
        "accuracy": float((t == p).mean()) if t.size else float("nan"),
        "per_class_accuracy": per_class,
        "support": [int(s) for s in support],
        "confusion": cm.tolist(),
        "confusion_normalized": [[round(float(v), 6) for v in row] for row in norm],
    }


def plot_confusion(
    report: dict[str, Any], class_names: tuple[str, ...] | list[str], path: Path, title: str = ""
) -> None:
    """Normalized confusion matrix as a PNG (like the study's Fig. 4), written atomically."""
    require("matplotlib", "plot", "the confusion-matrix plot")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    norm = np.asarray(report["confusion_normalized"], dtype=np.float64)
    k = len(class_names)
    size = max(4.0, 0.28 * k + 2.0)
    fig, ax = plt.subplots(figsize=(size + 1.0, size))
    try:
        im = ax.imshow(norm, vmin=0.0, vmax=1.0, cmap="Blues")
        ax.set_xticks(range(k), labels=list(class_names), rotation=90, fontsize=7)
        ax.set_yticks(range(k), labels=list(class_names), fontsize=7)
        ax.set_xlabel("predicted material")
        ax.set_ylabel("true material")
        ax.set_title(title or f"accuracy {report['accuracy']:.1%} (n = {report['n']})")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=120)
    finally:
        plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
