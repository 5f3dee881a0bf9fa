"""Every command, one rule for files and numbers (``tactedge._cli_types``).

The commands are not listed here: they are read from ``tactedge.cli.COMMANDS`` and
their parsers, so a new command is driven too. Each one is run in-process through
``tactedge.cli.main`` with its ``run`` replaced by a spy, so that "no work before a
refusal" is a fact the test sees (the spy was never called), for every generated
output (a new file, an existing one with and without ``--force``, a directory, a
FIFO, a missing folder, an unwritable folder, a character device like /dev/null)
and every generated number (0, negative, inf, nan, huge).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import stat
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tactedge import cli
from tactedge._cli_types import (
    InputPath,
    Number,
    OutputDir,
    OutputFile,
    OutputSocket,
    install_force,
)

PATH_TYPES = (InputPath, OutputDir, OutputFile, OutputSocket)
ROOT = os.geteuid() == 0


@dataclass(frozen=True)
class Leaf:
    """One (sub)command: the words that name it, its parser, the module whose run is spied."""

    words: tuple[str, ...]
    parser: argparse.ArgumentParser
    module: str


def _leaves(words: tuple[str, ...], parser: argparse.ArgumentParser,
            module: str) -> Iterator[Leaf]:
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield Leaf(words, parser, module)
        return
    for name, sub in subs[0].choices.items():
        yield from _leaves((*words, name), sub, module)


def all_leaves() -> list[Leaf]:
    out: list[Leaf] = []
    for name, (module, _help) in cli.COMMANDS.items():
        parser = argparse.ArgumentParser(prog=f"tactedge {name}")
        importlib.import_module(module).add_arguments(parser)
        install_force(parser)  # as the CLI does
        out.extend(_leaves((name,), parser, module))
    return out


LEAVES = all_leaves()


def _arguments(leaf: Leaf) -> list[argparse.Action]:
    return [a for a in leaf.parser._actions
            if not isinstance(a, argparse._HelpAction | argparse._SubParsersAction)]


def _valid_number(kind: Number) -> str:
    if kind.lo is None:
        return "1"
    value = kind.lo + (1 if kind.lo_open or kind.lo < 0 else 0)
    if kind.hi is not None and value >= kind.hi:
        value = (kind.lo + kind.hi) / 2
    return str(int(value)) if kind.integer else repr(float(value))


class Files:
    """The inputs a command's required arguments get when the case is about another one."""

    def __init__(self, root: Path, outputs: Path | None = None) -> None:
        self.root = outputs or root
        self.input = root / "input.bin"
        self.input.write_bytes(b"an input the spied command never reads")

    def filler(self, action: argparse.Action) -> list[str]:
        kind = action.type
        if isinstance(kind, InputPath):
            value = str(self.input)
        elif isinstance(kind, OutputFile | OutputSocket):
            value = str(self.root / f"fill-{action.dest}")
        elif isinstance(kind, OutputDir):
            value = str(self.root / f"fill-{action.dest}-dir")
        elif isinstance(kind, Number):
            value = _valid_number(kind)
        elif action.choices:
            value = str(next(iter(action.choices)))
        else:
            value = "a,b" if action.dest == "labels" else "N,L,T" if action.dest == "layout" \
                else "x"
        n = action.nargs if isinstance(action.nargs, int) else 1
        return [value] * n


def argv_for(leaf: Leaf, files: Files, given: dict[str, list[str]]) -> list[str]:
    """A command line with ``given`` (dest -> values) and every required argument filled."""
    chosen: set[str] = set(given)
    for group in leaf.parser._mutually_exclusive_groups:
        if group.required and not any(a.dest in chosen for a in group._group_actions):
            chosen.add(group._group_actions[0].dest)
    positional: list[str] = []
    options: list[str] = []
    for action in _arguments(leaf):
        needed = action.required or action.dest in chosen
        if not action.option_strings and action.nargs != "?":
            needed = True
        if not needed:
            continue
        if isinstance(action, argparse._StoreTrueAction):
            options.append(action.option_strings[0])
            continue
        values = given.get(action.dest) or files.filler(action)
        if action.option_strings and len(values) == 1:  # --x=-inf: not taken for an option
            options.append(f"{action.option_strings[0]}={values[0]}")
        elif action.option_strings:
            options += [action.option_strings[0], *values]
        else:
            positional += values
    return [*leaf.words, *positional, *options]


class Spy:
    def __init__(self) -> None:
        self.calls: list[argparse.Namespace] = []

    def __call__(self, args: argparse.Namespace) -> int:
        self.calls.append(args)
        return 0


def drive(leaf: Leaf, argv: list[str], monkeypatch: pytest.MonkeyPatch,
          capsys: pytest.CaptureFixture[str]) -> tuple[int, str, Spy]:
    spy = Spy()
    monkeypatch.setattr(importlib.import_module(leaf.module), "run", spy)
    capsys.readouterr()
    rc = cli.main(argv)  # an exception escaping here is a traceback for the user
    err = capsys.readouterr().err
    assert "Traceback" not in err, (argv, err)
    return rc, err, spy


# ---- what each kind of output or input accepts ------------------------------------------

SCENARIOS = ("new", "existing", "directory", "fifo", "missing-folder", "special")


def _special(path: Path) -> str:
    """A /dev/null twin where we may make device nodes (root), else a FIFO."""
    if ROOT:
        try:
            os.mknod(path, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
            return "a character device"
        except OSError:
            pass
    os.mkfifo(path)
    return "a FIFO"


def make(scenario: str, root: Path) -> tuple[Path, str]:
    """The path a scenario gives, and what it is (for the refusal's words)."""
    path = root / f"target-{scenario}"
    if scenario == "existing":
        path.write_bytes(b"a good old file")
        return path, "exists"
    if scenario == "directory":
        path.mkdir()
        return path, "is a directory"
    if scenario == "fifo":
        os.mkfifo(path)
        return path, "FIFO"
    if scenario == "missing-folder":
        return root / "no-such-folder" / "target", "does not exist"
    if scenario == "special":
        return path, _special(path)
    return path, ""


def expected_ok(kind: Any, scenario: str, force: bool) -> bool:
    if isinstance(kind, InputPath):  # a missing input is the command's to name (what it wanted)
        return scenario in ("new", "existing", "missing-folder") or (
            scenario == "directory" and kind.dirs)
    if isinstance(kind, OutputDir):
        return scenario in ("new", "directory", "missing-folder")
    if isinstance(kind, OutputSocket):
        return scenario == "new"
    assert isinstance(kind, OutputFile)
    return scenario == "new" or (scenario == "existing" and (force or kind.replace))


def _state(root: Path) -> dict[str, tuple[int, int, int, bytes | None]]:
    """Every entry under ``root``: mode, device number, inode and (regular files) content."""
    out = {}
    for p in sorted(root.rglob("*")):
        st_ = os.lstat(p)
        body = p.read_bytes() if stat.S_ISREG(st_.st_mode) else None
        out[str(p.relative_to(root))] = (st_.st_mode, st_.st_rdev, st_.st_ino, body)
    return out


PATH_CASES = [
    pytest.param(leaf, action.dest, id=f"{' '.join(leaf.words)} {action.dest}")
    for leaf in LEAVES for action in _arguments(leaf) if isinstance(action.type, PATH_TYPES)
]


@pytest.mark.parametrize(("leaf", "dest"), PATH_CASES)
def test_every_path_argument_follows_the_rule(leaf: Leaf, dest: str, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    action = next(a for a in _arguments(leaf) if a.dest == dest)
    for scenario in SCENARIOS:
        for force in (False, True):
            if force and "--force" not in leaf.parser._option_string_actions:
                continue
            root = tmp_path / f"{scenario}-{force}"
            root.mkdir()
            files = Files(root)
            path, says = make(scenario, root)
            given = {dest: [str(path)] * (action.nargs if isinstance(action.nargs, int) else 1)}
            if force:
                given["force"] = []
            argv = argv_for(leaf, files, given)
            before = _state(root)
            rc, err, spy = drive(leaf, argv, monkeypatch, capsys)
            assert _state(root) == before, (argv, "something was created, changed or left")
            if expected_ok(action.type, scenario, force):
                assert rc == 0 and len(spy.calls) == 1, (argv, err)
                continue
            assert rc == 1 and spy.calls == [], (argv, rc, err)  # refused before any work
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith(f"tactedge {leaf.words[0]}: error:")
            assert str(path) in lines[0], (argv, err)  # the user's path, as given
            if action.option_strings:
                assert action.option_strings[0] in lines[0]
            if scenario == "existing" and not isinstance(action.type, OutputFile):
                says = "is a regular file"  # where a directory or a socket was wanted
            assert says in lines[0], (argv, says, err)


@pytest.mark.skipif(not ROOT and not os.access(tempfile.gettempdir(), os.W_OK),
                    reason="needs a temporary folder")
def test_an_unwritable_folder_is_refused_before_any_work(tmp_path: Path) -> None:
    """Every file, directory and socket output into a folder the user cannot write: as an
    unprivileged user (root writes anywhere: the test then drops to nobody with setpriv)."""
    base = Path(tempfile.mkdtemp(prefix="tactedge-ro-"))
    try:
        base.chmod(0o755)
        writable = base / "w"
        writable.mkdir(mode=0o777)
        writable.chmod(0o777)  # where the other outputs of a command line go
        files = Files(base, writable)
        files.input.chmod(0o644)
        ro = base / "ro"
        ro.mkdir(mode=0o555)
        ro.chmod(0o555)
        cases = []
        for leaf in LEAVES:
            for action in _arguments(leaf):
                if isinstance(action.type, OutputFile | OutputDir | OutputSocket):
                    cases.append(argv_for(leaf, files, {action.dest: [str(ro / "target")]}))
        prefix: list[str] = []
        if ROOT:
            if not Path("/usr/bin/setpriv").exists():
                pytest.skip("root, and no setpriv to run as an unprivileged user")
            prefix = ["/usr/bin/setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]
        done = subprocess.run([*prefix, sys.executable, "-c", DRIVER, json.dumps(cases)],
                              capture_output=True, text=True, timeout=600, cwd=base)
        if ROOT and "Permission denied" in done.stderr and not done.stdout:
            pytest.skip(f"nobody cannot run this interpreter: {done.stderr.strip()[:200]}")
        results = json.loads(done.stdout)
        errs = done.stderr.strip().splitlines()
        assert len(results) == len(cases) == len(errs) and len(cases) >= 10
        for argv, (rc, calls), line in zip(cases, results, errs, strict=True):
            assert rc == 1 and calls == 0, (argv, line)
            assert f"cannot create a file in {ro}" in line, (argv, line)
        assert list(ro.iterdir()) == []
    finally:
        (base / "ro").chmod(0o755)
        subprocess.run(["rm", "-rf", str(base / "w")], check=False)
        for p in sorted(base.rglob("*"), reverse=True):
            p.rmdir() if p.is_dir() else p.unlink()
        base.rmdir()


# Runs each command line with its command's run spied; prints [status, runs] per line.
DRIVER = """
import importlib, json, sys
from tactedge import cli
calls = []
results = []
for argv in json.loads(sys.argv[1]):
    module = importlib.import_module(cli.COMMANDS[argv[0]][0])
    module.run = lambda args: calls.append(argv) or 0
    n = len(calls)
    results.append([cli.main(argv), len(calls) - n])
print(json.dumps(results))
"""


# ---- numbers --------------------------------------------------------------------------

NUMBER_CASES = [
    pytest.param(leaf, action.dest, id=f"{' '.join(leaf.words)} {action.dest}")
    for leaf in LEAVES for action in _arguments(leaf) if isinstance(action.type, Number)
]
NUMBERS = ("0", "-1", "-0.5", "inf", "-inf", "nan", "1e308", "1" + "0" * 30)


def _in_range(kind: Number, value: float) -> bool:
    if kind.lo is not None and (value <= kind.lo if kind.lo_open else value < kind.lo):
        return False
    return kind.hi is None or (value < kind.hi if kind.hi_open else value <= kind.hi)


@pytest.mark.parametrize(("leaf", "dest"), NUMBER_CASES)
def test_every_number_is_finite_and_in_range(leaf: Leaf, dest: str, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    action = next(a for a in _arguments(leaf) if a.dest == dest)
    kind = action.type
    assert isinstance(kind, Number)
    files = Files(tmp_path)
    for text in NUMBERS:
        n = action.nargs if isinstance(action.nargs, int) else 1
        argv = argv_for(leaf, files, {dest: [text] * n})
        rc, err, spy = drive(leaf, argv, monkeypatch, capsys)
        value = float(text)
        ok = value == value and abs(value) != float("inf") and _in_range(kind, value) and (
            not kind.integer or "." not in text and "e" not in text and "n" not in text)
        if ok:
            assert rc == 0 and len(spy.calls) == 1, (argv, err)
            got = getattr(spy.calls[0], dest)
            assert (got[0] if isinstance(got, list) else got) == (int(text) if kind.integer
                                                                  else value)
            continue
        assert rc == 2 and spy.calls == [], (argv, err)
        last = err.strip().splitlines()[-1]
        assert last.startswith(f"tactedge {' '.join(leaf.words)}: error: argument "
                               f"{action.option_strings[0] if action.option_strings else ''}")
        if n > 1 and text.startswith("-") and "expected" in last:
            continue  # --target-scale -inf -inf: argparse takes "-inf" for an option
        assert "must be" in last and "got " in last, (argv, last)
    # huge is refused everywhere: no number runs a command for ever or past memory
    assert kind.hi is not None and kind.hi <= 2**63


NUMBER_ACTIONS = [(leaf, a) for leaf in LEAVES for a in _arguments(leaf)
                  if isinstance(a.type, Number)]


@settings(max_examples=300, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.integers(0, len(NUMBER_ACTIONS) - 1),
       number=st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                        st.integers(-10**40, 10**40)))
@pytest.mark.slow
def test_generated_numbers_never_give_a_traceback(which: int, number: float,
                                                  monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str],
                                                  tmp_path_factory: pytest.TempPathFactory
                                                  ) -> None:
    leaf, action = NUMBER_ACTIONS[which]
    kind = action.type
    assert isinstance(kind, Number)
    files = Files(tmp_path_factory.mktemp("n"))
    text = str(number)
    n = action.nargs if isinstance(action.nargs, int) else 1
    rc, err, spy = drive(leaf, argv_for(leaf, files, {action.dest: [text] * n}),
                         monkeypatch, capsys)
    assert rc in (0, 2), err
    if n > 1 and text.startswith("-") and "expected" in err:
        return  # --target-scale -1e+16 ...: argparse takes it for an option (status 2)
    if rc == 0:
        got = getattr(spy.calls[0], action.dest)
        got = got[0] if isinstance(got, list) else got
        assert got == got and abs(got) != float("inf") and _in_range(kind, got)
    else:
        assert spy.calls == [] and "must be" in err.strip().splitlines()[-1]


def test_every_argument_that_names_a_file_or_a_number_is_typed() -> None:
    """The rule is for free only if it is used: no raw int/float, no untyped output."""
    outputs = {"out", "plot", "capture", "install"}  # recalibrate's --socket is the daemon's
    for leaf in LEAVES:
        for action in _arguments(leaf):
            where = f"{' '.join(leaf.words)} {action.option_strings or action.dest}"
            assert action.type not in (int, float), f"{where}: type=Number(...)"
            if action.dest in outputs:
                assert isinstance(action.type, OutputFile | OutputDir | OutputSocket), where
            if leaf.words == ("daemon",) and action.dest == "socket":
                assert isinstance(action.type, OutputSocket)
        if any(isinstance(a.type, OutputFile) and not a.type.replace for a in _arguments(leaf)):
            assert "--force" in leaf.parser._option_string_actions, leaf.words


# ---- the real commands, not spied -----------------------------------------------------

def test_data_synth_never_writes_through_a_special_file(tmp_path: Path) -> None:
    """The defect as met: ``data synth --out /dev/null`` (root) replaced the device node."""
    special = tmp_path / "null"
    what = _special(special)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    before = _state(tmp_path)
    for target in (special, fifo):
        for extra in ([], ["--force"]):
            done = subprocess.run(
                [sys.executable, "-m", "tactedge", "data", "synth", "--out", str(target),
                 "--materials", "1", "--per-class", "1", "--length", "8", *extra],
                capture_output=True, text=True, timeout=120)  # a FIFO opened would hang
            assert done.returncode == 1, done.stderr
            said = what if target == special else "a FIFO"
            assert done.stderr == (f"tactedge data: error: --out {target} is {said}"
                                   f"{' (named pipe)' if said == 'a FIFO' else ''}, not a "
                                   "regular file; refusing to write through or over it\n")
    assert _state(tmp_path) == before


def test_readers_refuse_a_fifo_instead_of_waiting_for_ever(tmp_path: Path) -> None:
    import tactedge as te

    fifo = tmp_path / "model.onnx"
    os.mkfifo(fifo)
    for args in (["info", str(fifo)], ["data", "info", str(fifo)],
                 ["data", "import", str(fifo), "--out", str(tmp_path / "x.tds"), "--layout",
                  "N,L,T", "--rate", "750", "--unlabelled"]):
        done = subprocess.run([sys.executable, "-m", "tactedge", *args], capture_output=True,
                              text=True, timeout=120)
        assert done.returncode == 1 and f"{fifo} is a FIFO (named pipe)" in done.stderr, args
    # and the SDK: the same refusal, no open
    with pytest.raises(te.errors.BundleError, match="is a FIFO"):
        te.Bundle.load(fifo)
    with pytest.raises(te.errors.DatasetError, match="is a FIFO"):
        te.load_dataset(fifo)
    with pytest.raises(te.errors.DatasetError, match=f"{tmp_path} is a directory"):
        te.load_dataset(tmp_path)


def test_a_corpus_larger_than_memory_is_refused_before_drawing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "big.tds"
    assert cli.main(["data", "synth", "--out", str(out), "--per-class", "100000000"]) == 1
    err = capsys.readouterr().err
    assert "3600000000 samples × 1000 steps × 16 taxels need" in err and "GiB" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_the_daemon_config_file_gets_the_flags_number_rule(tmp_path: Path) -> None:
    from tactedge.daemon.config import DaemonConfig, load_toml
    from tactedge.errors import ConfigError

    for text, says in (("status_period = inf", "status_period must be a finite number"),
                       ("stall_timeout = nan", "stall_timeout must be a finite number"),
                       ("status_period = 1e308", "status_period must be <= 31536000 s"),
                       ("client_queue = 0", "client_queue must be >= 1, got 0"),
                       ("max_clients = 100000000000", "max_clients must be <= 65536")):
        path = tmp_path / "d.toml"
        path.write_text(text + "\n")
        with pytest.raises(ConfigError, match=says):
            DaemonConfig.build(load_toml(path), {})


def test_daemon_paths_from_flags_and_file_are_checked_before_the_skin(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    never = "replay:///no/such/capture.tecap"  # opening it would be the error seen
    gone = tmp_path / "no-such-models"
    assert cli.main(["daemon", "--source", never, "--models-dir", str(gone)]) == 1
    assert capsys.readouterr().err == f"tactedge daemon: error: models_dir {gone} does not exist\n"
    conf = tmp_path / "d.toml"
    conf.write_text(f'socket = "{tmp_path}"\n')
    assert cli.main(["daemon", "--source", never, "--config", str(conf)]) == 1
    assert capsys.readouterr().err == (f"tactedge daemon: error: socket {tmp_path} is a "
                                       "directory, not a socket; refusing to replace it\n")


# ---- signals, ranks and the messages of single commands -------------------------------

@pytest.mark.parametrize(("command", "function"), [
    ("train", "tactedge.train.supervised:train_supervised"),
    ("pretrain", "tactedge.train.pretrain:pretrain"),
])
@pytest.mark.parametrize("signum", ["SIGINT", "SIGTERM"])
def test_a_stopped_run_says_how_to_go_on_and_exits_with_its_signal(
        command: str, function: str, signum: str, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """The loop keeps the best epoch when a signal lands (it catches the interrupt): the
    command must still end as the signal asks, 130 or 143, and not look finished."""
    import signal

    pytest.importorskip("torch")
    module, name = function.split(":")

    def stopped_mid_epoch(req: Any) -> dict[str, Any]:
        try:
            os.kill(os.getpid(), getattr(signal, signum))  # a real signal, as from a user
            raise AssertionError("the signal did not interrupt")
        except KeyboardInterrupt:  # what train_loop does: keep the best epoch so far
            pass
        return {"metrics": {"stopped": "interrupted", "epochs_run": 3, "best_epoch": 2}}

    monkeypatch.setattr(importlib.import_module(module), name, stopped_mid_epoch)
    data = tmp_path / "d.tds"
    data.write_bytes(b"never read")
    out = tmp_path / "run"
    extra = ["--method", "ae", "--split", "50/50"] if command == "pretrain" else []
    for resume in ([], ["--resume"]):
        rc = cli.main([command, "--data", str(data), "--out", str(out), *extra, *resume])
        captured = capsys.readouterr()
        assert rc == 128 + getattr(signal, signum)
        assert captured.out == ""  # no summary that looks like a finished run
        said = captured.err.strip().splitlines()
        assert len(said) == 1 and said[0].startswith(f"stopped after epoch 3: {out} holds ")
        if resume:
            assert f"the same command with --resume goes on from {out / 'resume.pt'}" in said[0]
        else:
            assert "run it with --resume to go on after a stop" in said[0]


def test_under_torchrun_only_rank_0_prints_the_summary(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    pytest.importorskip("torch")
    config = {"metrics": {"stopped": "completed", "final_loss": 0.5, "target_std": 1.0,
                          "epochs_run": 1},
              "timing": {"fit_seconds": 1.0, "seconds_per_epoch": 1.0, "device": "cpu"},
              "method": "ae", "pretrain": {"latent": "prepool"}, "profile": {"name": "smoke"},
              "seed": 0, "split": {"name": "50/50"}, "data": {"used": 10}}
    monkeypatch.setattr(importlib.import_module("tactedge.train.pretrain"), "pretrain",
                        lambda req: config)
    data = tmp_path / "d.tds"
    data.write_bytes(b"never read")
    argv = ["pretrain", "--method", "ae", "--split", "50/50", "--data", str(data), "--out",
            str(tmp_path / "enc")]
    printed = []
    for rank in ("0", "1"):
        monkeypatch.setenv("RANK", rank)
        assert cli.main(argv) == 0
        printed.append(capsys.readouterr().out)
    assert printed[0].startswith("ae (prepool latent, smoke profile, seed 0) on 10 samples")
    assert printed[1] == ""


def test_recalibrate_names_the_users_files_and_labels(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    from tactedge.runtime.bundle import default_model_path

    trunc = tmp_path / "trunc.onnx"
    trunc.write_bytes(default_model_path().read_bytes()[:4096])
    out = tmp_path / "new.onnx"
    assert cli.main(["recalibrate", "--model", str(trunc), "--out", str(out), "--data",
                     str(tmp_path / "shots.tds")]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"tactedge recalibrate: error: {trunc}: not a readable ONNX model")
    for labels in ("a,,b", "a,b,a", ","):
        assert cli.main(["recalibrate", "--source", "replay:///no/such.tecap", "--labels",
                         labels, "--out", str(out)]) == 1
        assert capsys.readouterr().err == (
            f"tactedge recalibrate: error: --labels {labels!r}: every label must be named once "
            "(no empty or repeated names)\n")
    assert list(tmp_path.iterdir()) == [trunc]


def test_bench_says_which_data_the_shipped_model_wants(capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    from tactedge.runtime.bundle import Bundle, default_model_path

    assert cli.main(["bench", str(default_model_path())]) == 1
    err = capsys.readouterr().err
    made_from = Bundle.load(default_model_path()).metadata.provenance["dataset"]
    assert made_from.startswith("synthetic skin v2: tactedge data synth --per-class ")
    assert f"the bundle was made from {made_from}" in err and "pass --data PATH" in err
    assert " is not at " not in err  # a description is not a path


def test_a_stopped_grid_says_what_it_keeps_and_exits_with_its_signal(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import signal

    pytest.importorskip("torch")

    def stopped(req: Any) -> dict[str, Any]:
        os.kill(os.getpid(), signal.SIGTERM)  # lands in a cell; nothing catches it
        raise AssertionError("the signal did not interrupt")

    monkeypatch.setattr(importlib.import_module("tactedge.experiment.grid"), "run_grid",
                        stopped)
    data = tmp_path / "d.tds"
    data.write_bytes(b"never read")
    grid = tmp_path / "grid"
    assert cli.main(["experiment", "table2", "--data", str(data), "--out", str(grid)]) == 143
    assert capsys.readouterr().err == (
        f"stopped: the finished cells (and the epoch checkpoints of the cells that were "
        f"running) are kept in {grid}; the same command goes on from them\n")
