"""The ``tactedge`` command line.

Each command lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; only the module of the command being run is imported, so
``tactedge --version`` or ``tactedge devices`` never loads torch or onnxruntime.

What every command gets from here, once:

- every argument typed with ``tactedge._cli_types`` checked before ``run``: numbers
  finite and in range, outputs regular files or absent (``--force`` to replace), inputs
  regular files, all refused in one line before any work;
- a ``TactedgeError`` is one line on stderr, exit status 1;
- a missing optional module (``torch`` on the robot-side install) is one line
  naming the extra to install, exit status 1;
- Ctrl-C exits 130 and SIGTERM 143 (128 + the signal), after the command has
  stopped the way it stops on Ctrl-C (``tactedge._signals``);
- a closed stdout (``tactedge info | head -1``) ends the command silently with
  status 141, what a tool killed by SIGPIPE reports (Python's recipe: the rest of
  the output goes to /dev/null so the interpreter's last flush cannot fail).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

from tactedge._cli_types import check_outputs, install_force
from tactedge._signals import interrupt_status, sigterm_interrupts
from tactedge._version import __version__
from tactedge.errors import TactedgeError, missing_extra

STDOUT_CLOSED = 141  # 128 + SIGPIPE

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("tactedge.commands.demo", "simulated skin -> C preprocessing -> int8 model, live"),
    "devices": ("tactedge.commands.devices", "list connected HID and USB skins"),
    "view": ("tactedge.commands.view", "live terminal heatmap of a skin"),
    "record": ("tactedge.commands.record", "record labelled sweeps into a dataset file"),
    "data": ("tactedge.commands.data", "synthesize, inspect and convert datasets"),
    "pretrain": ("tactedge.commands.pretrain", "self-supervised pretraining: AE, MAE, JEPA"),
    "train": ("tactedge.commands.train", "TacNet-II training, from scratch or --init ENC_DIR"),
    "experiment": ("tactedge.commands.experiment", "the study's Table II grid: pretraining "
                   "methods × settings × seeds"),
    "eval": ("tactedge.commands.eval", "accuracy and confusion matrix on the fixed test set"),
    "export": ("tactedge.commands.export", "export a run to an fp32 or int8 ONNX bundle"),
    "bench": ("tactedge.commands.bench", "benchmarks: 'preprocess' or a model bundle"),
    "info": ("tactedge.commands.info", "print a bundle's metadata"),
    "recalibrate": ("tactedge.commands.recalibrate",
                    "fit a new head from a few labelled touches; write a new bundle"),
    "daemon": ("tactedge.commands.daemon", "the service on the hand: predictions on a Unix socket"),
    "watch": ("tactedge.commands.watch", "live view of a running daemon: label, rates, health"),
    "ros": ("tactedge.commands.ros", "ROS 2 node: a daemon's predictions, /diagnostics, reload"),
    "metrics": ("tactedge.commands.metrics", "serve the daemon's Prometheus metrics file over "
                "HTTP"),
}


def _epilog() -> str:
    width = max(len(c) for c in COMMANDS)
    lines = [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "commands:\n" + "\n".join(lines) + "\n\nrun 'tactedge COMMAND --help' for its options"


def main(argv: Sequence[str] | None = None) -> int:
    try:
        try:
            return _main(argv)
        finally:
            sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
    except BrokenPipeError:
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass  # stdout is not a file descriptor (captured): nothing left to flush into
        return STDOUT_CLOSED


def _parse(parser: argparse.ArgumentParser,
           argv: Sequence[str]) -> argparse.Namespace | int:
    """The parsed arguments, or the status argparse exits with (2 after it said why on
    stderr, 0 after --help), returned so that ``main`` returns a status in-process too."""
    try:
        return parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = argparse.ArgumentParser(
        prog="tactedge",
        description="tactedge: tactile material classification on the robot",
        epilog=_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    top.add_argument("--version", action="version", version=f"tactedge {__version__}")
    top.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    top.add_argument("command", nargs="?", choices=sorted(COMMANDS), metavar="COMMAND")
    top.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    ns = _parse(top, argv)
    if isinstance(ns, int):
        return ns
    if ns.command is None:
        top.print_help()
        return 2
    logging.basicConfig(
        level=logging.DEBUG if ns.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    module_name, help_ = COMMANDS[ns.command]
    try:
        module = importlib.import_module(module_name)
        parser = argparse.ArgumentParser(prog=f"tactedge {ns.command}", description=help_)
        module.add_arguments(parser)
        install_force(parser)
        args = _parse(parser, ns.args)
        if isinstance(args, int):
            return args
        check_outputs(parser, args)  # before the first unit of work (tactedge._cli_types)
        with sigterm_interrupts():
            return int(module.run(args))
    except TactedgeError as exc:
        print(f"tactedge {ns.command}: error: {exc}", file=sys.stderr)
        return 1
    except ImportError as exc:
        missing = missing_extra(exc, f"tactedge {ns.command}")
        if missing is None:
            raise
        print(f"tactedge {ns.command}: error: {missing}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        return interrupt_status(exc)
