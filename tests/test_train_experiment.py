"""``tactedge experiment table2``: the grid's shape, its resume, a kill mid-grid, bad input."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("torch")

from tactedge.cli import main  # noqa: E402
from tactedge.data import Dataset, save_dataset  # noqa: E402
from tactedge.data.synth import synthesize  # noqa: E402
from tactedge.errors import ConfigError, GeometryMismatchError  # noqa: E402
from tactedge.experiment.grid import run_grid  # noqa: E402
from tactedge.experiment.plan import GridRequest, plan_cells  # noqa: E402

EASY = [0, 8, 16, 24]  # one material of each of four families: an easy 4-class set


def _easy(path: Path, per_class: int = 40, length: int = 200) -> Path:
    ds = synthesize(materials=36, per_class=per_class, seed=0, length=length)
    sel = np.flatnonzero(np.isin(ds.labels, EASY))
    labels = np.searchsorted(EASY, ds.labels[sel]).astype(np.int64)
    save_dataset(Dataset(samples=np.ascontiguousarray(ds.samples[sel]), labels=labels,
                         class_names=tuple(ds.class_names[k] for k in EASY),
                         geometry=ds.geometry), path)
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("grid-data")
    un = d / "unlabelled.tds"
    save_dataset(synthesize(per_class=1, length=200, corpus="unlabelled"), un)
    return _easy(d / "easy.tds"), un


def _accuracies(out: Path) -> dict[str, object]:
    doc = json.loads((out / "table2.json").read_text())
    return {m: {s: e["accuracies"] for s, e in row.items()} for m, row in doc["table"].items()}


def _grid(data: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "tactedge", "experiment", "table2", "--data", str(data),
            "--profile", "smoke", "--out", str(out), "--threads", "1", "--quiet", *extra]


@pytest.mark.slow
def test_smoke_grid_shape_resume_and_baseline_beats_chance(
    data: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    labelled, unlabelled = data
    out = tmp_path / "grid"
    args = ["experiment", "table2", "--data", str(labelled), "--unlabelled", str(unlabelled),
            "--profile", "smoke", "--seeds", "1", "--out", str(out), "--threads", "1",
            "--quiet", "--json"]
    assert main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    assert list(doc["table"]) == ["none", "jepa", "mae", "ae"]
    for row in doc["table"].values():
        assert list(row) == ["unlabelled/100", "50/50", "80/20", "95/5"]
    none = doc["table"]["none"]
    assert all(e["n"] == 1 and e["std"] is None for e in none.values())
    assert none["95/5"]["study"] == 22.2
    # chance is 25 % on four classes; the full labelled set learns far more in 2 epochs
    assert none["unlabelled/100"]["mean"] > 50.0
    assert doc["complete"] and doc["cells_finished"] == 16  # every method in every column
    for c in doc["cost"]:
        assert c["finetune_epochs"] == 2 and c["finetune_seconds"] > 0
        pretrained = c["method"] != "none"
        assert c["pretrain_epochs"] == (2 if pretrained else 0)
        assert (c["pretrain_seconds"] > 0) == pretrained
        assert c["total_seconds"] >= c["finetune_seconds"] + c["pretrain_seconds"] - 1e-9
    for name in ("table2.md", "table2.json", "table2.png", "time.png", "grid.json"):
        assert (out / name).is_file()
    cells = sorted((out / "cells").glob("*.json"))
    assert len(cells) == doc["cells_finished"] >= 4
    # resume: nothing left to run, the finished cells are not touched
    stamps = {p: p.stat().st_mtime_ns for p in cells}
    assert main(args) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["table"] == doc["table"]
    assert {p: p.stat().st_mtime_ns for p in cells} == stamps


@pytest.mark.slow
def test_sigkill_mid_grid_then_rerun_gives_the_same_table(
    data: tuple[Path, Path], tmp_path: Path
) -> None:
    labelled, _ = data
    grid = ("--methods", "none", "--seeds", "2")
    clean = tmp_path / "clean"
    subprocess.run(_grid(labelled, clean, *grid), check=True, capture_output=True)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_grid(labelled, killed, *grid), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while not list((killed / "cells").glob("*.json")) and time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    n_before = len(list((killed / "cells").glob("*.json")))
    assert 1 <= n_before < 8, "the kill must land mid-grid"
    assert not (killed / "table2.png").exists()  # the first run never finished
    subprocess.run(_grid(labelled, killed, *grid), check=True, capture_output=True)
    assert len(list((killed / "cells").glob("*.json"))) == 8
    assert _accuracies(killed) == _accuracies(clean)


def test_plan_order_and_refusals(data: tuple[Path, Path], tmp_path: Path) -> None:
    labelled, unlabelled = data
    req = GridRequest(data=labelled, out=tmp_path / "g", profile="smoke", seeds=2)
    cells = plan_cells(req)
    # without a corpus only the baseline runs in the unlabelled column
    assert [(c.method, c.seed) for c in cells if c.setting == "unlabelled/100"] == [
        ("none", 0), ("none", 1)]
    order = ["95/5", "80/20", "50/50", "unlabelled/100"]
    assert [(order.index(c.setting), c.seed) for c in cells] == sorted(
        (order.index(c.setting), c.seed) for c in cells)
    assert [c.method for c in cells[:4]] == ["none", "jepa", "mae", "ae"]
    assert len(cells) == 2 * (3 * 4 + 1)
    assert len(plan_cells(GridRequest(data=labelled, out=tmp_path, unlabelled=unlabelled,
                                      seeds=1))) == 16
    with pytest.raises(ConfigError, match="profile"):
        plan_cells(GridRequest(data=labelled, out=tmp_path, profile="fast"))
    with pytest.raises(ConfigError, match="unknown methods"):
        plan_cells(GridRequest(data=labelled, out=tmp_path, methods=("byol",)))
    short = tmp_path / "short.tds"
    save_dataset(synthesize(per_class=1, length=64, corpus="unlabelled"), short)
    with pytest.raises(GeometryMismatchError, match="unlabelled corpus"):
        run_grid(GridRequest(data=labelled, out=tmp_path / "x", unlabelled=short,
                             profile="smoke", seeds=1))
    assert not (tmp_path / "x").exists()  # refused before anything was written


def test_an_out_dir_keeps_one_profile(data: tuple[Path, Path], tmp_path: Path) -> None:
    labelled, _ = data
    out = tmp_path / "g"
    out.mkdir()
    (out / "grid.json").write_text(json.dumps({"format": "tactedge-table2-grid/1",
                                               "profile": "paper", "data_sha256": "x"}))
    with pytest.raises(ConfigError, match="holds a grid with profile"):
        run_grid(GridRequest(data=labelled, out=out, profile="smoke", seeds=1,
                             methods=("none",), settings=("95/5",)))


@pytest.mark.slow
def test_a_cut_short_fine_tuning_is_not_a_finished_cell(
    data: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C / SIGTERM make the loop keep its best epoch so far; the grid must not record
    that as the cell's result (a rerun trains it fully)."""
    import tactedge.train.supervised as sup
    from tactedge.experiment.cells import _read_cell, run_cell
    from tactedge.experiment.plan import Cell

    real = sup.train_supervised

    def interrupted(req: sup.TrainRequest) -> dict[str, object]:
        config = real(req)
        config["metrics"]["stopped"] = "interrupted"
        return config

    monkeypatch.setattr(sup, "train_supervised", interrupted)
    cell = Cell("none", "95/5", 0, data=data[0], profile="smoke", device="cpu", threads=1,
                out=tmp_path)
    with pytest.raises(KeyboardInterrupt):
        run_cell(cell)
    assert not (tmp_path / "cells").exists()
    old = tmp_path / "old.json"  # such a cell written by an older version is ignored
    old.write_text(json.dumps({"format": "tactedge-table2-cell/1",
                               "finetune": {"stopped": "interrupted"}}))
    assert _read_cell(old) is None


@pytest.mark.slow
def test_a_cell_of_an_older_fine_tuning_protocol_is_rerun_and_left_out(
    data: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Changing a profile's fine-tuning (the `cpu` grid went from 25 epochs with patience
    to 50 without) must not mix the two protocols in one table: the old cell is not
    finished, the report leaves it out and says so, and a rerun fine-tunes it again."""
    from tactedge.experiment.cells import cell_log, finished_cells, last_line
    from tactedge.experiment.plan import GRID_PROFILES, Cell
    from tactedge.experiment.report import report

    labelled, _ = data
    out = tmp_path / "g"
    req = GridRequest(data=labelled, out=out, profile="smoke", seeds=1, methods=("none",),
                      settings=("95/5",), threads=1)
    run_grid(req)
    path = out / "cells" / "none__95-5__s0.json"
    rec = json.loads(path.read_text())
    assert rec["finetune"]["profile"] == GRID_PROFILES["smoke"].finetune.to_dict()
    assert len(finished_cells(out)) == 1
    older = {**rec, "test_accuracy": 0.987654,
             "finetune": {**rec["finetune"], "profile": {**rec["finetune"]["profile"],
                                                         "epochs": 25, "patience": 8}}}
    path.write_text(json.dumps(older))
    stale: list[dict[str, object]] = []
    assert finished_cells(out, stale) == [] and len(stale) == 1
    doc = report(out, req, plan_cells(req), plots=False)
    assert doc["cells_finished"] == 0
    assert "older fine-tuning protocol" in doc["markdown"]
    msgs: list[str] = []
    run_grid(dataclasses.replace(req, progress=msgs.append))
    assert "1 of an older fine-tuning protocol, rerun" in msgs[0]
    # Progress: the cell's epochs went to its log, one line each (a log is not a
    # terminal), each attempt appended; the grid said where and which cell ran.
    log = cell_log(out, Cell("none", "95/5", 0))
    text = log.read_text()
    assert text.count("cell none 95/5 seed 0 (smoke profile)") == 2
    assert text.count("epoch 1/2") == 2 and text.count("epoch 2/2") == 2
    assert last_line(log).split(" ", 2)[2].startswith("done: test accuracy")
    assert "epoch" not in capsys.readouterr().err  # the terminal gets the grid's lines only
    assert any(str(out / "logs") in m for m in msgs)
    assert "running none 95/5 seed 0" in msgs
    assert last_line(tmp_path / "absent.log") == ""
    again = json.loads(path.read_text())
    assert again["finetune"]["profile"] == GRID_PROFILES["smoke"].finetune.to_dict()
    assert again["test_accuracy"] == rec["test_accuracy"]  # the same cell, trained again


def test_the_report_says_which_rows_mix_machines_or_precisions() -> None:
    from tactedge.experiment.report import _hardware_notes

    xeon: dict[str, Any] = {"cpu_model": "Intel(R) Xeon(R) Processor", "device": "cpu",
                            "precision": "bf16"}
    zen3: dict[str, Any] = {"cpu_model": "AMD EPYC", "device": "cpu", "precision": "fp32",
            "cpu": {"model_name": "AMD EPYC", "family": "25", "model": "1", "isa": ["AVX2"]}}
    cells: list[dict[str, Any]] = [{**xeon, "method": "none", "setting": "95/5"},
             {**xeon, "method": "none", "setting": "50/50"},
             {**zen3, "method": "none", "setting": "50/50"},
             {**zen3, "method": "jepa", "setting": "50/50"}]
    hw, mixed = _hardware_notes(cells)
    assert "AMD EPYC (family 25 model 1; AVX2), cpu, fp32: 2 cells" in hw
    assert "Intel(R) Xeon(R) Processor, cpu, bf16: 2 cells" in hw
    assert mixed.endswith(": none 50/50.")  # jepa 50/50 and none 95/5 ran on one each
    assert _hardware_notes(cells[:2]) == [
        "Hardware (CPU, device, training precision): Intel(R) Xeon(R) Processor, cpu, bf16: "
        "2 cells."]
    assert _hardware_notes(cells[:1])[0].endswith("bf16: 1 cell.")
    # a cell that kept freed memory (tactedge._heap) spends less CPU: its row is named too
    kept = [*cells[:1], {**cells[0], "setting": "80/20"}, {**cells[0], "freed_memory": "kept"}]
    hw, mixed = _hardware_notes(kept)
    assert "Xeon(R) Processor, cpu, bf16: 2 cells; Intel(R) Xeon(R) Processor, cpu, bf16, " \
        "freed memory kept: 1 cell." in hw
    assert mixed.endswith(": none 95/5.")


def test_freed_memory_is_summed_over_a_cells_processes() -> None:
    from tactedge.experiment.cells import freed_memory_of

    assert freed_memory_of({"freed_memory": "kept"}) == "kept"
    assert freed_memory_of({"threads": 1}) == "returned"  # a record from before the field
    across = {"freed_memory": "kept", "resumed": {"segments": [
        {"epochs": [1, 2]}, {"epochs": [3, 5], "freed_memory": "kept"}]}}
    assert freed_memory_of(across) == "kept and returned"
    assert freed_memory_of({"freed_memory": "kept"}, None) == "kept and returned"


@pytest.mark.slow
def test_a_parallel_grid_reports_its_running_cells(
    data: tuple[Path, Path], tmp_path: Path
) -> None:
    labelled, _ = data
    msgs: list[str] = []
    run_grid(GridRequest(data=labelled, out=tmp_path / "g", profile="smoke", seeds=1,
                         methods=("none",), settings=("95/5", "80/20"), threads=1, jobs=2,
                         progress=msgs.append, status_seconds=0.2))
    running = [m for m in msgs if "running none" in m]
    assert running, msgs  # spawning two workers alone takes longer than 0.2 s
    assert all(m.lstrip().startswith("[") for m in running)
    # both cells finished and were said ("[k/2] none ...: test x %"; a status line may quote
    # a log's last line, "done: test accuracy ...", so it is not counted)
    assert sum(bool(re.match(r"\[\d/2\] none .*: test ", m)) for m in msgs) == 2, msgs


def _stop_once_in(monkeypatch: pytest.MonkeyPatch, module: Any, at: tuple[int, int]) -> None:
    """The next training run through ``module.train_loop`` is stopped (as by SIGINT or
    SIGTERM) at ``at = (epoch, step)``; later runs are not."""
    real = module.train_loop
    fired: list[Any] = []

    def train_loop(*a: Any, **k: Any) -> Any:
        step = a[3]

        def stopping(idx: Any, ctx: Any) -> Any:
            if not fired and (ctx.epoch, ctx.step) == at:
                fired.append(ctx)
                raise KeyboardInterrupt
            return step(idx, ctx)

        return real(*a[:3], stopping, *a[4:], **k)

    monkeypatch.setattr(module, "train_loop", train_loop)


@pytest.mark.slow
def test_a_cell_stopped_mid_pretraining_and_mid_fine_tuning_goes_on_from_its_epochs(
    data: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A cell killed after epoch k loses only the epoch in progress: the rerun goes on from
    the epoch checkpoints and ends bit for bit where an uninterrupted cell ends, and its
    cost counts every attempt."""
    import torch

    import tactedge.train.pretrain as pt
    import tactedge.train.supervised as sup
    from tactedge.experiment.cells import finetune_checkpoint, run_cell
    from tactedge.experiment.plan import Cell

    def cell(out: Path) -> Cell:
        return Cell("jepa", "80/20", 0, data=data[0], data_sha256="d", profile="smoke",
                    device="cpu", threads=1, out=out)

    straight = run_cell(cell(tmp_path / "straight"))
    assert straight["pretrain"]["resumed"] is None and straight["finetune"]["resumed"] is None
    if os.environ.get("TACTEDGE_KEEP_FREED_MEMORY") != "0":  # tactedge._heap, on glibc
        assert straight["pretrain"]["freed_memory"] == straight["freed_memory"] == (
            "kept" if platform.libc_ver()[0] == "glibc" else "returned")

    c = cell(tmp_path / "stopped")
    _stop_once_in(monkeypatch, pt, (2, 1))  # the smoke profile pretrains for 2 epochs
    with pytest.raises(KeyboardInterrupt):
        run_cell(c)
    (pre_ckpt,) = (c.out / "encoders").glob("*.resume.pt")
    _stop_once_in(monkeypatch, sup, (2, 1))  # this attempt finishes pretraining, stops here
    with pytest.raises(KeyboardInterrupt):
        run_cell(c)
    assert not pre_ckpt.exists() and finetune_checkpoint(c).exists()
    assert not (c.out / "cells").exists()
    resumed = run_cell(c)
    assert not finetune_checkpoint(c).exists()

    enc = [torch.load(next((o / "encoders").glob("*/encoder.pt")), weights_only=True)
           for o in (tmp_path / "straight", c.out)]
    assert enc[0].keys() == enc[1].keys() and all(torch.equal(enc[0][k], enc[1][k])
                                                  for k in enc[0])
    runs = [torch.load(o / "runs" / c.id / "model.pt", weights_only=True)
            for o in (tmp_path / "straight", c.out)]
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
    assert resumed["test_accuracy"] == straight["test_accuracy"]
    assert resumed["val_accuracy"] == straight["val_accuracy"]
    pre, ft = resumed["pretrain"]["resumed"], resumed["finetune"]["resumed"]
    assert pre["epochs"] == 1 and [s["epochs"] for s in pre["segments"]] == [[1, 1], [2, 2]]
    assert ft["epochs"] == 1 and [s["epochs"] for s in ft["segments"]] == [[1, 1], [2, 2]]
    # the earlier attempts' time is in the cell's cost
    assert resumed["pretrain"]["seconds"] >= pre["seconds"] > 0
    assert resumed["finetune"]["seconds"] >= ft["seconds"] > 0


@pytest.mark.slow
def test_cells_left_half_done_run_first_and_the_grid_says_so(
    data: tuple[Path, Path], tmp_path: Path
) -> None:
    from tactedge.experiment.cells import finetune_checkpoint
    from tactedge.experiment.plan import Cell

    out = tmp_path / "g"
    # what a killed run leaves of seed 1's fine-tuning: its epoch checkpoint (here an
    # unreadable one, which the cell sets aside before training from epoch 1)
    half = Cell("none", "95/5", 1, out=out)
    finetune_checkpoint(half).parent.mkdir(parents=True)
    finetune_checkpoint(half).write_bytes(b"cut off")
    said: list[str] = []
    run_grid(GridRequest(data=data[0], out=out, profile="smoke", seeds=2, methods=("none",),
                         settings=("95/5",), threads=1, device="cpu", progress=said.append))
    assert "; 1 goes on from epoch checkpoints" in said[0]
    runs = [m for m in said if m.startswith("running ")]
    assert runs == ["running none 95/5 seed 1", "running none 95/5 seed 0"]
    assert (out / "runs" / "none__95-5__s1.resume.pt.refused").read_bytes() == b"cut off"
    assert not finetune_checkpoint(half).exists()
    log = (out / "logs" / "none__95-5__s1.log").read_text()
    assert "not resuming from" in log and "cannot be read" in log
