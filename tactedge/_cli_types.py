"""One rule for what every command reads, writes and counts: the argument-type layer.

A command declares what an argument *is*, and the CLI (``tactedge.cli``) applies the
rule before the command's ``run`` is called, so a new command gets it by using the
types:

* :class:`Number` (``type=Number(lo=0, lo_open=True)``): finite and in range, or a
  one-line refusal that says why (exit status 2, bad usage). The daemon's TOML keys
  go through the same :func:`check_number`.
* :class:`OutputFile`: a file the command writes. Before any work it must be a regular
  file or absent (never a directory, FIFO, device or socket, even with ``--force``);
  an existing one needs ``--force`` (added to every parser that has an output and no
  ``--force`` of its own); its folder must exist and accept a new file. Nothing creates
  a missing folder for a file.
* :class:`OutputDir`: a directory the command fills (a run, an encoder, a grid). It may
  be absent (it is created, with its parents, at the nearest existing folder, which must
  accept a new entry) or a directory; anything else is refused.
* :class:`InputPath`: a file (or, with ``dirs=True``, a directory) the command reads.
  Anything else (a FIFO, a device, a socket) is refused with what it is, found by
  ``stat``, so that no command ever blocks opening it. A missing input is left to the
  command, whose message says what it wanted.

Output and input refusals are :class:`~tactedge.errors.ConfigError` (exit status 1) and
name the option and the user's path.
"""

from __future__ import annotations

import argparse
import math
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tactedge.errors import ConfigError

__all__ = [
    "COUNT", "FRACTION", "RATE", "SECONDS", "SEED", "THREADS", "YEAR_S", "InputPath", "Number",
    "OutputDir", "OutputFile", "OutputSocket", "check_folder", "check_input", "check_number",
    "check_output_dir", "check_output_file", "check_outputs", "check_socket", "describe",
    "install_force", "not_regular",
]

# Durations: a year is more than any recording, demo or timeout means, and small enough
# that every clock sum stays exact.
YEAR_S = 365 * 24 * 3600.0




def _fmt(x: float) -> str:
    if isinstance(x, int) or float(x).is_integer() and abs(x) < 1e15:
        return str(int(x)) if abs(x) < 1e12 else f"{x:.3g}"
    return f"{x:g}"


def check_number(name: str, value: Any, *, lo: float | None = None, hi: float | None = None,
                 lo_open: bool = False, hi_open: bool = False, integer: bool = False,
                 unit: str = "") -> Any:
    """``value`` if it is a finite number within ``[lo, hi]`` (open ends with ``lo_open``,
    ``hi_open``); else a :class:`ConfigError` naming ``name`` and the reason."""
    u = f" {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    if integer and not isinstance(value, int):
        raise ConfigError(f"{name} must be a whole number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise ConfigError(f"{name} must be {'>' if lo_open else '>='} {_fmt(lo)}{u}, "
                          f"got {_fmt(value)}")
    if hi is not None and (value >= hi if hi_open else value > hi):
        raise ConfigError(f"{name} must be {'<' if hi_open else '<='} {_fmt(hi)}{u}, "
                          f"got {_fmt(value)}")
    return value


class Number:
    """An argparse ``type``: an int (``integer=True``) or a float, finite and in range."""

    def __init__(self, *, lo: float | None = None, hi: float | None = None,
                 lo_open: bool = False, hi_open: bool = False, integer: bool = False,
                 unit: str = "") -> None:
        self.lo, self.hi, self.integer, self.unit = lo, hi, integer, unit
        self.lo_open, self.hi_open = lo_open, hi_open
        self.__name__ = "integer" if integer else "number"  # argparse's "invalid X value"

    def __call__(self, text: str) -> int | float:
        try:
            value: int | float = int(text, 10) if self.integer else float(text)
        except ValueError:
            what = "a whole number" if self.integer else "a number"
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        try:
            check_number("the value", value, lo=self.lo, hi=self.hi, lo_open=self.lo_open,
                         hi_open=self.hi_open, integer=self.integer, unit=self.unit)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc).replace("the value ", "", 1)) from None
        return value


# The kinds every command shares (a command with a narrower range makes its own Number).
COUNT = Number(lo=1, hi=10**9, integer=True)  # epochs, shots, frames, repetitions, jobs
SEED = Number(lo=0, hi=2**63 - 1, integer=True)
THREADS = Number(lo=1, hi=1024, integer=True)
SECONDS = Number(lo=0, lo_open=True, hi=YEAR_S, unit="s")
FRACTION = Number(lo=0, hi=1)
RATE = Number(lo=0, lo_open=True, hi=1e9, unit="Hz")


def describe(mode: int) -> str:
    """What a non-regular file is, in words."""
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISREG, "a regular file")):
        if test(mode):
            return name
    return "not a regular file"


def _label(path: Path, what: str) -> str:
    return f"{what} {path}" if what else str(path)


def _probe(folder: Path, name: str, label: str) -> None:
    # Tried for real: permission bits say nothing about read-only mounts, ACLs or root.
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{name}.", suffix=".probe", dir=folder)
    except OSError as exc:
        raise ConfigError(f"{label}: cannot create a file in {folder} "
                          f"({exc.strerror or exc})") from exc
    os.close(fd)
    os.unlink(probe)


def check_output_file(path: str | os.PathLike[str], force: bool = False, what: str = "") -> Path:
    """Refuse now, in one line, a file output that could not (or must not) be written later."""
    target = Path(path)
    label = _label(target, what)
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise ConfigError(f"{label}: cannot look at it ({exc.strerror or exc})") from exc
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"{label} is a directory; give the name of a file to write")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{label} is {describe(st.st_mode)}, not a regular file; "
                              "refusing to write through or over it")
        if not force:
            raise ConfigError(f"{label} exists; pass --force to replace it")
    elif target.is_symlink():
        raise ConfigError(f"{label} is a dangling symbolic link; refusing to write through it")
    folder = target.parent
    if not folder.is_dir():
        why = "does not exist" if not folder.exists() else "is not a directory"
        raise ConfigError(f"{label}: the folder {folder} {why} (create it first)")
    _probe(folder, target.name, label)
    return target


def check_output_dir(path: str | os.PathLike[str], what: str = "") -> Path:
    """A directory output: a directory, or absent with a nearest existing folder that
    accepts a new entry. Whether its contents may be replaced is the command's rule."""
    target = Path(path)
    label = _label(target, what)
    if target.exists() or target.is_symlink():
        st = os.stat(target) if target.exists() else None
        if st is None or not stat.S_ISDIR(st.st_mode):
            kind = describe(st.st_mode) if st is not None else "a dangling symbolic link"
            raise ConfigError(f"{label} is {kind}; give a directory (or a new name)")
        _probe(target, "out", label)
        return target
    folder = target.absolute().parent
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise ConfigError(f"{label}: {folder} is not a directory")
    _probe(folder, target.name, label)
    return target


def not_regular(path: str | os.PathLike[str]) -> str | None:
    """What ``path`` is when it exists and is not a regular file (``"a FIFO (named pipe)"``),
    else None: the check a reader makes before ``open``, which blocks on a FIFO."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return None if stat.S_ISREG(st.st_mode) else describe(st.st_mode)


def check_input(path: str | os.PathLike[str], what: str = "", dirs: bool = False) -> Path:
    """Refuse an input that is not a regular file (or directory with ``dirs``); a missing
    one passes (the command says what it wanted). ``stat`` never blocks, ``open`` may."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        return p
    except OSError as exc:
        raise ConfigError(f"{_label(p, what)}: cannot look at it ({exc.strerror or exc})") from exc
    if stat.S_ISREG(st.st_mode) or (dirs and stat.S_ISDIR(st.st_mode)):
        return p
    want = "a file or a directory" if dirs else "a file"
    raise ConfigError(f"{_label(p, what)} is {describe(st.st_mode)}; give {want} to read")


def check_socket(path: str | os.PathLike[str], what: str = "--socket") -> Path:
    """A Unix socket to create: absent or a (stale) socket, in an existing writable folder."""
    p = Path(path)
    label = _label(p, what)
    try:
        st: os.stat_result | None = os.lstat(p)
    except FileNotFoundError:
        st = None
    if st is not None and not stat.S_ISSOCK(st.st_mode):
        raise ConfigError(f"{label} is {describe(st.st_mode)}, not a socket; refusing to "
                          "replace it")
    if not p.parent.is_dir():
        raise ConfigError(f"{label}: the folder {p.parent} does not exist")
    _probe(p.parent, p.name, label)
    return p


def check_folder(path: str | os.PathLike[str], what: str) -> Path:
    """A folder the command reads from (``--models-dir``): it must exist and be one."""
    p = Path(path)
    if not p.is_dir():
        why = "does not exist" if not p.exists() else "is not a directory"
        raise ConfigError(f"{what} {p} {why}")
    return p


class _PathType:
    """An argparse ``type`` that keeps the text and marks the argument for the check."""

    __name__ = "path"

    def __call__(self, text: str) -> str:
        if not text:
            raise argparse.ArgumentTypeError("must not be empty")
        return text


class OutputFile(_PathType):
    """A file the command writes (see the module docstring); ``replace=True``: a file the
    command exists to replace (``recalibrate --install``), which needs no ``--force``."""

    def __init__(self, replace: bool = False) -> None:
        self.replace = replace

    def __call__(self, text: str) -> str:
        # `--install` alone (argparse passes its const "" through the type): the default target
        return text if self.replace and not text else super().__call__(text)


class OutputDir(_PathType):
    """A directory the command creates or fills."""


class OutputSocket(_PathType):
    """A Unix socket the command creates."""


class InputPath(_PathType):
    """A file (``dirs=True``: or a directory) the command reads."""

    def __init__(self, dirs: bool = False) -> None:
        self.dirs = dirs


def _parsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                yield from _parsers(sub)


def _has_output(parser: argparse.ArgumentParser) -> bool:
    return any(isinstance(a.type, OutputFile) and not a.type.replace for a in parser._actions)


def install_force(parser: argparse.ArgumentParser) -> None:
    """Give every (sub)parser that writes a file a ``--force`` of its own, if it has none."""
    for p in _parsers(parser):
        if _has_output(p) and "--force" not in p._option_string_actions:
            p.add_argument("--force", action="store_true",
                           help="replace existing output files")


def _chosen(parser: argparse.ArgumentParser,
            args: argparse.Namespace) -> Iterator[argparse.ArgumentParser]:
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            name = getattr(args, action.dest, None)
            if name in action.choices:
                yield from _chosen(action.choices[name], args)


def check_outputs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Apply the rule to every typed path of the parsed command line, inputs first."""
    actions = [a for p in _chosen(parser, args) for a in p._actions
               if isinstance(a.type, _PathType)]
    force = bool(getattr(args, "force", False))
    for inputs in (True, False):
        for action in actions:
            kind = action.type
            if isinstance(kind, InputPath) != inputs:
                continue
            values = getattr(args, action.dest, None)
            what = action.option_strings[0] if action.option_strings else ""
            for value in values if isinstance(values, list) else [values]:
                if not isinstance(value, str) or not value:
                    continue
                if isinstance(kind, InputPath):
                    check_input(value, what, dirs=kind.dirs)
                elif isinstance(kind, OutputFile):
                    check_output_file(value, force or kind.replace, what)
                elif isinstance(kind, OutputDir):
                    check_output_dir(value, what)
                elif isinstance(kind, OutputSocket):
                    check_socket(value, what)
