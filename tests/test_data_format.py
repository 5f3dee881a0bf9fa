"""The tactedge dataset file: round trip, memmap, atomic writes, clear errors on bad files."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from tactedge.data import Dataset, load_dataset, save_dataset
from tactedge.data.format import MAGIC, read_header
from tactedge.errors import DatasetError, GeometryMismatchError
from tactedge.geometry import SensorGeometry


def _ds(n: int = 12, length: int = 20, dtype: str = "uint8", k: int = 3) -> Dataset:
    rng = np.random.default_rng(0)
    samples = rng.integers(0, 256, (n, length, 4, 4)).astype(dtype)
    return Dataset(
        samples=samples,
        labels=np.arange(n, dtype=np.int64) % k,
        class_names=tuple(f"m{i}" for i in range(k)),
        geometry=SensorGeometry(),
        provenance={"day": np.arange(n) % 4, "source": np.array(["rec"] * n),
                    "gain": np.linspace(0, 1, n)},
        meta={"seed": 3, "note": "ü"},
    )


def test_round_trip_memmaps_samples(tmp_path: Path) -> None:
    ds = _ds()
    p = tmp_path / "a.tds"
    save_dataset(ds, p)
    back = load_dataset(p, verify=True)
    assert isinstance(back.samples, np.memmap)
    assert np.array_equal(back.samples, ds.samples)
    assert np.array_equal(back.labels, ds.labels) and back.labels.dtype == np.int64
    assert back.class_names == ds.class_names and back.geometry == ds.geometry
    assert set(back.provenance) == {"day", "source", "gain"}
    assert list(back.provenance["source"]) == ["rec"] * 12
    assert back.meta == ds.meta
    assert back.windows().shape == (12, 20, 16)
    # arrays start on 64-byte boundaries so a memmap is aligned for SIMD readers
    h = read_header(p)
    assert h["data_offset"] % 64 == 0
    assert all(spec["offset"] % 64 == 0 for spec in h["arrays"].values())


@pytest.mark.parametrize("dtype", ["uint16", "float32"])
def test_other_sample_dtypes(tmp_path: Path, dtype: str) -> None:
    ds = _ds(dtype=dtype)
    save_dataset(ds, tmp_path / "b.tds")
    back = load_dataset(tmp_path / "b.tds", mmap=False)
    assert back.samples.dtype == np.dtype(dtype) and not isinstance(back.samples, np.memmap)
    assert np.array_equal(back.samples, ds.samples)


def test_empty_dataset_round_trips(tmp_path: Path) -> None:
    ds = Dataset(samples=np.zeros((0, 5, 4, 4), np.uint8), labels=np.zeros(0, np.int64),
                 class_names=("a",))
    save_dataset(ds, tmp_path / "e.tds")
    assert len(load_dataset(tmp_path / "e.tds")) == 0


def test_truncated_file_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "t.tds"
    save_dataset(_ds(), p)
    data = p.read_bytes()
    for cut in (3, 30, len(data) - 1):
        p.write_bytes(data[:cut])
        with pytest.raises(DatasetError, match="truncated"):
            load_dataset(p)


def test_corrupt_files_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "c.tds"
    save_dataset(_ds(), p)
    good = bytearray(p.read_bytes())
    bad = bytearray(good)
    bad[40] ^= 0xFF  # inside the JSON header
    p.write_bytes(bad)
    with pytest.raises(DatasetError, match="checksum"):
        load_dataset(p)
    bad = bytearray(good)
    # a flipped bit inside the samples: only a verifying load reads them all
    p.write_bytes(good)
    offset = read_header(p)["data_offset"]
    bad[offset + 5] ^= 0xFF
    p.write_bytes(bad)
    load_dataset(p)
    with pytest.raises(DatasetError, match="checksum"):
        load_dataset(p, verify=True)
    p.write_bytes(b"hello world, not a dataset at all" * 3)
    with pytest.raises(DatasetError, match="not a tactedge dataset"):
        load_dataset(p)
    with pytest.raises(DatasetError, match="no such"):
        load_dataset(tmp_path / "missing.tds")


def test_os_errors_become_dataset_errors(tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    import tactedge.data as data

    p = tmp_path / "locked.tds"
    save_dataset(_ds(), p)

    def refuse(*args: object, **kwargs: object) -> None:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(data, "read_tactedge", refuse)
    with pytest.raises(DatasetError, match="cannot read the file .Permission denied") as info:
        load_dataset(p)
    assert isinstance(info.value.__cause__, PermissionError)


def test_newer_version_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "v.tds"
    save_dataset(_ds(), p)
    data = bytearray(p.read_bytes())
    data[8:12] = struct.pack("<I", 99)
    p.write_bytes(data)
    with pytest.raises(DatasetError, match="version 99"):
        load_dataset(p)


def test_object_dtype_in_header_is_refused(tmp_path: Path) -> None:
    """A crafted header cannot make the reader unpickle anything."""
    import zlib

    p = tmp_path / "o.tds"
    save_dataset(_ds(), p)
    raw = p.read_bytes()
    hlen = struct.unpack("<Q", raw[16:24])[0]
    h = json.loads(raw[24:24 + hlen])
    h["arrays"]["labels"]["dtype"] = "|O"
    blob = json.dumps(h, sort_keys=True).encode()
    blob = blob + b" " * (hlen - len(blob)) if len(blob) <= hlen else blob
    if len(blob) != hlen:
        pytest.skip("header grew")
    p.write_bytes(raw[:8] + struct.pack("<IIQ", 1, zlib.crc32(blob), hlen) + blob
                  + raw[24 + hlen:])
    with pytest.raises(DatasetError, match="not allowed"):
        load_dataset(p)


def test_failed_write_leaves_old_file_and_no_temp(tmp_path: Path) -> None:
    p = tmp_path / "keep.tds"
    save_dataset(_ds(), p)
    before = p.read_bytes()
    ds = _ds()
    ds.meta["bad"] = object()  # not JSON: the write must fail before touching the file
    with pytest.raises(DatasetError, match="JSON"):
        save_dataset(ds, p)
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["keep.tds"]
    assert p.read_bytes()[:8] == MAGIC


def test_validation_errors() -> None:
    s = np.zeros((4, 10, 4, 4), np.uint8)
    with pytest.raises(DatasetError, match="out of range"):
        Dataset(s, np.array([0, 1, 2, 3], np.int64), ("a", "b"))
    with pytest.raises(DatasetError, match="out of range"):
        Dataset(s, np.array([0, -2, 0, 0], np.int64), ("a",))
    with pytest.raises(GeometryMismatchError, match="4×4 taxels"):
        Dataset(s, np.zeros(4, np.int64), ("a",), geometry=SensorGeometry(rows=2, cols=8))
    with pytest.raises(DatasetError, match=r"\[N, L, rows, cols\]"):
        Dataset(np.zeros((4, 10, 16), np.uint8), np.zeros(4, np.int64), ("a",))
    with pytest.raises(DatasetError, match="labels must be int64"):
        Dataset(s, np.zeros(3, np.int64), ("a",))
    with pytest.raises(DatasetError, match="provenance"):
        Dataset(s, np.zeros(4, np.int64), ("a",), provenance={"day": np.zeros(5)})
    with pytest.raises(DatasetError, match="cannot hold"):
        Dataset(s, np.zeros(4, np.int64), ("a",), geometry=SensorGeometry(adc_bits=12))
    with pytest.raises(DatasetError, match="unique"):
        Dataset(s, np.zeros(4, np.int64), ("a", "a"))


def test_nonfinite_samples_are_counted_saved_and_dropped(tmp_path: Path) -> None:
    ds = _ds(n=40, dtype="float32")
    ds.samples[2, 3, 1, 1] = np.nan
    ds.samples[7, 0, 0, 0] = np.inf
    assert ds.nonfinite_count == 2
    save_dataset(ds, tmp_path / "n.tds")  # files keep what they are given, counted
    back = load_dataset(tmp_path / "n.tds")
    assert back.nonfinite_count == 2 and len(back) == 40
    clean = back.drop_nonfinite()
    assert len(clean) == 38 and clean.nonfinite_count == 0
    assert clean.meta["dropped_nonfinite"] == 2
    assert list(clean.provenance["day"]) == [i % 4 for i in range(40) if i not in (2, 7)]
    assert _ds().drop_nonfinite().nonfinite_count == 0


def test_nonfinite_rule_refuses_a_broken_recording() -> None:
    """More than MAX_NONFINITE_FRACTION (5 %) of the labelled samples non-finite: refused,
    by the same check that training applies (tactedge.train.prepare.supervised_labels)."""
    from tactedge.data.format import MAX_NONFINITE_FRACTION, check_nonfinite

    assert MAX_NONFINITE_FRACTION == 0.05
    ds = _ds(n=40, dtype="float32")
    ds.samples[:2, 0, 0, 0] = np.nan  # 2 of 40 = 5 %: still dropped
    assert len(ds.drop_nonfinite()) == 38
    ds.samples[2, 0, 0, 0] = np.inf  # 3 of 40 = 7.5 %
    with pytest.raises(DatasetError, match="3 of 40 samples hold NaN/Inf"):
        ds.drop_nonfinite()
    # Only labelled samples count when there are any; unlabelled ones are dropped too.
    bad, labelled = np.zeros(40, bool), np.ones(40, bool)
    bad[:3] = True
    labelled[:3] = False
    assert check_nonfinite(bad, labelled) == 0
    with pytest.raises(DatasetError):
        check_nonfinite(bad, np.ones(40, bool))


def test_class_counts_and_subset() -> None:
    ds = _ds(n=10, k=4)
    assert list(ds.class_counts()) == [3, 3, 2, 2]
    sub = ds.subset([9, 0])
    assert list(sub.labels) == [1, 0] and np.array_equal(sub.samples[0], ds.samples[9])
