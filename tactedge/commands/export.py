"""``tactedge export RUN_DIR --out model.onnx``: a verified fp32 or int8 bundle.

The export checks the graph (onnx checker, shape inference, torch and reference
parity, extreme inputs, int8 agreement) before writing; if any check fails it
says which and writes nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from tactedge._cli_types import COUNT, FRACTION, InputPath, Number, OutputFile
from tactedge.export.quantize import QuantConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", type=InputPath(dirs=True),
                        help="training run to export")
    parser.add_argument("--out", required=True, metavar="PATH", type=OutputFile(),
                        help="bundle to write (.onnx)")
    parser.add_argument("--precision", choices=["fp32", "int8"], default="int8",
                        help="int8: static QDQ, calibrated on the training split (default)")
    parser.add_argument("--calib", metavar="DATA", type=InputPath(),
                        help="calibrate on this dataset instead of the run's training split")
    parser.add_argument("--data", metavar="PATH", type=InputPath(),
                        help="the run's dataset, if it moved since training")
    parser.add_argument("--calibration", choices=["minmax", "entropy", "percentile"],
                        default=None, help="int8 calibration method (default: the measured best)")
    parser.add_argument("--calib-windows", type=COUNT, default=None, metavar="N",
                        help="at most N calibration windows (default 512)")
    parser.add_argument("--form", choices=["conv2d", "taxel-major"], default=None,
                        help="graph form of the exported model (default: int8 times both and "
                             "keeps the fastest that passes; fp32 conv2d)")
    parser.add_argument("--reduce-range", action="store_true",
                        help="7-bit weights, for CPUs without AVX-512 VNNI / AVX-VNNI")
    parser.add_argument("--per-tensor", action="store_true", help="per-tensor int8 weights")
    parser.add_argument("--rounding", choices=["gptq", "nearest"], default=None,
                        help="rounding of the first layer's int8 weights (default gptq)")
    parser.add_argument("--no-input-split", action="store_true",
                        help="quantize the window to 8 bits instead of the 12-bit split")
    parser.add_argument("--target", choices=["portable", "vnni"], default=None,
                        help="int8 for any x86 robot (default: no uint8×int8 product pair "
                             "can saturate the kernels of CPUs without VNNI) or for robots "
                             "with VNNI only (8-bit input grid and weights, as before)")
    parser.add_argument("--min-agreement", type=FRACTION, default=None, metavar="F",
                        help="fail unless int8 and fp32 agree on this fraction (default 0.97)")
    parser.add_argument("--no-memory", action="store_true",
                        help="leave out the class memory (per-class statistics of the training "
                             "split that `tactedge recalibrate --add` learns new classes against)")
    parser.add_argument("--memory-encoding", choices=["f32", "compact"], default="f32",
                        help="how the class memory is stored: f32 exactly (default), or compact "
                             "(means in one-std steps, zlib; the rest float16: about 9x "
                             "smaller)")
    parser.add_argument("--baseline", choices=["track", "off"], default=None,
                        help="ask the runtime to track the skin's no-contact baseline (track) "
                             "or not (off); default: as the training run's config says")
    parser.add_argument("--baseline-reference", metavar="DATA", type=InputPath(),
                        help="dataset recorded on the training skin with frames out of contact: "
                             "their median is the tracker's reference (default for synthetic "
                             "training data: the synthetic skin's level)")
    parser.add_argument("--baseline-rate", type=Number(lo=0, lo_open=True, hi=1e6),
                        default=None, metavar="DIGITS_PER_S",
                        help="most the baseline may move per second (default 0.5)")
    parser.add_argument("--baseline-hold", type=Number(lo=0, hi=3600, unit="s"),
                        default=None, metavar="S",
                        help="seconds the baseline stays frozen after a contact (default 0.5)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    parser.add_argument("--json", action="store_true", help="print the bundle report as JSON")


def run(args: argparse.Namespace) -> int:
    # torch (the train extra): the pipeline exports a torch model; `tactedge export --help`
    # and every other command must work without it.
    from tactedge.export.pipeline import ExportOptions, export_run

    def progress(stage: str) -> None:
        if not args.quiet:
            print(f"tactedge export: {stage} ...", file=sys.stderr, flush=True)

    result = export_run(args.run_dir, args.out, ExportOptions(**_options(args)),
                        data=args.data, calib=args.calib, progress=progress)
    report = result.report
    if args.json:
        doc = {"path": str(result.path), "bytes": result.size_bytes,
               "precision": args.precision, "report": report}
        json.dump(doc, sys.stdout, indent=2)
        print()
        return 0
    _print_report(result.path, result.size_bytes, args.precision, report)
    return 0


def _quant_config(args: argparse.Namespace) -> QuantConfig:
    changes: dict[str, Any] = {}
    if args.calibration is not None:
        changes["method"] = args.calibration
    if args.calib_windows is not None:
        changes["max_windows"] = args.calib_windows
    if args.reduce_range:
        changes["reduce_range"] = True
    if args.per_tensor:
        changes["per_channel"] = False
    if args.rounding is not None:
        changes["rounding"] = args.rounding
    if args.no_input_split:
        changes["split_input"] = False
    if args.target == "vnni":
        changes.update(portable=False, input_bits=8, residual_gain=16)  # earlier bundles
    return replace(QuantConfig(), **changes)


def _options(args: argparse.Namespace) -> dict[str, Any]:
    """``ExportOptions`` keyword arguments from the command line."""
    opts: dict[str, Any] = {"precision": args.precision, "quant": _quant_config(args)}
    if args.form is not None:
        opts["fp32_form" if args.precision == "fp32" else "int8_form"] = args.form
    if args.min_agreement is not None:
        opts["min_agreement"] = args.min_agreement
    if args.no_memory:
        opts["memory"] = False
    opts["memory_encoding"] = args.memory_encoding
    if args.baseline == "off":
        opts["no_baseline"] = True
    elif args.baseline == "track" or args.baseline_reference or args.baseline_rate is not None \
            or args.baseline_hold is not None:
        spec: dict[str, Any] = {}
        if args.baseline_reference:
            spec["reference_from"] = args.baseline_reference
        if args.baseline_rate is not None:
            spec["rate_digits_per_s"] = args.baseline_rate
        if args.baseline_hold is not None:
            spec["hold_s"] = args.baseline_hold
        opts["baseline"] = spec
    return opts


def _print_report(path: Path, size_bytes: int, precision: str, report: dict[str, Any]) -> None:
    acc, lat = report["accuracy"], report["latency_ms"]
    print(f"wrote {path} ({size_bytes / 1e6:.2f} MB, {precision})")
    print(f"  test windows      {report['test_windows']}")
    print(f"  accuracy fp32     {acc['fp32']:.4f}")
    print(f"  ORT fp32 latency  p50 {lat['fp32']['p50']:.3f} ms  p99 {lat['fp32']['p99']:.3f} ms"
          "  (batch 1, 1 thread)")
    if precision == "int8":
        print(f"  accuracy int8     {acc['int8']:.4f}  ({report['accuracy_diff_pp']:+.2f} pp)")
        print(f"  top-1 agreement   {report['top1_agreement']:.4f}")
        print(f"  ORT int8 latency  p50 {lat['int8']['p50']:.3f} ms  "
              f"p99 {lat['int8']['p99']:.3f} ms")
    ver = report["verification"]
    print(f"  verified          {', '.join(ver)}")
