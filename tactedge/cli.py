"""The ``tactedge`` command line.

Each command lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; only the module of the command being run is imported, so
``tactedge --version`` or ``tactedge devices`` never loads torch or onnxruntime.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from tactedge._version import __version__
from tactedge.errors import TactedgeError

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("tactedge.commands.demo", "simulated skin -> C preprocessing -> int8 model, live"),
    "devices": ("tactedge.commands.devices", "list connected HID and USB skins"),
    "view": ("tactedge.commands.view", "live terminal heatmap of a skin"),
    "record": ("tactedge.commands.record", "record labelled sweeps into a dataset file"),
    "data": ("tactedge.commands.data", "synthesize, inspect and convert datasets"),
    "train": ("tactedge.commands.train", "supervised TacNet-II training"),
    "eval": ("tactedge.commands.eval", "accuracy and confusion matrix on the fixed test set"),
    "export": ("tactedge.commands.export", "export a run to an fp32 or int8 ONNX bundle"),
    "bench": ("tactedge.commands.bench", "benchmarks: 'preprocess' or a model bundle"),
    "info": ("tactedge.commands.info", "print a bundle's metadata"),
}


def _epilog() -> str:
    width = max(len(c) for c in COMMANDS)
    lines = [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "commands:\n" + "\n".join(lines) + "\n\nrun 'tactedge COMMAND --help' for its options"


def main(argv: Sequence[str] | None = None) -> int:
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
    ns = top.parse_args(argv)
    if ns.command is None:
        top.print_help()
        return 2
    logging.basicConfig(
        level=logging.DEBUG if ns.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    module_name, help_ = COMMANDS[ns.command]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"tactedge {ns.command}", description=help_)
    module.add_arguments(parser)
    args = parser.parse_args(ns.args)
    try:
        return int(module.run(args))
    except TactedgeError as exc:
        print(f"tactedge {ns.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
