"""Pretraining samples per second on 1 and 2 ranks of a sharded corpus, side by side.

``python -m tactedge.bench.pretrain_ranks [--shards 8 --per-shard 256 --rows 4
--cols 4 --length 1000 --method ae --epochs 1 --batch 64 --rounds 2] [--json]``

Writes a synthetic unlabelled corpus in shards (:func:`tactedge.data.shards.write_corpus`,
uint8 sweeps of the simulated skin), then runs the real command under torchrun,
``torchrun --standalone --nproc_per_node N -m tactedge pretrain --data CORPUS
--unlabelled --threads 1``, for N = 1 and 2, alternating (1, 2, 1, 2, ...) so that load
from other processes falls on both alike. Each rank runs one torch thread: two ranks
use two cores, one rank one. Samples per second = samples × epochs / the loop's
``fit_seconds`` (the ENC_DIR's ``timing``: start-up and the normalizer pass are
outside it). Printed with the CPU and the load average before and after each run: on
a shared machine the ratio says little, and the script says so.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from tactedge.data import Dataset
from tactedge.data.shards import write_corpus
from tactedge.errors import ConfigError
from tactedge.geometry import SensorGeometry
from tactedge.machine import cpu_label

__all__ = ["main", "write_synthetic_corpus"]


def write_synthetic_corpus(folder: Path, shards: int, per_shard: int, rows: int, cols: int,
                           length: int, seed: int = 0) -> Path:
    """A corpus of ``shards × per_shard`` uint8 sweeps: per-taxel levels, a slow wave,
    noise (written shard by shard)."""
    geometry = SensorGeometry(rows=rows, cols=cols)

    def parts() -> Any:
        t = np.arange(length, dtype=np.float32)[None, :, None, None]
        for s in range(shards):
            rng = np.random.default_rng([seed, s])
            level = rng.uniform(30, 200, (per_shard, 1, rows, cols)).astype(np.float32)
            wave = 25 * np.sin(t / rng.uniform(5, 40, (per_shard, 1, 1, 1)).astype(np.float32))
            x = level + wave + rng.normal(0, 3, (per_shard, length, rows, cols)).astype(
                np.float32)
            yield Dataset(samples=np.clip(x, 0, 255).astype(np.uint8),
                          labels=np.full(per_shard, -1, np.int64), class_names=(),
                          geometry=geometry)

    write_corpus(folder, parts(), meta={"generator": "tactedge.bench.pretrain_ranks"})
    return folder


def _run(ranks: int, corpus: Path, out: Path, args: argparse.Namespace) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
           f"--nproc_per_node={ranks}", "-m", "tactedge", "pretrain", "--method", args.method,
           "--data", str(corpus), "--unlabelled", "--out", str(out), "--device", "cpu",
           "--threads", "1", "--epochs", str(args.epochs), "--batch-size", str(args.batch),
           "--profile", "cpu", "--quiet", "--force"]
    before = os.getloadavg()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise ConfigError(f"{ranks} rank(s) failed ({proc.returncode}): {proc.stderr[-2000:]}")
    config = json.loads((out / "config.json").read_text())
    t = config["timing"]
    samples = config["data"]["used"] * config["metrics"]["epochs_run"]
    return {"ranks": ranks, "samples": samples, "fit_seconds": t["fit_seconds"],
            "samples_per_s": round(samples / t["fit_seconds"], 2),
            "final_loss": config["metrics"]["final_loss"],
            "loadavg_before": [round(v, 2) for v in before],
            "loadavg_after": [round(v, 2) for v in os.getloadavg()]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shards", type=int, default=8)
    p.add_argument("--per-shard", type=int, default=256)
    p.add_argument("--rows", type=int, default=4)
    p.add_argument("--cols", type=int, default=4)
    p.add_argument("--length", type=int, default=1000)
    p.add_argument("--method", default="ae", choices=["ae", "mae", "jepa"])
    p.add_argument("--epochs", type=int, default=1)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--rounds", type=int, default=2, help="1-rank / 2-rank pairs, alternated")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="tactedge-ranks-") as tmp:
        corpus = write_synthetic_corpus(Path(tmp) / "corpus", args.shards, args.per_shard,
                                        args.rows, args.cols, args.length)
        runs = [_run(n, corpus, Path(tmp) / f"enc-{n}-{r}", args)
                for r in range(args.rounds) for n in (1, 2)]
    rate = {n: statistics.median(x["samples_per_s"] for x in runs if x["ranks"] == n)
            for n in (1, 2)}
    doc = {"cpu": cpu_label(), "cpus": os.cpu_count(), "corpus": {
               "shards": args.shards, "samples": args.shards * args.per_shard,
               "geometry": f"{args.rows}x{args.cols}", "length": args.length},
           "method": args.method, "batch": args.batch, "epochs": args.epochs, "runs": runs,
           "samples_per_s_median": rate, "speedup_2_over_1": round(rate[2] / rate[1], 2)}
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        print()
        return 0
    print(f"pretraining {args.method}, {args.shards * args.per_shard} samples "
          f"({args.rows}x{args.cols}, {args.length} steps) in {args.shards} shards, batch "
          f"{args.batch}, {doc['cpu']}, {doc['cpus']} CPUs")
    print(f"{'ranks':>5} {'samples/s':>10} {'fit s':>8} {'loss':>8}  load before -> after")
    for x in runs:
        print(f"{x['ranks']:>5} {x['samples_per_s']:>10.1f} {x['fit_seconds']:>8.2f} "
              f"{x['final_loss']:>8.4f}  {x['loadavg_before'][0]:.2f} -> "
              f"{x['loadavg_after'][0]:.2f}")
    print(f"median samples/s: 1 rank {rate[1]:.1f}, 2 ranks {rate[2]:.1f}: "
          f"{doc['speedup_2_over_1']:.2f}x (meaningful only at a load average below ~0.5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
