"""A signal to ``tactedge train`` / ``pretrain`` stops at a clean point and keeps what
``--resume`` needs, even in a run started without ``--resume``; under torchrun the
summary and the stop are said once, by rank 0."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tactedge import cli  # noqa: E402
from tactedge.data import save_dataset  # noqa: E402
from tactedge.data.synth import synthesize  # noqa: E402
from tactedge.train.loop import (  # noqa: E402
    Evaluation,
    LoopConfig,
    LoopResult,
    Progress,
    StepContext,
    StepOut,
    seed_everything,
    train_loop,
)
from tactedge.train.resume import Resume  # noqa: E402


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("stop") / "d.tds"
    save_dataset(synthesize(materials=3, per_class=16, seed=0, length=150), path)
    return path


def _toy_run(path: Path, every_epoch: bool, stop_at: tuple[int, int] | None = None
             ) -> LoopResult:
    g = np.random.default_rng(0)
    x = torch.from_numpy(g.normal(size=(24, 5)).astype(np.float32))
    y = torch.from_numpy((x[:, 0] > 0).long().numpy())
    seed_everything(0)
    model = torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.Dropout(0.2),
                                torch.nn.Linear(8, 2))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)

    def step(idx: np.ndarray, ctx: StepContext) -> StepOut:
        if (ctx.epoch, ctx.step) == stop_at:
            raise KeyboardInterrupt  # a signal lands mid-epoch
        it = torch.from_numpy(idx)
        return StepOut(torch.nn.functional.cross_entropy(model(x[it]), y[it]), int(idx.size))

    return train_loop(model, opt, 24, step, lambda ctx: 1e-2, LoopConfig(4, 6, 0),
                      evaluate=lambda e: Evaluation((float(e),)), progress=False,
                      resume=Resume(path, {"run": "toy"}, every_epoch=every_epoch))


def test_a_loop_without_resume_writes_its_checkpoint_at_a_stop_and_only_then(
        tmp_path: Path) -> None:
    ckpt = tmp_path / "resume.pt"
    straight = _toy_run(ckpt, every_epoch=False)
    assert straight.stopped == "completed" and not ckpt.exists()  # never written on the way
    stopped = _toy_run(ckpt, every_epoch=False, stop_at=(3, 2))
    assert stopped.stopped == "interrupted" and ckpt.is_file()
    assert torch.load(ckpt, weights_only=True)["epoch"] == 2  # the last finished epoch
    resumed = _toy_run(ckpt, every_epoch=True)
    assert resumed.resumed_epochs == 2
    assert all(torch.equal(straight.state[k], resumed.state[k]) for k in straight.state)


def _argv(command: str, data: Path, out: Path, *extra: str) -> list[str]:
    what = ["--method", "ae", "--split", "50/50"] if command == "pretrain" else ["--split",
                                                                                  "50/50"]
    return [command, *what, "--data", str(data), "--out", str(out), "--profile", "smoke",
            "--epochs", "4", "--threads", "1", "--device", "cpu", *extra]


def _weights(out: Path) -> dict[str, Any]:
    name = "encoder.pt" if (out / "encoder.pt").exists() else "model.pt"
    state: dict[str, Any] = torch.load(out / name, weights_only=True)
    return state


@pytest.mark.slow
@pytest.mark.parametrize(("command", "signum"), [("train", "SIGINT"),
                                                 ("pretrain", "SIGTERM")])
def test_a_run_without_resume_stopped_by_a_signal_keeps_its_checkpoint(
        command: str, signum: str, data: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Stopped after epoch 2 of 4 (a real signal, sent as the second epoch ends), the run
    exits with its signal, writes its epoch checkpoint although it had no --resume, and
    says so; the same command with --resume ends bit for bit where an unbroken run ends."""
    straight = tmp_path / "straight"
    assert cli.main(_argv(command, data, straight, "--quiet")) == 0
    assert not (straight / "resume.pt").exists()  # a run that finishes leaves none
    capsys.readouterr()

    real = Progress.end_epoch

    def end_epoch(self: Progress, epoch: int, summary: str) -> None:
        real(self, epoch, summary)
        if epoch == 2:
            os.kill(os.getpid(), getattr(signal, signum))

    monkeypatch.setattr(Progress, "end_epoch", end_epoch)
    out = tmp_path / "stopped"
    assert cli.main(_argv(command, data, out)) == 128 + getattr(signal, signum)
    err = capsys.readouterr().err
    assert (out / "resume.pt").is_file(), err
    assert f"the same command with --resume goes on from {out / 'resume.pt'}" in err
    monkeypatch.setattr(Progress, "end_epoch", real)

    assert cli.main(_argv(command, data, out, "--resume")) == 0
    err = capsys.readouterr().err
    assert "resuming after" in err and " 2/4 " in err, err
    assert not (out / "resume.pt").exists()  # done: the checkpoint is gone
    a, b = _weights(straight), _weights(out)
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ranks(argv: list[str], world: int = 2) -> list[subprocess.Popen[str]]:
    """``world`` processes of ``python -m tactedge ARGV`` as torchrun starts them."""
    port = str(_free_port())
    procs = []
    for rank in range(world):
        env = {**os.environ, "RANK": str(rank), "LOCAL_RANK": str(rank),
               "WORLD_SIZE": str(world), "LOCAL_WORLD_SIZE": str(world),
               "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": port, "OMP_NUM_THREADS": "1"}
        procs.append(subprocess.Popen([sys.executable, "-m", "tactedge", *argv], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True))
    return procs


@pytest.mark.slow
def test_under_torchrun_rank_0_alone_says_the_summary_and_the_stop(data: Path,
                                                                   tmp_path: Path) -> None:
    """Two gloo ranks of ``tactedge pretrain`` on the smoke profile: a finished run prints
    its summary once; a run stopped by SIGTERM (torchrun forwards it to every rank) exits
    143 on every rank, and rank 0 alone says what it keeps, without promising a --resume
    that torchrun refuses."""
    argv = _argv("pretrain", data, tmp_path / "done", "--json")
    procs = _ranks(argv)
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e for _, e in outs]
    assert json.loads(outs[0][0])["epochs_run"] == 4
    assert outs[1] == ("", "")  # rank 1 says nothing
    assert (tmp_path / "done" / "encoder.pt").is_file()

    argv = _argv("pretrain", data, tmp_path / "stopped", "--epochs", "400")
    procs = _ranks(argv)
    try:
        assert procs[0].stderr is not None
        for line in procs[0].stderr:  # rank 0's progress: one line per epoch
            if line.startswith("ae epoch 2/400"):
                break
        else:
            raise AssertionError("rank 0 ended before its second epoch")
        for p in procs:
            p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 300
        outs = [p.communicate(timeout=max(1.0, deadline - time.monotonic())) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [143, 143], [e for _, e in outs]
    said = [ln for ln in outs[0][1].splitlines() if ln.startswith("stopped after epoch")]
    assert len(said) == 1, outs[0][1]
    assert "not kept under torchrun" in said[0] and "--resume goes on" not in said[0]
    assert outs[0][0] == "" and outs[1][0] == ""  # no summary that looks like a finished run
    assert "stopped after epoch" not in outs[1][1] and "Traceback" not in outs[1][1], outs[1][1]
    assert (tmp_path / "stopped" / "encoder.pt").is_file()
