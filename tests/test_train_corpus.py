"""Pretraining on a sharded corpus: every rank reads only its shards, under an
address-space limit the corpus does not fit in, and trains what one process trains."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dist_corpus  # noqa: E402

from tactedge.data.shards import ShardedCorpus  # noqa: E402
from tactedge.errors import ConfigError  # noqa: E402
from tactedge.preprocess import Normalizer  # noqa: E402
from tactedge.train.corpus import ShardGroupReader  # noqa: E402
from tactedge.train.distributed import DistContext  # noqa: E402
from tactedge.train.loop import StepContext  # noqa: E402

MODEL = {"channels": [2, 2, 2], "kernel": [3, 1]}


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_each_rank_reads_its_own_groups_rows_of_every_global_batch(tmp_path: Path) -> None:
    data = dist_corpus.make_corpus(tmp_path / "c", shards=4, per_shard=7,
                                   length=20)
    corpus = ShardedCorpus(data)
    idx = np.arange(len(corpus), dtype=np.int64)
    norm = Normalizer(np.zeros(4), np.ones(4), adc_max=255)
    readers = [ShardGroupReader(ShardedCorpus(data), norm, idx, 5, 2, DistContext(r, 2))
               for r in range(2)]
    single = ShardGroupReader(ShardedCorpus(data), norm, idx, 5, 2)
    steps = 3
    seen: list[int] = []
    for step in range(1, steps + 1):
        ctx = StepContext(1, step, step - 1, steps, steps, 5)
        rows_all, x_all, n_all = single.read(ctx)
        assert rows_all == slice(0, n_all)
        got = [r.read(ctx) for r in readers]
        assert got[0][2] == got[1][2] == n_all
        assert got[0][0].stop == got[1][0].start and got[1][0].stop == n_all
        for rows, x, _ in got:  # each rank holds exactly its rows of the one-process batch
            assert torch.equal(x, x_all[rows])
        parts = single.parts(1, steps)
        seen += [int(i) for g in parts for i in g[step - 1]]
    assert sorted(seen) == idx.tolist()  # an epoch covers every sample once
    shards_of = [set(corpus.locate(np.concatenate(readers[r].parts(1, steps)[r]))[0].tolist())
                 for r in range(2)]
    assert shards_of == [{0, 1}, {2, 3}]
    with pytest.raises(ConfigError, match="multiple of the world size"):
        ShardGroupReader(corpus, norm, idx, 5, 3, DistContext(0, 2))
    with pytest.raises(ConfigError, match="fewer than the 20 steps"):
        single.parts(2, 20)


def test_a_corpus_is_pretrained_whole(tmp_path: Path) -> None:
    from tactedge.train.pretrain import PretrainRequest, pretrain
    from tactedge.train.profiles import Profile

    data = dist_corpus.make_corpus(tmp_path / "c", shards=2, per_shard=4, length=200)
    profile = Profile("t", epochs=1, batch_size=4, lr=1e-3)
    with pytest.raises(ConfigError, match="use --unlabelled"):
        pretrain(PretrainRequest(data=data, out=tmp_path / "enc", method="ae", split="50/50",
                                 profile=profile, device="cpu", progress=False))
    one = data / "shard-00000.tds"  # a dataset file has no shards to group
    with pytest.raises(ConfigError, match="applies to a sharded corpus"):
        pretrain(PretrainRequest(data=one, out=tmp_path / "enc", method="ae", unlabelled=True,
                                 profile=profile, device="cpu", progress=False, shard_groups=2))


@pytest.mark.slow
def test_two_ranks_under_a_memory_limit_train_what_one_process_trains(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """16 shards of 1000 float32 sweeps (256 MB); each rank may grow by 160 MB after
    start-up (torch and its process group), so neither can hold the corpus (checked:
    allocating it fails), and each reads only its 8 shards. The losses are those of one
    process with two shard groups."""
    shards, per, length, headroom = 16, 1000, 1000, 160 << 20
    data = dist_corpus.make_corpus(tmp_path / "c", shards, per, length, dtype="float32")
    size = sum(f.stat().st_size for f in data.iterdir())
    assert size > 256e6 and size > headroom
    # Each new thread's malloc arena reserves 64 MB of address space (not memory): two
    # arenas a process keep what the limit measures the rank's data, not its threads.
    monkeypatch.setenv("MALLOC_ARENA_MAX", "2")
    torch.multiprocessing.spawn(
        dist_corpus.rank_main, nprocs=2,
        args=(2, _free_port(), str(data), str(tmp_path), "ae", 1, 160, headroom, MODEL))
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    ref = dist_corpus.pretrain_losses(data, tmp_path / "single", "ae", 1, 160, 2, MODEL,
                                      double=False)
    assert ref["used"] == shards * per and np.isfinite(ref["losses"]).all()
    for r, got in enumerate(ranks):
        assert got["whole_loaded"] is False  # the limit bites
        assert got["status"]["VmPeak"] <= got["limit"]
        assert got["opened"] == list(range(8 * r, 8 * r + 8))  # its own shards only
        assert got["normalization"] == ref["normalization"]  # bit for bit
        rel = np.abs(np.asarray(got["losses"]) - ref["losses"]) / np.abs(ref["losses"])
        assert rel.max() < 1e-5, f"rank {r}: losses differ by {rel.max():.2e} relative"
