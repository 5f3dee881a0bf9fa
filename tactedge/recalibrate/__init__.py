"""Few-shot recalibration on the robot: a new head fitted in numpy, a new bundle written.

Torch-free and onnx-free (numpy, onnxruntime, the standard library). The room:

* :mod:`.options` — what a recalibration is asked to do;
* :mod:`.shots` — the labelled touches and the checks each must pass;
* :mod:`.parent` — the parent bundle parsed once: normalizer, features
  (:mod:`tactedge.runtime.features`), its head, what a new bundle keeps of it;
* :mod:`.drift` — the normalizer and contact gate refitted to a new skin or day;
* :mod:`.trainingset` — the label set of the mode, the shots and the memory's draws;
* :mod:`.logreg` — multinomial logistic regression with L2 by L-BFGS;
* :mod:`.heads` — standardisation, λ by k-fold on the shots, the prototype head;
* :mod:`.heldout` — held-out predictions, accuracy, the known classes' estimate;
* :mod:`.core` — one recalibration as those steps, with its report and lineage;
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
