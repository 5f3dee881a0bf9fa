"""The CLI as a Unix tool: a closed stdout, and the robot-side install without torch."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest
from runtime_bundles import make_metadata, write_bundle

from tactedge.data import save_dataset
from tactedge.data.synth import synthesize

# Makes ``import torch`` (and onnx, the rest of the train extra) fail as on the
# robot-side install, then runs the CLI; prints which torch modules got loaded.
NO_TORCH = """
import sys

class NoTrainExtra:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in ("torch", "onnx", "onnxscript"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

if sys.argv[1] == "block":
    sys.meta_path.insert(0, NoTrainExtra())
from tactedge.cli import main
rc = main(sys.argv[2:])
print("torch modules:", sorted(m for m in sys.modules if m.partition(".")[0] == "torch"),
      file=sys.stderr)
sys.exit(rc)
"""


def _tactedge(*args: str, stdout: int = subprocess.PIPE) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tactedge", *args], stdout=stdout,
                          stderr=subprocess.PIPE, text=True, timeout=300)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A small dataset and a bundle whose classes, window and split fit it."""
    root = tmp_path_factory.mktemp("tiny")
    ds = synthesize(materials=3, per_class=12, seed=0, length=20)
    data = root / "tiny.tds"
    save_dataset(ds, data)
    meta = dataclasses.replace(
        make_metadata(length=20, stride=5, classes=3), class_names=ds.class_names,
        provenance={"dataset": "tiny.tds", "method": "linear", "split": "full", "seed": 0,
                    "code_version": "test"})
    return data, write_bundle(root / "tiny.onnx", meta)


def _into_a_closed_pipe(*args: str) -> subprocess.CompletedProcess[str]:
    """Run the CLI with stdout into a pipe whose reader, ``head -1``, has already exited."""
    r, w = os.pipe()
    head = subprocess.Popen(["head", "-1"], stdin=r, stdout=subprocess.DEVNULL)
    os.close(r)
    os.write(w, b"the one line head wanted\n")
    assert head.wait(timeout=30) == 0  # head read its line and left: nobody reads any more
    try:
        return _tactedge(*args, stdout=w)
    finally:
        os.close(w)


@pytest.mark.parametrize("command", ["info", "data-info", "demo"])
def test_a_closed_stdout_ends_the_command_quietly(tiny: tuple[Path, Path], command: str) -> None:
    data, bundle = tiny
    args = {"info": ["info"], "data-info": ["data", "info", str(data), "--json"],
            "demo": ["demo", "--model", str(bundle), "--speed", "max", "--seconds", "0.2",
                     "--json"]}[command]
    done = _into_a_closed_pipe(*args)
    assert done.returncode == 141, done.stderr
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr
    # and in a real shell pipeline: head prints the first line, tactedge says nothing
    line = " ".join(f"'{a}'" for a in [sys.executable, "-m", "tactedge", *args])
    shell = subprocess.run(["bash", "-c", f"{line} | head -1"], capture_output=True, text=True,
                           timeout=300)
    assert shell.returncode == 0 and shell.stdout.strip()
    assert "Traceback" not in shell.stderr and "BrokenPipe" not in shell.stderr


def _no_torch(*args: str, block: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", NO_TORCH, "block" if block else "open", *args],
                          capture_output=True, text=True, timeout=300)


def test_workstation_commands_name_the_extra_without_torch(tiny: tuple[Path, Path],
                                                           tmp_path: Path) -> None:
    data, bundle = tiny
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for args in (["train", "--data", str(data), "--out", str(tmp_path / "new-run")],
                 ["eval", str(run_dir), "--data", str(data)],
                 ["export", str(run_dir), "--out", str(tmp_path / "m.onnx")],
                 ["bench", str(bundle), "--baseline", str(run_dir), "--data", str(data)]):
        done = _no_torch(*args)
        err = done.stderr.replace(done.stderr.splitlines()[-1], "").strip()  # the probe line
        assert done.returncode == 1, (args, done.stderr)
        assert "Traceback" not in err and len(err.splitlines()) == 1, (args, err)
        assert f"tactedge {args[0]}: error:" in err and "pip install 'tactedge[train]'" in err
    assert not (tmp_path / "new-run").exists() and not (tmp_path / "m.onnx").exists()


def test_eval_of_a_bundle_needs_no_torch(tiny: tuple[Path, Path]) -> None:
    data, bundle = tiny
    blocked = _no_torch("eval", str(bundle), "--data", str(data), "--json")
    assert blocked.returncode == 0, blocked.stderr
    assert '"accuracy"' in blocked.stdout
    # with torch installed, it still does not load it
    free = _no_torch("eval", str(bundle), "--data", str(data), "--json", block=False)
    assert free.returncode == 0, free.stderr
    assert free.stderr.strip().splitlines()[-1] == "torch modules: []"
    assert free.stdout == blocked.stdout


@pytest.mark.slow
def test_the_readme_example_of_141_is_true() -> None:
    """``tactedge demo | head -1``: the reader leaves after the first line; the demo's next
    line meets a closed pipe and it exits 141 in silence. The reader here is this test: it
    reads one line and closes the pipe (what head does), so no race with head's exit."""
    proc = subprocess.Popen([sys.executable, "-m", "tactedge", "demo"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    first = proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=300) == 141, err
    assert first.startswith("tactedge demo: ") and err == ""


def test_table2_on_the_robot_side_install_refuses_before_writing(tiny: tuple[Path, Path],
                                                                 tmp_path: Path) -> None:
    data, _ = tiny
    grid = tmp_path / "grid"
    done = _no_torch("experiment", "table2", "--data", str(data), "--out", str(grid),
                     "--profile", "smoke", "--seeds", "1")
    err = done.stderr.strip().splitlines()[:-1]  # the last line is the probe's
    assert done.returncode == 1 and len(err) == 1, done.stderr
    assert err[0].startswith("tactedge experiment: error:") and "tactedge[train]" in err[0]
    assert "not available yet" not in done.stderr
    assert not grid.exists() and list(tmp_path.iterdir()) == []
