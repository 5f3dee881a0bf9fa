"""Cheap difficulty proxies for the synthetic skin (see docs/synthetic-skin.md).

Prints, for the fixed test set of the study's splits:
  linear   ridge classifier on raw windows (normalized per taxel)
  spectral ridge classifier on per-taxel log band powers + level statistics
           (a stand-in for what a CNN can extract)
for the 'full' split and for '95/5' (about four labels per class).

    python scripts/calibrate_synth.py --per-class 100 [--data PATH]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from tactedge.data import load_dataset
from tactedge.data.splits import make_splits
from tactedge.data.synth import synthesize


def ridge_fit_predict(xtr: np.ndarray, ytr: np.ndarray, xte: np.ndarray, k: int,
                      lam: float) -> np.ndarray:
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-6
    a, b = (xtr - mu) / sd, (xte - mu) / sd
    y = np.eye(k)[ytr] - 1.0 / k
    # dual form: cheap when features outnumber samples
    g = a @ a.T
    alpha = np.linalg.solve(g + lam * np.trace(g) / len(g) * np.eye(len(g)), y)
    return np.argmax(b @ (a.T @ alpha), axis=1)


def spectral_features(w: np.ndarray, rate: float) -> np.ndarray:
    """w: [N, L, T] raw -> [N, F] log band powers per taxel + level stats."""
    x = w.astype(np.float32)
    mean = x.mean(1)
    xd = x - x.mean(1, keepdims=True)
    spec = np.abs(np.fft.rfft(xd * np.hanning(x.shape[1])[None, :, None], axis=1)) ** 2
    f = np.fft.rfftfreq(x.shape[1], 1 / rate)
    edges = np.geomspace(2.0, rate / 2, 25)
    pairs = zip(edges[:-1], edges[1:], strict=True)
    bands = [spec[:, (f >= lo) & (f < hi)].mean(1) for lo, hi in pairs]
    bp = np.log(np.stack(bands, 1) + 1e-3)  # [N, B, T]
    bp_mean = bp.mean(2)  # taxel-averaged band power: robust to contact location
    return np.concatenate([bp_mean, bp.reshape(len(x), -1) * 0.3, mean, x.std(1)], 1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data")
    ap.add_argument("--per-class", type=int, default=100)
    ap.add_argument("--materials", type=int, default=36)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lam", type=float, default=1.0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    ds = load_dataset(args.data) if args.data else synthesize(args.materials, args.per_class,
                                                               args.seed)
    t_syn = time.perf_counter() - t0
    w = np.asarray(ds.windows())
    k = ds.n_classes
    raw = w.astype(np.float32).reshape(len(w), -1)
    spec = spectral_features(w, ds.geometry.rate_hz)
    out: dict[str, object] = {"n": len(ds), "synth_s": round(t_syn, 1)}
    for split in ("full", "95/5"):
        sp = make_splits(ds.labels, split, seed=0)
        tr = np.concatenate([sp.train, sp.val])
        for name, feats in (("linear", raw), ("spectral", spec)):
            pred = ridge_fit_predict(feats[tr], ds.labels[tr], feats[sp.test], k, args.lam)
            out[f"{name}@{split}"] = round(float((pred == ds.labels[sp.test]).mean()) * 100, 1)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
