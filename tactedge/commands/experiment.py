"""``tactedge experiment table2``: the study's Table II grid (methods × settings × seeds)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tactedge._cli_types import THREADS, InputPath, Number, OutputDir
from tactedge.errors import ConfigError, require
from tactedge.experiment import grid, table
from tactedge.experiment.plan import GridRequest, plan_cells
from tactedge.experiment.report import report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    t = sub.add_parser("table2", help="no pretraining / JEPA / MAE / AE × the study's settings")
    t.add_argument("--data", metavar="PATH", type=InputPath(),
                   help="labelled dataset (required unless "
                   "--report-only)")
    t.add_argument("--unlabelled", metavar="PATH", type=InputPath(),
                   help="unlabelled corpus for the 'unlabelled/100' setting (without it, only "
                   "the no-pretraining baseline runs in that column)")
    t.add_argument("--profile", default="cpu", choices=["smoke", "cpu", "paper"],
                   help="smoke (CI), cpu (this machine), paper (the study's protocol)")
    t.add_argument("--seeds", type=Number(lo=1, hi=1000, integer=True), default=3,
                   help="seeds 0..N-1 per cell (default 3)")
    t.add_argument("--out", required=True, metavar="DIR", type=OutputDir(),
                   help="grid directory (resumable)")
    t.add_argument("--jobs", type=Number(lo=1, hi=256, integer=True), default=1,
                   help="cells in parallel (processes)")
    t.add_argument("--threads", type=THREADS, help="torch threads per job (default cores / jobs)")
    t.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    t.add_argument("--methods", nargs="+", choices=["none", "jepa", "mae", "ae"],
                   help="only these rows")
    t.add_argument("--settings", nargs="+", choices=["unlabelled/100", "50/50", "80/20", "95/5"],
                   help="only these columns")
    t.add_argument("--report-only", action="store_true",
                   help="train nothing: rebuild the tables and plots from the finished cells")
    t.add_argument("--quiet", action="store_true", help="no progress on stderr")
    t.add_argument("--status-every", type=Number(lo=0, lo_open=True, hi=60 * 24 * 365),
                   default=10.0, metavar="MINUTES",
                   help="with --jobs > 1: how often to print each running cell's last "
                        "log line (default 10)")
    t.add_argument("--json", action="store_true", help="print the table as JSON")


def run(args: argparse.Namespace) -> int:
    if not args.report_only:  # refuse first, on the robot-side install: nothing written yet
        if not args.data:
            raise ConfigError("--data is required (unless --report-only)")
        require("torch", "train", "training the Table II grid")

    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    req = GridRequest(
        data=Path(args.data or ""), out=Path(args.out), profile=args.profile, seeds=args.seeds,
        unlabelled=Path(args.unlabelled) if args.unlabelled else None, jobs=args.jobs,
        device=args.device, threads=args.threads,
        methods=tuple(args.methods or table.METHODS),
        settings=tuple(args.settings or table.SETTINGS), progress=say,
        status_seconds=60.0 * args.status_every,
    )
    if args.report_only:
        plan = plan_cells(req)
        doc = report(req.out, req, plan)
    else:
        try:
            doc = grid.run_grid(req)
        except KeyboardInterrupt:
            print(f"stopped: the finished cells (and the epoch checkpoints of the cells "
                  f"that were running) are kept in {args.out}; the same command goes on "
                  "from them", file=sys.stderr, flush=True)
            raise
    if args.json:
        doc.pop("markdown", None)
        print(json.dumps(doc, indent=2))
    else:
        print(doc["markdown"], end="")
        print(f"-> {args.out}/table2.md, table2.json, table2.png, time.png")
    return 0
