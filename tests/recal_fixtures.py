"""Shots for recalibration tests: raw windows of the tiny test bundle, class by class."""

from __future__ import annotations

import zlib

import numpy as np

from tactedge.recalibrate import Shots


def class_windows(
    labels: list[str], per_class: int | list[int], seed: int = 0, length: int = 20,
    taxels: int = 16, noise: float = 4.0,
) -> Shots:
    """Each class is its own per-taxel level pattern plus noise, as uint8 windows."""
    rng = np.random.default_rng(seed)
    counts = [per_class] * len(labels) if isinstance(per_class, int) else per_class
    raws, names = [], []
    for label, n in zip(labels, counts, strict=True):
        level_rng = np.random.default_rng(zlib.crc32(label.encode()))
        level = level_rng.uniform(40, 200, taxels)
        for _ in range(n):
            w = level + rng.normal(0, noise, (length, taxels))
            raws.append(np.clip(np.rint(w), 0, 255).astype(np.uint8))
            names.append(label)
    return Shots(np.stack(raws), tuple(names), source="test")
