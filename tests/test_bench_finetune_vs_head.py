"""Head-only recalibration against full fine-tuning (bench/finetune_vs_head.py):
the comparison runs end to end on the tiny smoke run, and its pieces do what they say."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tactedge.bench.finetune_vs_head import balanced_order


def test_balanced_order_draws_every_group_alike() -> None:
    groups = np.array([0] * 50 + [1] * 3 + [2] * 1, np.int64)
    rng = np.random.default_rng(0)
    order = balanced_order(groups, 8, rng)
    assert order.size == 24
    assert np.bincount(groups[order]).tolist() == [8, 8, 8]
    big = order[groups[order] == 0]
    assert np.unique(big).size == 8  # a large group: without replacement
    small = order[groups[order] == 1]
    assert sorted(np.bincount(small).tolist()[50:]) == [2, 3, 3]  # repeated evenly
    assert not np.array_equal(order, balanced_order(groups, 8, rng))  # a new draw each epoch


@pytest.mark.slow
def test_comparison_runs_and_fine_tuning_learns(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """On the smoke run (5 materials, 3×3 skin): both arms, both scenarios, one k; the
    fine-tuned model keeps the base's logits for the old classes before training and
    recognises the new materials well above chance after."""
    import torch
    from export_runs import built

    from tactedge.bench.finetune_vs_head import (
        Recipe,
        compare,
        finetune,
        main,
        standard_corpus,
    )
    from tactedge.train.run import load_run

    b = built()
    corpus = standard_corpus(b.run, new_per_class=20)
    base, config, _ = load_run(b.run)
    from tactedge.preprocess import Normalizer

    norm = Normalizer.from_dict(config["normalization"])
    raw = np.asarray(corpus.new.samples[:12]).reshape(12, 150, 9)
    y = np.array([5 + i % 6 for i in range(12)], np.int64)
    imprinted, cost = finetune(b.run, norm(raw), y, y, 11, Recipe(epochs=0))
    assert cost["train_loss"] == []
    with torch.no_grad():
        xb = torch.from_numpy(norm(raw))[:, None]
        before, _ = base(xb)
        after, _ = imprinted(xb)
    np.testing.assert_allclose(after[:, :5].numpy(), before.numpy(), rtol=1e-5, atol=1e-5)
    assert after.shape == (12, 11)

    result = compare(b.run, b.int8, corpus, (2,), Recipe(epochs=30, per_group=8), tmp_path,
                     repeats=5)
    new = {r["arm"]: r for r in result["new"]}
    assert set(new) == {"head-only logreg", "head-only prototype", "full fine-tuning"}
    ft = new["full fine-tuning"]
    assert ft["new_accuracy"] >= 3 / 11  # 11 classes: chance is 1/11
    assert ft["train_loss"][-1] < ft["train_loss"][0]
    for r in new.values():
        assert r["fit_wall_s"] > 0 and r["bundle_size_bytes"] > 0
        assert r["latency_batch1"]["p50_ms"] > 0
    drift = {r["arm"]: r for r in result["drift"]}
    assert set(drift) == {"parent as is", "head-only offsets+scales",
                          "head-only offsets+scales+head", "full fine-tuning"}
    path = tmp_path / "result.json"
    path.write_text(json.dumps(result))
    png = tmp_path / "plot.png"
    assert main(["--tables", str(path), str(path), "--plot", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
