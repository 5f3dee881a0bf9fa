"""``tactedge bench preprocess`` (the C core against its numpy twin) or ``bench BUNDLE``."""

from __future__ import annotations

import argparse
import importlib


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", help="'preprocess', or the path of a model bundle (.onnx)")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.add_argument("--baseline", metavar="RUN_DIR", help="torch eager baseline (bundle only)")
    parser.add_argument("--plot", metavar="PNG", help="accuracy against latency plot (bundle only)")
    parser.add_argument("--data", metavar="PATH", help="dataset for accuracy (bundle only)")
    parser.add_argument("--repeats", type=int, default=None, help="timing repetitions")


def run(args: argparse.Namespace) -> int:
    if args.target == "preprocess":
        module = importlib.import_module("tactedge.benchmarks.preprocess")
    else:
        module = importlib.import_module("tactedge.benchmarks.model")
    return int(module.run(args))
