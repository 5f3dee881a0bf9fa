"""torch → ONNX → int8: the model bundle, the contract between training and the robot.

Installed as ``tactedge.export``. Needs the ``train`` extra (torch, onnx). ::

    from tactedge.export import ExportOptions, export_run
    result = export_run("runs/tacnet", "model.onnx", ExportOptions(precision="int8"))
    print(result.report["accuracy"], result.report["latency_ms"])

Modules: :mod:`.onnx_export` (BN folding, graph forms, torch.onnx), :mod:`.quantize`
(static QDQ int8), :mod:`.verify` (the checks a bundle must pass), :mod:`.report`
(MAC count, CPU peak, latency), :mod:`.pipeline` (RUN_DIR → bundle, atomically).
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["ExportOptions", "ExportResult", "QuantConfig", "count_macs", "export_run",
           "update_metadata"]

_LAZY = {
    "ExportOptions": "tactedge.export.pipeline",
    "ExportResult": "tactedge.export.pipeline",
    "export_run": "tactedge.export.pipeline",
    "update_metadata": "tactedge.export.pipeline",
    "QuantConfig": "tactedge.export.quantize",
    "count_macs": "tactedge.export.report",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'tactedge.export' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
