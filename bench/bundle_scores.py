"""Scoring bundles on recorded windows, shared by the recalibration benchmarks.

``windows`` cuts raw windows out of a dataset, ``accuracy`` scores a bundle's bytes
through the runtime's Classifier, ``accuracy_under`` scores the parent's graph under
another normalizer (the oracles), ``latency`` times several bundles' batch-1 runs
interleaved, ``subset`` takes a dataset's rows. numpy and onnxruntime only.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.data import Dataset
from tactedge.preprocess import Normalizer
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.classifier import Classifier

__all__ = ["accuracy", "accuracy_under", "latency", "subset", "windows"]


def windows(ds: Any, idx: npt.NDArray[np.int64]) -> npt.NDArray[Any]:
    s = np.asarray(ds.samples[idx])
    return s.reshape(s.shape[0], s.shape[1], -1)


def accuracy(data: bytes, raw: npt.NDArray[Any], truth: npt.NDArray[Any]) -> float:
    clf = Classifier(Bundle.from_bytes(data))
    logits, _ = clf.predict(raw)
    return float((np.array(clf.class_names)[logits.argmax(1)] == truth).mean())


def latency(datas: dict[str, bytes], length: int, taxels: int, repeats: int
             ) -> dict[str, dict[str, float]]:
    """Batch-1, 1-thread latency of each bundle's full Bundle.run, interleaved round-robin."""

    bundles = {k: Bundle.from_bytes(v) for k, v in datas.items()}
    x = np.random.default_rng(0).normal(0, 1, (1, 1, length, taxels)).astype(np.float32)
    times: dict[str, list[float]] = {k: [] for k in bundles}
    for b in bundles.values():
        b.run(x)
    for _ in range(repeats):
        for k, b in bundles.items():
            t0 = time.perf_counter()
            b.run(x)
            times[k].append((time.perf_counter() - t0) * 1e3)
    return {k: {"p50_ms": round(float(np.median(v)), 3),
                "p90_ms": round(float(np.percentile(v, 90)), 3)} for k, v in times.items()}


def accuracy_under(parent: bytes, normalization: dict[str, Any], raw: npt.NDArray[Any],
                    truth: npt.NDArray[Any]) -> float:
    """The parent's graph under another normalizer (the oracles: no bundle written)."""

    b = Bundle.from_bytes(parent)
    x = Normalizer.from_dict(normalization)(raw)
    logits = np.concatenate([b.run(np.ascontiguousarray(x[i:i + 128])[:, None])[0]
                             for i in range(0, len(x), 128)])
    return float((np.array(b.metadata.class_names)[logits.argmax(1)] == truth).mean())



def subset(ds: Any, idx: npt.NDArray[np.int64]) -> Any:
    return Dataset(samples=np.asarray(ds.samples[idx]), labels=ds.labels[idx],
                   class_names=ds.class_names, geometry=ds.geometry)
