"""Epoch checkpoints: a run killed after epoch k and started again ends bit for bit where
an uninterrupted run ends; checkpoints of another run or unreadable ones are set aside."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from torch import nn  # noqa: E402

from tactedge.train.loop import (  # noqa: E402
    Evaluation,
    LoopConfig,
    LoopResult,
    StepContext,
    StepOut,
    seed_everything,
    train_loop,
)
from tactedge.train.resume import Resume  # noqa: E402

N, EPOCHS = 48, 5


def _toy(seed: int) -> nn.Module:
    seed_everything(seed)
    # dropout draws from torch's generator, BatchNorm keeps running statistics: both must
    # survive a restart for the run to continue bit for bit
    return nn.Sequential(nn.Linear(6, 16), nn.BatchNorm1d(16), nn.ReLU(), nn.Dropout(0.3),
                         nn.Linear(16, 3))


def _run(tmp: Path | None, seed: int = 0, stop_at: tuple[int, int] | None = None,
         patience: int | None = None, identity: dict[str, Any] | None = None,
         init_seed: int | None = None) -> tuple[nn.Module, LoopResult]:
    g = np.random.default_rng(3)
    x = torch.from_numpy(g.normal(size=(N, 6)).astype(np.float32))
    y = torch.from_numpy((x[:, 0] > 0).long().numpy() + (x[:, 1] > 1).long().numpy())
    model = _toy(seed if init_seed is None else init_seed)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)

    def step(idx: np.ndarray, ctx: StepContext) -> StepOut:
        if stop_at is not None and (ctx.epoch, ctx.step) == stop_at:
            raise KeyboardInterrupt  # the process is stopped here (SIGINT / SIGTERM)
        it = torch.from_numpy(idx)
        loss = nn.functional.cross_entropy(model(x[it]), y[it])
        return StepOut(loss, int(idx.size))

    def evaluate(epoch: int) -> Evaluation:
        model.eval()
        with torch.no_grad():
            acc = float((model(x).argmax(1) == y).float().mean())
        # a score that never improves after epoch 2 lets patience end the run early
        score = -abs(epoch - 2) if patience is not None else acc
        return Evaluation((score,), {"val_accuracy": acc})

    resume = Resume(tmp, identity or {"run": "toy"}) if tmp is not None else None
    result = train_loop(model, opt, N, step, lambda ctx: 1e-2 * (0.9 ** ctx.global_step),
                        LoopConfig(EPOCHS, 8, seed, patience), evaluate=evaluate,
                        progress=True, resume=resume)
    return model, result


def _same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


def _without_seconds(history: list[dict[str, float]]) -> list[dict[str, float]]:
    return [{k: v for k, v in h.items() if k != "seconds"} for h in history]


def test_a_run_stopped_after_epoch_k_continues_bit_for_bit(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    straight_model, straight = _run(None)
    ckpt = tmp_path / "run.resume.pt"
    _, cut = _run(ckpt, stop_at=(3, 2))  # stopped inside epoch 3: epochs 1-2 are on disk
    assert cut.stopped == "interrupted" and ckpt.exists()
    # a fresh process: other initial weights and another torch stream, all to be replaced
    model, resumed = _run(ckpt, init_seed=99)
    err = capsys.readouterr().err
    assert f"resuming after epoch 2/{EPOCHS} from {ckpt}" in err
    assert resumed.stopped == "completed" and resumed.resumed_epochs == 2
    assert _same(resumed.state, straight.state)  # the kept (best) epoch
    assert _same(model.state_dict(), straight_model.state_dict())  # the last epoch
    assert resumed.best_epoch == straight.best_epoch
    assert _without_seconds(resumed.history) == _without_seconds(straight.history)
    # the cost is the sum of both processes: one segment each, epochs 1-2 then 3-5
    assert [s["epochs"] for s in resumed.segments] == [[1, 2], [3, EPOCHS]]
    assert resumed.prior_seconds == pytest.approx(resumed.segments[0]["seconds"])
    assert resumed.prior_seconds > 0 and straight.resumed_epochs == 0


def test_without_a_checkpoint_the_restart_would_differ(tmp_path: Path) -> None:
    """The control for the test above: the restored state is what makes the runs equal."""
    _, straight = _run(None)
    _, other = _run(None, init_seed=99)
    assert not _same(other.state, straight.state)


def test_an_early_stop_is_remembered(tmp_path: Path) -> None:
    ckpt = tmp_path / "p.resume.pt"
    _, first = _run(ckpt, patience=2)
    assert first.stopped == "early" and len(first.history) == 4  # best at 2, two worse
    model, again = _run(ckpt, patience=2, init_seed=5)
    assert again.stopped == "early" and again.history == first.history
    assert _same(again.state, first.state) and again.resumed_epochs == 4
    assert [s["epochs"] for s in again.segments] == [[1, 4]]  # nothing more was trained


def test_a_checkpoint_of_another_run_is_set_aside(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = tmp_path / "x.resume.pt"
    _run(ckpt, stop_at=(2, 1), identity={"run": "toy", "precision": "bf16"})
    _, straight = _run(None)
    _, fresh = _run(ckpt, identity={"run": "toy", "precision": "fp32"})
    err = capsys.readouterr().err
    assert "it belongs to another run (precision: 'bf16' there, 'fp32' here)" in err
    assert (tmp_path / "x.resume.pt.refused").exists()
    assert fresh.resumed_epochs == 0 and _same(fresh.state, straight.state)
    # the loop's own terms count too: another seed is another run
    _, other_seed = _run(ckpt, seed=1)
    assert other_seed.resumed_epochs == 0
    assert "loop:" in capsys.readouterr().err


@pytest.mark.parametrize("damage", ["truncate", "garbage", "json"])
def test_an_unreadable_checkpoint_is_set_aside_not_fatal(tmp_path: Path, damage: str,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    ckpt = tmp_path / "d.resume.pt"
    _run(ckpt, stop_at=(3, 1))
    data = ckpt.read_bytes()
    damaged = {"truncate": data[: len(data) // 2], "garbage": b"\0" * 100,
               "json": json.dumps({"format": "x"}).encode()}[damage]
    ckpt.write_bytes(damaged)
    _, straight = _run(None)
    _, fresh = _run(ckpt)
    assert "cannot be read" in capsys.readouterr().err
    assert fresh.resumed_epochs == 0 and _same(fresh.state, straight.state)
    assert (tmp_path / "d.resume.pt.refused").read_bytes() == damaged  # kept for a look


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGKILL", "SIGINT", "SIGTERM"])
def test_train_resume_after_a_kill_ends_where_an_unbroken_run_ends(tmp_path: Path,
                                                                   how: str) -> None:
    """The command a user runs: ``tactedge train --resume``, killed once its first epoch
    checkpoint is on disk (SIGKILL: nothing written; SIGINT: Ctrl-C writes the run cut
    short, which the rerun may replace without --force), then the same command again."""
    import os
    import shutil
    import signal
    import subprocess
    import sys
    import time

    from tactedge.data import save_dataset
    from tactedge.data.synth import synthesize

    data = tmp_path / "d.tds"
    save_dataset(synthesize(materials=3, per_class=16, seed=0, length=150), data)

    def cmd(out: Path, *extra: str) -> list[str]:
        return [sys.executable, "-m", "tactedge", "train", "--data", str(data), "--out",
                str(out), "--profile", "smoke", "--epochs", "40", "--split", "50/50",
                "--threads", "1", "--device", "cpu", *extra]

    subprocess.run(cmd(tmp_path / "straight", "--quiet"), check=True, capture_output=True)
    out = tmp_path / "killed"
    proc = subprocess.Popen(cmd(out, "--resume"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / "resume.pt").exists() and proc.poll() is None:
            assert time.monotonic() < deadline, "no epoch checkpoint appeared"
            time.sleep(0.01)
        os.kill(proc.pid, getattr(signal, how))
    finally:
        _, err = proc.communicate()
    if how == "SIGKILL":
        assert not (out / "config.json").exists(), "the kill must land mid-run"
    else:
        cut = json.loads((out / "config.json").read_text())
        assert cut["metrics"]["stopped"] == "interrupted", "the kill must land mid-run"
        assert f"the same command with --resume goes on from {out / 'resume.pt'}" in err
        assert proc.returncode == 128 + getattr(signal, how), (proc.returncode, err)
    # without --resume the command says what it leaves unused (here on a copy)
    forgot = tmp_path / "forgot"
    shutil.copytree(out, forgot)
    note = subprocess.run(cmd(forgot, "--epochs", "1"), capture_output=True, text=True)
    assert f"{forgot / 'resume.pt'} is the epoch checkpoint of an unfinished run" in note.stderr
    if how != "SIGKILL":  # the cut-short run is not overwritten without --force
        assert note.returncode == 1
        assert (f"{forgot} holds a run cut short, with its epoch checkpoint resume.pt: add "
                "--resume to go on from it, or --force to start over") in note.stderr
    else:
        assert note.returncode == 0 and "add --resume" in note.stderr
    again = subprocess.run(cmd(out, "--resume"), capture_output=True, text=True, check=True)
    assert "resuming after epoch" in again.stderr
    assert not (out / "resume.pt").exists()  # done: the checkpoint is gone
    a, b = (torch.load(d / "model.pt", weights_only=True) for d in (tmp_path / "straight", out))
    assert _same(a, b)
    config = json.loads((out / "config.json").read_text())
    resumed = config["timing"]["resumed"]
    assert resumed["epochs"] >= 1 and len(resumed["segments"]) == 2
