"""``tactedge bench preprocess`` (the C core against its numpy twin), ``bench fusion``
(single windows against fused decisions on the simulated skin), ``bench daemon`` (the
daemon process on the simulated skin: latency, CPU, memory, start-up), ``bench peak``
(the MAC throughput one core sustains, measured), ``bench geometries`` (a briefly trained
TacNet-II per skin geometry, every form timed side by side) or ``bench BUNDLE``."""

from __future__ import annotations

import argparse
import importlib

from tactedge._cli_types import COUNT, SECONDS, InputPath, Number, OutputDir, OutputFile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "target",
        help="'preprocess', 'fusion', 'daemon', 'peak', 'geometries', or the path of a model "
             "bundle (.onnx)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.add_argument("--baseline", metavar="RUN_DIR", type=InputPath(dirs=True),
                        help="torch eager baseline (bundle only)")
    parser.add_argument("--plot", metavar="PNG", type=OutputFile(),
                        help="accuracy against latency plot (bundle only)")
    parser.add_argument("--data", metavar="PATH", type=InputPath(),
                        help="dataset for accuracy (bundle only)")
    parser.add_argument("--repeats", type=COUNT, default=None, help="timing repetitions")
    parser.add_argument(
        "--model", default=None, type=InputPath(),
        help="bundle (fusion, daemon; default: the shipped model)"
    )
    parser.add_argument("--seeds", type=COUNT, default=2, help="simulated days (fusion; default 2)")
    parser.add_argument(
        "--sweeps", type=COUNT, default=None,
        help="sweeps per material (fusion: default 10; geometries: the corpus, default 20)"
    )
    parser.add_argument("--geometries", default=None, metavar="RxC/STEPS,...",
                        help="skins to sweep (geometries; default "
                             "4x4/1000,6x10/75,8x8/500,16x16/250)")
    parser.add_argument("--work", type=OutputDir(), default=None, metavar="DIR",
                        help="keep the sweep's corpora, runs and bundles here and reuse them "
                             "(geometries; default: a temporary folder)")
    parser.add_argument("--stride", type=COUNT, default=75,
                        help="window stride (fusion; default 75)")
    parser.add_argument(
        "--materials", type=COUNT, default=None, help="materials toured (fusion; default all)"
    )
    parser.add_argument(
        "--seconds", type=SECONDS, default=120.0, help="real-time run (daemon; default 120)"
    )
    parser.add_argument("--fuse", type=COUNT, default=1, help="daemon --fuse N (daemon; default 1)")
    parser.add_argument("--load", type=Number(lo=0, hi=256, integer=True), default=0,
                        help="busy competitor processes beside the daemon (daemon; default 0)")
    parser.add_argument("--realtime-priority", type=Number(lo=0, hi=99, integer=True),
                        default=0, help="daemon --realtime-priority P, as the unit runs it "
                                        "(daemon; default 0: off)")
    parser.add_argument("--cpu-latency-us", type=Number(lo=0, hi=2_000_000_000, integer=True),
                        default=None, metavar="US",
                        help="daemon --cpu-latency-us US, as the unit runs it (daemon; "
                             "default: off)")


def run(args: argparse.Namespace) -> int:
    if args.target in ("preprocess", "fusion", "daemon", "peak", "geometries"):
        module = importlib.import_module(f"tactedge.bench.{args.target}")
    else:
        module = importlib.import_module("tactedge.bench.model")
    return int(module.run(args))
