"""The sharded corpus: reads equal the concatenated shards, maps stay bounded, the
per-shard normalizer is exact and independent of who summarises which shard."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tactedge.data import Dataset
from tactedge.data.prepare import fit_normalizer
from tactedge.data.shards import (
    MANIFEST,
    ShardedCorpus,
    is_corpus,
    normalizer_from_shard_blocks,
    shard_blocks,
    write_corpus,
)
from tactedge.errors import DatasetError, GeometryMismatchError
from tactedge.geometry import SensorGeometry

G = SensorGeometry(rows=2, cols=3)
SIZES = (5, 9, 3, 7)


def _parts(sizes: tuple[int, ...] = SIZES, length: int = 12) -> list[Dataset]:
    rng = np.random.default_rng(0)
    return [Dataset(samples=rng.integers(0, 256, (n, length, 2, 3), dtype=np.uint8),
                    labels=np.full(n, -1, np.int64), class_names=(), geometry=G)
            for n in sizes]


@pytest.fixture()
def corpus(tmp_path: Path) -> tuple[ShardedCorpus, np.ndarray]:
    parts = _parts()
    write_corpus(tmp_path / "c", parts)
    whole = np.concatenate([p.windows() for p in parts])
    return ShardedCorpus(tmp_path / "c"), whole


def test_reads_are_the_concatenated_shards_in_any_order(corpus) -> None:  # type: ignore[no-untyped-def]
    c, whole = corpus
    assert len(c) == sum(SIZES) == whole.shape[0] and c.shards == 4 and c.length == 12
    idx = np.random.default_rng(1).permutation(len(c))[:17]
    np.testing.assert_array_equal(c.read(idx), whole[idx])
    shard, local = c.locate([0, 4, 5, 13, 14, 16, 23])
    assert shard.tolist() == [0, 0, 1, 1, 2, 2, 3] and local.tolist() == [0, 4, 0, 8, 0, 2, 6]
    with pytest.raises(DatasetError, match="out of range"):
        c.read([len(c)])


def test_at_most_max_open_shards_are_mapped(corpus) -> None:  # type: ignore[no-untyped-def]
    c, whole = corpus
    np.testing.assert_array_equal(c.read(np.arange(len(c))), whole)
    assert c.opened == {0, 1, 2, 3} and len(c._maps) == c.max_open == 2
    assert list(c._maps) == [2, 3]  # the last used


def test_groups_split_the_shards_by_samples(corpus) -> None:  # type: ignore[no-untyped-def]
    c, _ = corpus
    assert [g.tolist() for g in c.groups(1)] == [[0, 1, 2, 3]]
    # starts 0, 5, 14, 17 of 24 samples: halves at 12 -> shards 0, 1 | 2, 3
    assert [g.tolist() for g in c.groups(2)] == [[0, 1], [2, 3]]
    assert [g.tolist() for g in c.groups(4)] == [[0], [1], [2], [3]]
    with pytest.raises(DatasetError, match="cannot make 5 groups"):
        c.groups(5)


def test_shard_blocks_give_the_one_pass_normalizer(corpus) -> None:  # type: ignore[no-untyped-def]
    c, whole = corpus
    idx = np.arange(len(c), dtype=np.int64)
    one = normalizer_from_shard_blocks(shard_blocks(c, idx, range(c.shards)), G.adc_max)
    # each "rank" summarises its own shards; summing the blocks gives the same, bit for bit
    halves = [shard_blocks(c, idx, g) for g in c.groups(2)]
    assert not halves[0][0][2:].any() and not halves[1][0][:2].any()
    summed = tuple(a + b for a, b in zip(*halves, strict=True))
    two = normalizer_from_shard_blocks(summed, G.adc_max)  # type: ignore[arg-type]
    assert one.to_dict() == two.to_dict()
    flat = Dataset(samples=whole.reshape(-1, 12, 2, 3), labels=np.full(len(c), -1, np.int64),
                   class_names=(), geometry=G)
    ref = fit_normalizer(flat, idx)
    np.testing.assert_allclose(one.offset, ref.offset, rtol=1e-12)
    np.testing.assert_allclose(one.scale, ref.scale, rtol=1e-12)
    some = idx[::3]  # only the samples asked for are summarised
    part = normalizer_from_shard_blocks(shard_blocks(c, some, range(c.shards)), G.adc_max)
    np.testing.assert_allclose(part.offset, fit_normalizer(flat, some).offset, rtol=1e-12)


def test_a_corpus_is_refused_when_it_does_not_add_up(tmp_path: Path) -> None:
    write_corpus(tmp_path / "c", _parts())
    assert is_corpus(tmp_path / "c") and is_corpus(tmp_path / "c" / MANIFEST)
    assert not is_corpus(tmp_path) and not is_corpus(tmp_path / "c" / "shard-00000.tds")
    with pytest.raises(DatasetError, match="already holds a corpus"):
        write_corpus(tmp_path / "c", _parts())
    (tmp_path / "c" / "shard-00002.tds").unlink()
    with pytest.raises(DatasetError, match="shard 2 .* is missing"):
        ShardedCorpus(tmp_path / "c")
    write_corpus(tmp_path / "d", _parts())
    m = tmp_path / "d" / MANIFEST
    doc = json.loads(m.read_text())
    doc["shards"][1]["n"] += 1
    doc["n"] += 1
    m.write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match="not the one the manifest names"):
        ShardedCorpus(tmp_path / "d")
    m.write_text("{")
    with pytest.raises(DatasetError, match="not a readable corpus manifest"):
        ShardedCorpus(tmp_path / "d")
    other = Dataset(samples=np.zeros((2, 12, 3, 2), np.uint8), labels=np.full(2, -1, np.int64),
                    class_names=(), geometry=SensorGeometry(rows=3, cols=2))
    with pytest.raises(GeometryMismatchError):
        write_corpus(tmp_path / "e", [_parts()[0], other])
    assert not (tmp_path / "e" / MANIFEST).exists()  # a corpus cut short has no manifest
