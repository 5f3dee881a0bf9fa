"""Few-shot recalibration on the robot: a new head fitted in numpy, a new bundle written.

Torch-free and onnx-free (numpy, onnxruntime, the standard library). The room:

* :mod:`.shots` — the labelled touches and the checks each must pass;
* :mod:`.features` — the parent graph's embedding or hidden layer;
* :mod:`.logreg` — multinomial logistic regression with L2 by L-BFGS;
* :mod:`.heads` — standardisation, λ by k-fold on the shots, the prototype head;
* :mod:`.core` — one recalibration, mode by mode, with its report;
* :mod:`.writer` — sealing and verifying the new bundle, writing it atomically.

``docs/recalibration.md`` has the design and the measured figures.
"""

from __future__ import annotations

from tactedge.recalibrate.core import (
    MODES,
    Options,
    Result,
    class_memory,
    memory_from_dataset,
    memory_of,
    recalibrate,
)
from tactedge.recalibrate.shots import Shots

__all__ = ["MODES", "Options", "Result", "Shots", "class_memory", "memory_from_dataset",
           "memory_of", "recalibrate"]
