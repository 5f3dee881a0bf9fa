"""A smoke-trained run and its fp32 / int8 bundles, built once per test session.

Small on purpose: a 3×3-taxel skin, 150-step windows, 5 materials, narrow channels,
so that export and quantization take seconds; the accuracy means nothing.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import io
import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

GEOMETRY = {"rows": 3, "cols": 3}
LENGTH = 150
MODEL = {"channels": [8, 16, 32], "hidden": 64}


@dataclass(frozen=True)
class Built:
    root: Path
    data: Path
    run: Path
    fp32: Path
    int8: Path
    fp32_doc: dict[str, Any]  # `tactedge export --json` output
    int8_report: dict[str, Any]


@functools.lru_cache(maxsize=1)
def smoke_run() -> tuple[Path, Path, Path]:
    from tactedge.data import save_dataset
    from tactedge.data.synth import synthesize
    from tactedge.geometry import SensorGeometry
    from tactedge.train.profiles import get_profile
    from tactedge.train.supervised import TrainRequest, train_supervised

    root = Path(tempfile.mkdtemp(prefix="tactedge-export-test-"))
    atexit.register(shutil.rmtree, root, True)
    ds = synthesize(materials=5, per_class=16, seed=3, geometry=SensorGeometry(**GEOMETRY),
                    length=LENGTH)
    data = root / "small.tedata"
    save_dataset(ds, data)
    run = root / "run"
    train_supervised(TrainRequest(data=data, out=run, profile=get_profile("smoke"),
                                  model=dict(MODEL), progress=False, threads=1))
    return root, data, run


@functools.lru_cache(maxsize=1)
def built() -> Built:
    from tactedge.cli import main
    from tactedge.export.pipeline import ExportOptions, export_run

    root, data, run = smoke_run()
    fp32, int8 = root / "fp32.onnx", root / "int8.onnx"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["export", str(run), "--out", str(fp32), "--precision", "fp32", "--json"])
    if rc != 0:
        raise RuntimeError(f"tactedge export failed with {rc}")
    doc = json.loads(out.getvalue())
    # A smoke model's logits are near ties: the agreement gate is tested separately.
    result = export_run(run, int8, ExportOptions(precision="int8", min_agreement=0.0,
                                                 max_accuracy_drop_pp=100.0, timing_repeats=5))
    return Built(root, data, run, fp32, int8, doc, result.report)
