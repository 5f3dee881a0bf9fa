"""tactedge: recognise what a robot hand touches, on the robot.

The robot-side surface (this namespace) needs numpy, cffi and onnxruntime only;
importing it never imports torch. Heavy parts are imported on first use::

    import tactedge as te

    with te.open_sensor("sim://?material=3&seed=1") as skin:
        clf = te.Classifier.load(te.default_model_path())
        for pred in clf.stream(skin):
            print(pred.label, pred.confidence, pred.latency_ms)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from tactedge import errors
from tactedge._version import __version__
from tactedge.errors import DaemonError  # what DaemonClient raises (docs/daemon.md)
from tactedge.frame import Frame, FrameBatch
from tactedge.geometry import SensorGeometry, WindowSpec

if TYPE_CHECKING:
    from tactedge.daemon.client import DaemonClient
    from tactedge.data import Dataset, load_dataset, save_dataset
    from tactedge.preprocess import Normalizer, RunningStats, Windower
    from tactedge.runtime.bundle import Bundle, default_model_path
    from tactedge.runtime.classifier import Classifier, Prediction
    from tactedge.runtime.fusion import DecisionFusion
    from tactedge.sources import FrameSource, open_sensor

__all__ = [
    "Bundle",
    "Classifier",
    "DaemonClient",
    "DaemonError",
    "Dataset",
    "DecisionFusion",
    "Frame",
    "FrameBatch",
    "FrameSource",
    "Normalizer",
    "Prediction",
    "RunningStats",
    "SensorGeometry",
    "WindowSpec",
    "Windower",
    "__version__",
    "default_model_path",
    "errors",
    "load_dataset",
    "open_sensor",
    "save_dataset",
]

# Public name -> module that defines it; imported lazily so `import tactedge`
# stays cheap and never pulls in onnxruntime or a backend before it is needed.
_LAZY = {
    "Windower": "tactedge.preprocess",
    "Normalizer": "tactedge.preprocess",
    "RunningStats": "tactedge.preprocess",
    "FrameSource": "tactedge.sources",
    "open_sensor": "tactedge.sources",
    "Bundle": "tactedge.runtime.bundle",
    "default_model_path": "tactedge.runtime.bundle",
    "Classifier": "tactedge.runtime.classifier",
    "Prediction": "tactedge.runtime.classifier",
    "DecisionFusion": "tactedge.runtime.fusion",
    "DaemonClient": "tactedge.daemon.client",
    "Dataset": "tactedge.data",
    "load_dataset": "tactedge.data",
    "save_dataset": "tactedge.data",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'tactedge' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
