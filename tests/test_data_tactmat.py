"""The TactMat reader on small files of the published layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tactedge.data import load_dataset
from tactedge.data.tactmat import TACTMAT_BLOB_SHA1, git_blob_sha1, read_tactmat
from tactedge.errors import DatasetError

h5py = pytest.importorskip("h5py")


def _write(path: Path, samples: np.ndarray, names: list[bytes], **extra: np.ndarray) -> Path:
    with h5py.File(path, "w") as f:
        f.create_dataset("samples", data=samples, compression="gzip")
        f.create_dataset("materials", data=names)
        for k, v in extra.items():
            f.create_dataset(k, data=v)
    return path


def _samples(k: int = 3, s: int = 12, length: int = 30, dtype: str = "float64") -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.integers(0, 256, (k, s, length, 4, 4)).astype(dtype)


def test_reads_published_layout(tmp_path: Path) -> None:
    raw = _samples()
    names = [b"alu", b"wood", "Bäumwolle".encode()]
    p = _write(tmp_path / "tactmat.h5", raw, names)
    ds = load_dataset(p)
    assert ds.samples.shape == (36, 30, 4, 4)
    assert ds.samples.dtype == np.uint8  # whole-number floats 0..255 are 8-bit digits
    assert ds.class_names == ("alu", "wood", "Bäumwolle")
    assert list(ds.labels[:13]) == [0] * 12 + [1]
    assert np.array_equal(ds.samples[12], raw[1, 0])
    assert ds.geometry.rate_hz == 750.0 and ds.geometry.adc_bits == 8
    assert list(ds.provenance["session"][:12]) == [0] * 10 + [1] * 2
    assert ds.provenance["source"][0] == "tactmat"


def test_float_samples_with_nan_are_kept_and_counted(tmp_path: Path) -> None:
    raw = _samples() + 0.5
    raw[0, 3, 5, 1, 2] = np.nan
    p = _write(tmp_path / "t.h5", raw, [b"a", b"b", b"c"])
    ds = load_dataset(p)
    assert ds.samples.dtype == np.float32
    assert ds.nonfinite_count == 1 and bool(ds.nonfinite_mask()[3])


def test_wrong_layouts_are_refused(tmp_path: Path) -> None:
    p = _write(tmp_path / "a.h5", _samples()[:, 0], [b"a", b"b", b"c"])
    with pytest.raises(DatasetError, match=r"\[materials\]\[sweeps\]\[steps\]"):
        read_tactmat(p)
    p = _write(tmp_path / "b.h5", _samples(), [b"a", b"b"])
    with pytest.raises(DatasetError, match="2 material names for 3"):
        read_tactmat(p)
    with h5py.File(tmp_path / "c.h5", "w") as f:
        f.create_dataset("data", data=np.zeros(3))
    with pytest.raises(DatasetError, match="no dataset 'samples'"):
        load_dataset(tmp_path / "c.h5")


def test_hash_check(tmp_path: Path) -> None:
    p = _write(tmp_path / "fake.h5", _samples(), [b"a", b"b", b"c"])
    with pytest.raises(DatasetError, match=TACTMAT_BLOB_SHA1):
        load_dataset(p, verify=True)
    # git's blob hash of a known content (`printf hello | git hash-object --stdin`)
    q = tmp_path / "hello"
    q.write_bytes(b"hello")
    assert git_blob_sha1(q) == "b6fc4c620b67d95f953a5c1c1230aaab5db5a1b0"
