#!/usr/bin/env python3
"""How far an int8 bundle's logits on this CPU are from the int8 model it encodes, and
from fp32: the check for CPUs whose int8 kernels saturate (``docs/export.md``).

    python -m tactedge.bench.int8_portability --data synth.tedata FP32.onnx INT8.onnx [...]

For each int8 bundle, on the fp32 bundle's test split (rebuilt from its provenance,
as ``tactedge eval`` does; give bundles of one run): onnxruntime's fused int8 kernels
against the same graph run with every QuantizeLinear/DequantizeLinear as written,
whose float arithmetic gives the int8 model's exact integers at these sizes (what a
CPU with VNNI computes), and onnxruntime's precise uint8×uint8 kernels
(``session.x64quantprecision``, what the runtime uses here for a bundle at risk)
against the same; the first two against the fp32 bundle. Prints the saturation probe's
verdict for this CPU.
``--latency N``: then every bundle given (the fp32 one too) timed at batch 1, one
thread, N rounds interleaved round-robin so that load falls on all alike.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from tactedge.data import load_dataset
from tactedge.data.prepare import supervised_labels
from tactedge.data.splits import test_indices_from_provenance
from tactedge.export.report import make_session
from tactedge.machine import cpu_label
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.classifier import Classifier
from tactedge.runtime.saturation import PRECISE_KEY, probe_value, u8s8_saturates


def _logits(path: str, x: np.ndarray, optimized: bool, precise: bool = False) -> np.ndarray:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimized
                                   else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    if precise:
        so.add_session_config_entry(PRECISE_KEY, "1")
    s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    return np.concatenate([s.run(["logits"], {"window": x[i:i + 64]})[0]
                           for i in range(0, len(x), 64)])


def _compare(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    return {"top1_agreement": float((a.argmax(1) == b.argmax(1)).mean()),
            "rel_rms": float(np.sqrt(((a - b) ** 2).mean() / (b ** 2).mean())),
            "max_abs": float(np.abs(a - b).max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("fp32")
    ap.add_argument("int8", nargs="+")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--latency", type=int, default=0, metavar="N",
                    help="also time every bundle, N interleaved rounds")
    args = ap.parse_args()
    ds = load_dataset(args.data)
    labels, _ = supervised_labels(ds)
    ref = Classifier.load(args.fp32)
    test, _, _ = test_indices_from_provenance(ref.metadata.provenance, labels,
                                               len(ds.class_names), ds.provenance)
    n, length = ds.samples.shape[:2]
    raw = ds.samples.reshape(n, length, -1)[test]
    x = ref._prepare(ref._serving, raw).reshape(len(test), 1, length, -1)
    fp32 = _logits(args.fp32, x, True)
    out: dict[str, Any] = {
           "cpu": cpu_label(), "probe": probe_value(), "saturates": u8s8_saturates(),
           "fp32_accuracy": float((fp32.argmax(1) == labels[test]).mean()), "bundles": {}}
    for path in args.int8:
        kernels, exact = _logits(path, x, True), _logits(path, x, False)
        precise = _logits(path, x, True, precise=True)
        out["bundles"][path] = {
            "accuracy_kernels": float((kernels.argmax(1) == labels[test]).mean()),
            "accuracy_exact": float((exact.argmax(1) == labels[test]).mean()),
            "accuracy_precise": float((precise.argmax(1) == labels[test]).mean()),
            "kernels_vs_exact": _compare(kernels, exact),
            "precise_vs_exact": _compare(precise, exact),
            "kernels_vs_fp32": _compare(kernels, fp32),
            "exact_vs_fp32": _compare(exact, fp32)}
    if args.latency > 0:
        out["latency_ms"] = _latency([args.fp32, *args.int8], x[:1], args.latency)
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{out['cpu']}: probe {out['probe']} (200 exact, 101 saturating); "
          f"{len(test)} test windows; fp32 accuracy {out['fp32_accuracy']:.4f}")
    for path, r in out["bundles"].items():
        print(path)
        print(f"  accuracy: kernels {r['accuracy_kernels']:.4f}, "
              f"exact int8 {r['accuracy_exact']:.4f}, precise {r['accuracy_precise']:.4f}")
        for key in ("kernels_vs_exact", "precise_vs_exact", "kernels_vs_fp32",
                    "exact_vs_fp32"):
            c = r[key]
            print(f"  {key:17s} top-1 agreement {c['top1_agreement']:.4f}  "
                  f"RMS {100 * c['rel_rms']:.3f} %  max |Δ| {c['max_abs']:.4f}")
    for path, lat in out.get("latency_ms", {}).items():
        print(f"{path}: p50 {lat['p50']:.2f} ms  p99 {lat['p99']:.2f} ms  (batch 1, 1 thread)")
    return 0


def _latency(paths: list[str], x: np.ndarray, rounds: int) -> dict[str, dict[str, float]]:
    calls = {}
    for p in paths:
        b = Bundle.load(p)  # the robot's session: unfused where the kernels would saturate
        calls[p] = b.session
        if b.warnings:  # and what it avoids: the fused kernels, fast and wrong here
            calls[f"{p} (fused, saturating)"] = make_session(Path(p), 1)
    for s in calls.values():
        for _ in range(5):
            s.run(["logits"], {"window": x})
    times: dict[str, list[float]] = {p: [] for p in calls}
    for _ in range(rounds):
        for p, s in calls.items():
            t0 = time.perf_counter()
            s.run(["logits"], {"window": x})
            times[p].append((time.perf_counter() - t0) * 1e3)
    return {p: {"p50": float(np.percentile(t, 50)), "p99": float(np.percentile(t, 99))}
            for p, t in times.items()}


if __name__ == "__main__":
    sys.exit(main())
