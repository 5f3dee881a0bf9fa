"""The features recalibration fits on: :mod:`tactedge.runtime.features`, which the
export reads the class memory through too."""

from __future__ import annotations

from tactedge.runtime.features import FEATURES, FeatureGraph, Features

__all__ = ["FEATURES", "FeatureGraph", "Features"]
