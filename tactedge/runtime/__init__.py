"""The robot runtime: bundles, the Classifier, the contact gate, decision fusion.

Names are imported on first use, so ``import tactedge.runtime.bundle`` does not
pull in the rest of the room.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tactedge.runtime.bundle import Bundle
    from tactedge.runtime.classifier import Classifier, Prediction, PredictionStream
    from tactedge.runtime.contact import ContactGate
    from tactedge.runtime.fusion import DecisionFusion

__all__ = ["Bundle", "Classifier", "ContactGate", "DecisionFusion", "Prediction",
           "PredictionStream"]

_LAZY = {
    "Bundle": "tactedge.runtime.bundle",
    "Classifier": "tactedge.runtime.classifier",
    "Prediction": "tactedge.runtime.classifier",
    "PredictionStream": "tactedge.runtime.classifier",
    "ContactGate": "tactedge.runtime.contact",
    "DecisionFusion": "tactedge.runtime.fusion",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'tactedge.runtime' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
