"""``tactedge data import``: numpy arrays in any axis order become a checked dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tactedge.cli import main
from tactedge.data import load_dataset
from tactedge.data.arrays import dataset_from_arrays, parse_layout
from tactedge.errors import DatasetError

RNG = np.random.default_rng(7)


def _imp(*args: str) -> int:
    return main(["data", "import", *args])


def test_grid_last_layout_with_a_labels_file(tmp_path: Path, capsys) -> None:
    x = RNG.integers(0, 256, (6, 4, 4, 50), dtype=np.uint8)  # [N, rows, cols, L]
    np.save(tmp_path / "s.npy", x)
    np.save(tmp_path / "y.npy", np.array([0, 1, 2, 2, 1, 0]))
    out = tmp_path / "a.tds"
    assert _imp(str(tmp_path / "s.npy"), "--out", str(out), "--layout", "N,R,C,L",
                "--rate", "750", "--labels", str(tmp_path / "y.npy"),
                "--classes", "cork, felt,steel", "--json") == 0
    assert json.loads(capsys.readouterr().out)["n"] == 6
    ds = load_dataset(out, verify=True)
    assert ds.samples.dtype == np.uint8 and ds.samples.shape == (6, 50, 4, 4)
    assert np.array_equal(ds.samples, x.transpose(0, 3, 1, 2))
    assert ds.class_names == ("cork", "felt", "steel") and ds.labels.tolist() == [0, 1, 2, 2, 1, 0]
    assert (ds.geometry.rate_hz, ds.geometry.adc_bits) == (750.0, 8)
    assert ds.meta["source"] == "s.npy" and ds.meta["layout"] == "N,R,C,L"
    # An existing output is kept unless --force.
    before = out.read_bytes()
    assert _imp(str(tmp_path / "s.npy"), "--out", str(out), "--layout", "N,R,C,L",
                "--rate", "750", "--labels", str(tmp_path / "y.npy"), "--classes", "a,b,c") == 1
    assert "exists" in capsys.readouterr().err and out.read_bytes() == before


def test_flat_taxels_of_a_non_square_grid_are_row_major(tmp_path: Path) -> None:
    n, length, rows, cols = 5, 30, 2, 3
    x = RNG.normal(100.0, 5.0, (n, length, rows * cols))  # float64 [N, L, T]
    np.savez(tmp_path / "d.npz", samples=x, labels=np.array([0, 1, 0, 1, 1]))
    (tmp_path / "names.txt").write_text("soft\n\nhard\n")
    out = tmp_path / "b.tds"
    assert _imp(str(tmp_path / "d.npz"), "--out", str(out), "--layout", "N,L,T", "--rate", "500",
                "--rows", str(rows), "--cols", str(cols), "--adc-bits", "12",
                "--classes-file", str(tmp_path / "names.txt")) == 0
    ds = load_dataset(out)
    assert ds.samples.dtype == np.float32 and ds.samples.shape == (n, length, rows, cols)
    # taxel t of the flattened axis is row t // cols, column t % cols
    for t in range(rows * cols):
        assert np.allclose(ds.samples[:, :, t // cols, t % cols], x[:, :, t].astype(np.float32))
    assert np.allclose(ds.windows(), x.astype(np.float32))
    assert ds.class_names == ("soft", "hard") and ds.geometry.adc_bits == 12


def test_taxel_major_layout_and_string_labels() -> None:
    x = RNG.integers(0, 4096, (4, 9, 20), dtype=np.int32)  # [N, T, L], 12-bit values
    ds = dataset_from_arrays(x, np.array(["b", "a", "b", "c"]), layout="n,t,l", rate_hz=100.0,
                             adc_bits=12, rows=3)
    assert ds.samples.dtype == np.uint16 and ds.samples.shape == (4, 20, 3, 3)
    assert np.array_equal(ds.windows(), x.transpose(0, 2, 1))
    assert ds.class_names == ("a", "b", "c") and ds.labels.tolist() == [1, 0, 1, 2]


@pytest.mark.parametrize(
    ("shape", "layout", "kw", "reason"),
    [
        ((2, 10, 16), "N,R,C,L", {}, "has 4 axes, the samples array has 3"),
        ((2, 10, 16), "N,L,X", {}, "unknown axis 'X'"),
        ((2, 10, 16), "N,L,L", {}, "names an axis twice"),
        ((2, 10, 4, 4), "N,L,R,T", {}, "either R and C"),
        ((2, 10, 16), "N,L,T", {}, "give the grid"),
        ((2, 10, 16), "N,L,T", {"rows": 3, "cols": 5}, "has 15 taxels"),
        ((2, 10, 4, 4), "N,L,R,C", {"rows": 2}, "disagrees"),
        ((2, 0, 16), "N,L,T", {"rows": 4, "cols": 4}, "holds no data"),
    ],
)
def test_shapes_that_do_not_fit_the_layout_are_refused(
    shape: tuple[int, ...], layout: str, kw: dict[str, int], reason: str
) -> None:
    with pytest.raises(DatasetError, match=reason):
        dataset_from_arrays(np.zeros(shape, np.uint8), np.zeros(shape[0], np.int64),
                            layout=layout, rate_hz=750.0, class_names=["a"], **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("samples", "labels", "kw", "reason"),
    [
        (np.full((2, 10, 4), 300, np.uint16), [0, 0], {}, "reach 300, above the 8-bit maximum"),
        (np.full((2, 10, 4), -1, np.int16), [0, 0], {}, "go down to -1"),
        (np.full((2, 10, 4), 1e6), [0, 0], {}, "above the 8-bit maximum 255"),
        (np.zeros((2, 10, 4), bool), [0, 0], {}, "not sensor readings"),
        (np.zeros((2, 10, 4), np.uint8), [0, 3], {}, "outside -1..1"),
        (np.zeros((2, 10, 4), np.uint8), [0], {}, "one label per sample"),
        (np.zeros((2, 10, 4), np.uint8), [0.5, 1], {}, "whole numbers"),
        (np.zeros((2, 10, 4), np.uint8), [0, 1], {"class_names": None}, "name the 2 classes"),
        (np.zeros((2, 10, 4), np.uint8), ["a", "z"], {}, r"\['z'\] are not among"),
    ],
)
def test_values_and_labels_are_checked_with_the_reason(
    samples: np.ndarray, labels: list[object], kw: dict[str, object], reason: str
) -> None:
    args: dict[str, object] = {"class_names": ["a", "b"], **kw}
    with pytest.raises(DatasetError, match=reason):
        dataset_from_arrays(samples, np.array(labels), layout="N,L,T", rate_hz=750.0,
                            rows=2, cols=2, **args)  # type: ignore[arg-type]


def test_nonfinite_samples_follow_the_dataset_rule(tmp_path: Path, capsys) -> None:
    x = RNG.normal(50.0, 3.0, (40, 20, 4))
    x[3, 5, 1] = np.nan  # 1 of 40: dropped and counted
    np.savez(tmp_path / "d.npz", samples=x, y=np.arange(40) % 2)
    args = [str(tmp_path / "d.npz"), "--layout", "N,L,T", "--rate", "750", "--rows", "2",
            "--cols", "2", "--labels", "y", "--classes", "a,b"]
    assert _imp(*args, "--out", str(tmp_path / "ok.tds")) == 0
    assert "dropped 1 of 40 samples holding NaN/Inf" in capsys.readouterr().err
    ds = load_dataset(tmp_path / "ok.tds")
    assert len(ds) == 39 and ds.meta["dropped_nonfinite"] == 1 and ds.nonfinite_count == 0
    x[:3, 0, 0] = np.inf  # 4 of 40 = 10 %: a broken recording
    np.savez(tmp_path / "d.npz", samples=x, y=np.arange(40) % 2)
    assert _imp(*args, "--out", str(tmp_path / "bad.tds")) == 1
    assert "4 of 40 samples hold NaN/Inf" in capsys.readouterr().err
    assert not (tmp_path / "bad.tds").exists()


def test_command_line_refusals_name_the_reason(tmp_path: Path, capsys) -> None:
    np.savez(tmp_path / "two.npz", a=np.zeros((2, 10, 4)), b=np.zeros((2, 10, 4)))
    np.save(tmp_path / "s.npy", np.zeros((2, 10, 4), np.uint8))
    (tmp_path / "pickled.npy").write_bytes(b"not numpy")
    base = ["--layout", "N,L,T", "--rate", "750", "--rows", "2", "--cols", "2"]
    out = ["--out", str(tmp_path / "o.tds")]
    cases = [
        ([str(tmp_path / "two.npz"), *base, *out, "--unlabelled"], "--samples-key"),
        ([str(tmp_path / "s.npy"), *base, *out], "no labels"),
        ([str(tmp_path / "s.npy"), *base, *out, "--labels", "missing.npy"], "no such file"),
        ([str(tmp_path / "pickled.npy"), *base, *out, "--unlabelled"], "not a numpy"),
        ([str(tmp_path / "gone.npy"), *base, *out, "--unlabelled"], "no such samples file"),
        ([str(tmp_path / "s.npy"), *base, "--out", str(tmp_path), "--unlabelled"], "directory"),
    ]
    for argv, reason in cases:
        assert _imp(*argv) == 1, argv
        err = capsys.readouterr().err
        assert reason in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    # a number out of range is bad usage (status 2): the usage, then the reason
    assert _imp(str(tmp_path / "s.npy"), *base[:2], "--rate", "0", *base[4:], *out,
                "--unlabelled") == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1].endswith("argument --rate: must be > 0 Hz, got 0")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pickled.npy", "s.npy", "two.npz"]
    # An unlabelled corpus needs no class names.
    assert _imp(str(tmp_path / "s.npy"), *base, *out, "--unlabelled") == 0
    ds = load_dataset(tmp_path / "o.tds")
    assert ds.class_names == () and (ds.labels == -1).all()


def test_parse_layout_normalizes() -> None:
    assert parse_layout(" n, l ,t", 3) == ("N", "L", "T")
