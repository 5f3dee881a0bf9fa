"""Data-parallel pretraining: two gloo processes match one process with the same global batch."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dist_toy  # noqa: E402

from tactedge.train.distributed import (  # noqa: E402
    SINGLE,
    DistContext,
    GlobalBatchNorm,
    global_batchnorm,
    global_moments,
)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_rows_cover_a_batch_once_in_order() -> None:
    for n in (1, 2, 9, 13):
        for world in (1, 2, 3):
            parts = [DistContext(r, world).rows(n) for r in range(world)]
            got = np.concatenate([np.arange(n)[p] for p in parts])
            assert got.tolist() == list(range(n))
            sizes = [p.stop - p.start for p in parts]
            assert max(sizes) - min(sizes) <= 1


def test_single_process_changes_nothing() -> None:
    torch.manual_seed(0)
    bn = torch.nn.BatchNorm2d(3)
    g = global_batchnorm(torch.nn.Sequential(bn))[0]
    assert isinstance(g, GlobalBatchNorm) and g.weight is bn.weight
    x = torch.randn(5, 3, 7, 2)
    ref = torch.nn.BatchNorm2d(3)
    ref.load_state_dict(bn.state_dict())
    assert torch.equal(g(x), ref(x))
    assert torch.equal(g.running_var, ref.running_var)
    mean, var, count = global_moments(x)
    assert float(count) == 5 * 7 * 2
    assert torch.allclose(mean, x.mean((0, 2, 3)), atol=1e-6)
    assert torch.allclose(var, x.var((0, 2, 3), unbiased=False), atol=1e-6)
    m = (torch.arange(7) < 3).to(x.dtype)[None, None, :, None]
    mean_m, _, count_m = global_moments(x, m)
    assert float(count_m) == 5 * 3 * 2
    assert torch.allclose(mean_m, x[:, :, :3].mean((0, 2, 3)), atol=1e-6)
    out = SINGLE.step_out(torch.tensor(2.0), 4, 4, {"a": 1.0})
    assert (float(out.loss), out.n, out.sums) == (2.0, 4, {"a": 1.0})


@pytest.mark.slow
def test_two_gloo_ranks_match_one_process_for_20_steps(tmp_path: Path) -> None:
    mp = torch.multiprocessing
    mp.spawn(dist_toy.rank_main, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    single = dist_toy.run()
    ref = np.asarray(single["losses"])
    assert ref.size == 20 and np.all(np.isfinite(ref))
    assert ref[-1] < ref[0]  # it learns something, so the steps are not all alike
    for r in ranks:
        got = np.asarray(r["losses"])
        assert got.shape == ref.shape
        rel = np.abs(got - ref) / np.abs(ref)
        assert rel.max() < 1e-5, f"step losses differ by {rel.max():.2e} relative"
    # every rank holds the same weights and the same EMA target (BatchNorm buffers included)
    for part in ("context", "target"):
        a, b = ranks[0][part], ranks[1][part]
        for k in a:
            np.testing.assert_allclose(a[k], b[k], rtol=0, atol=0, err_msg=f"{part}.{k}")
            np.testing.assert_allclose(a[k], single[part][k], rtol=1e-4, atol=1e-6,
                                       err_msg=f"{part}.{k} vs one process")


@pytest.mark.slow
def test_pretraining_under_two_gloo_ranks_matches_one_process(tmp_path: Path) -> None:
    """AE, MAE and JEPA through the real runner: 20 steps, uneven shards (30 / 31)."""
    import dist_pretrain

    data = dist_pretrain.make_corpus(tmp_path / "corpus.tds")
    torch.multiprocessing.spawn(dist_pretrain.rank_main,
                                args=(2, _free_port(), str(data), str(tmp_path)), nprocs=2)
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert (tmp_path / "enc-jepa-rank0" / "config.json").is_file()
    assert not (tmp_path / "enc-jepa-rank1").exists()  # only rank 0 writes the ENC_DIR
    for m in dist_pretrain.METHODS:
        ref = np.asarray(dist_pretrain.losses(data, tmp_path / f"single-{m}", m))
        assert ref.size == dist_pretrain.STEPS and ref[-1] < ref[0]
        for r in ranks:
            rel = np.abs(np.asarray(r[m]) - ref) / np.abs(ref)
            assert rel.max() < 1e-5, f"{m}: step losses differ by {rel.max():.2e} relative"


@pytest.mark.slow
def test_sharded_normalizer_equals_the_one_process_fit_bit_for_bit(tmp_path: Path) -> None:
    """Each of 3 ranks reads only its chunks; after the all-reduce all hold the very
    normalizer one process fits from the same chunks (and Normalizer.fit's one pass
    within float rounding)."""
    import dist_pretrain

    from tactedge.data import load_dataset
    from tactedge.data.prepare import normalizer_blocks, normalizer_from_blocks
    from tactedge.preprocess import Normalizer

    data = dist_pretrain.make_corpus(tmp_path / "corpus.tds")
    ds = load_dataset(data)
    idx = np.arange(dist_pretrain.N, dtype=np.int64)
    mine = normalizer_blocks(ds, idx, 1, 3, chunk=8)
    assert np.flatnonzero(mine[0].any(axis=1)).tolist() == [1, 4, 7]  # its chunks only
    torch.multiprocessing.spawn(dist_pretrain.rank_normalizer,
                                args=(3, _free_port(), str(data), str(tmp_path)), nprocs=3)
    single = normalizer_from_blocks(ds, normalizer_blocks(ds, idx, chunk=8)).to_dict()
    raw = np.asarray(ds.samples, np.float32).reshape(idx.size, dist_pretrain.LENGTH, -1)
    once = Normalizer.fit(raw, adc_max=ds.geometry.adc_max)
    for r in range(3):
        got = json.loads((tmp_path / f"norm{r}.json").read_text())
        assert got == single, f"rank {r}"
        np.testing.assert_allclose(got["offset"], once.offset, rtol=1e-6)
        np.testing.assert_allclose(got["scale"], once.scale, rtol=1e-6)
