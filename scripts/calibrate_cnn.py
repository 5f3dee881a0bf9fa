"""A cheap CNN proxy for the synthetic skin's difficulty (see docs/synthetic-skin.md).

TacNet-II's architecture (tactedge.train.model) with fewer channels, a short
cosine schedule and one thread, on the study's fixed test set. The real check
is ``tactedge train --profile cpu``; this is for iterating on the model.

    python scripts/calibrate_cnn.py --data synth.tds --split full --channels 8 16 32 --epochs 12
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch

from tactedge.data import load_dataset
from tactedge.data.splits import make_splits
from tactedge.train.model import ModelConfig, build_model


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="full")
    ap.add_argument("--channels", type=int, nargs=3, default=[8, 16, 32])
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    ds = load_dataset(args.data)
    w = np.asarray(ds.windows(), np.float32)
    sp = make_splits(ds.labels, args.split, seed=args.seed, n_classes=ds.n_classes)
    mu = w[sp.train].mean((0, 1))
    sd = w[sp.train].std((0, 1)) + 1e-3
    x = torch.from_numpy((w - mu) / sd)[:, None]
    y = torch.from_numpy(ds.labels)
    cfg = ModelConfig(length=ds.length, taxels=w.shape[2], classes=ds.n_classes,
                      channels=tuple(args.channels), hidden=128)
    model = build_model(cfg.to_dict())
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=1e-4)
    steps = args.epochs * math.ceil(len(sp.train) / args.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, args.lr, total_steps=steps)
    gen = torch.Generator().manual_seed(args.seed)

    def acc(idx: np.ndarray) -> float:
        model.eval()
        with torch.no_grad():
            out = torch.cat([model(x[idx[i:i + 256]])[0] for i in range(0, len(idx), 256)])
        return float((out.argmax(1) == y[idx]).float().mean()) * 100

    hist = []
    best = (-1.0, 0.0)
    for _ in range(args.epochs):
        model.train()
        order = sp.train[torch.randperm(len(sp.train), generator=gen).numpy()]
        for i in range(0, len(order), args.batch):
            b = order[i:i + args.batch]
            if len(b) < 2:
                continue
            loss = torch.nn.functional.cross_entropy(model(x[b])[0], y[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        va, te = (acc(sp.val) if len(sp.val) else 0.0), acc(sp.test)
        hist.append((round(va, 1), round(te, 1)))
        if va >= best[0]:
            best = (va, te)
    print(json.dumps({"data": args.data, "split": args.split, "channels": args.channels,
                      "epochs": args.epochs, "test_at_best_val": round(best[1], 1),
                      "final_test": hist[-1][1], "history": hist,
                      "seconds": round(time.perf_counter() - t0, 1)}))


if __name__ == "__main__":
    main()
