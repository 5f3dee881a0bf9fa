"""``tactedge data``: synth, info, convert, split through the CLI entry point."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tactedge.cli import main
from tactedge.data import load_dataset


def test_synth_info_split(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s.tds"
    rc = main(["data", "synth", "--out", str(out), "--materials", "3", "--per-class", "12",
               "--length", "40", "--rows", "2", "--cols", "3", "--rate", "500", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n"] == 36 and summary["geometry"]["rows"] == 2
    ds = load_dataset(out)
    assert ds.samples.shape == (36, 40, 2, 3) and ds.geometry.rate_hz == 500.0

    assert main(["data", "info", str(out), "--json", "--verify"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["classes"] == 3 and info["per_class"] == {"min": 12, "max": 12, "empty": []}
    assert info["verified"] is True and info["nonfinite_samples"] == 0
    assert main(["data", "info", str(out)]) == 0
    assert "36 samples × 40 steps, 2×3 taxels @ 500 Hz" in capsys.readouterr().out

    split = tmp_path / "split.json"
    assert main(["data", "split", str(out), "--split", "95/5", "--out", str(split)]) == 0
    doc = json.loads(split.read_text())
    assert doc["name"] == "95/5" and len(doc["test"]) == 30


def test_convert_drops_and_counts_nonfinite_samples(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    h5py = pytest.importorskip("h5py")
    raw = np.full((2, 11, 20, 4, 4), 20.5)
    raw[1, 4, 0, 0, 0] = np.nan
    src = tmp_path / "tactmat.h5"
    with h5py.File(src, "w") as f:
        f.create_dataset("samples", data=raw)
        f.create_dataset("materials", data=[b"a", b"b"])
    dst = tmp_path / "t.tds"
    assert main(["data", "convert", str(src), "--out", str(dst)]) == 0
    assert "dropped 1 of 22 samples holding NaN/Inf" in capsys.readouterr().err
    back = load_dataset(dst)
    assert len(back) == 21 and back.meta["dropped_nonfinite"] == 1
    raw[0, :2, 0, 0, 0] = np.inf  # 3 of 22 samples: a broken recording, nothing written
    with h5py.File(src, "w") as f:
        f.create_dataset("samples", data=raw)
        f.create_dataset("materials", data=[b"a", b"b"])
    dst.unlink()
    assert main(["data", "convert", str(src), "--out", str(dst)]) == 1
    assert "3 of 22 samples hold NaN/Inf" in capsys.readouterr().err
    assert not dst.exists()


def test_bad_file_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.tds"
    bad.write_bytes(b"\x00" * 100)
    assert main(["data", "info", str(bad)]) == 1
    assert "not a tactedge dataset" in capsys.readouterr().err


@pytest.mark.slow
def test_plot(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    data = tmp_path / "s.tds"
    assert main(["data", "synth", "--out", str(data), "--materials", "2", "--per-class", "11",
                 "--length", "30"]) == 0
    png = tmp_path / "p.png"
    assert main(["data", "plot", str(data), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["data", "plot", str(data), "--out", str(png), "--index", "99"]) == 1
