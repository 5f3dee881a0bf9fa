r"""Linear probes of a Table II grid's pretrained encoders, beside randomly initialised ones.

    OMP_NUM_THREADS=1 python scripts/probe_encoders.py --grid out/table2-cpu \
        --data out/synth.tds [--json]

(``OMP_NUM_THREADS=1`` keeps numpy's solver to one core beside a running grid; about
35 CPU-s per encoder on the default skin.)

For every encoder a grid pretrained (``GRID/encoders/*/``, one per method, setting
and seed), the encoder is frozen and a multinomial logistic regression (the
recalibration's solver, λ by cross-validation) is fitted on its output for the
labelled fine-tuning part of the same split and seed (train + val: what that cell's
fine-tuning saw), then scored on the fixed test set. Beside it, the same probe on a
randomly initialised encoder of the same shape, seed and normalizer. A pretrained
representation that carries what the classes need beats the random one by a wide
margin here even where fine-tuning from it gains nothing: that separates "the
pretraining learnt little" from "fine-tuning washed out what it learnt".
Fine-tuned test accuracies of the grid's cells are printed beside (none and the method).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tactedge.data import load_dataset
from tactedge.data.prepare import normalize, supervised_labels
from tactedge.data.splits import make_splits
from tactedge.experiment.plan import Cell
from tactedge.machine import cpu_label
from tactedge.preprocess import Normalizer
from tactedge.recalibrate.heads import fit_linear_head
from tactedge.train.encoder_ckpt import load_encoder
from tactedge.train.model import ModelConfig, build_encoder


def _features(encoder: torch.nn.Module, x: np.ndarray, batch: int = 64) -> np.ndarray:
    out = []
    with torch.no_grad():
        for i in range(0, len(x), batch):
            xb = torch.from_numpy(x[i:i + batch]).unsqueeze(1)
            out.append(encoder(xb).flatten(1).double().numpy())
    return np.concatenate(out)


def _probe(encoder: torch.nn.Module, x_fit: np.ndarray, y_fit: np.ndarray,
           x_test: np.ndarray, y_test: np.ndarray, k: int) -> dict[str, Any]:
    e_fit, e_test = _features(encoder, x_fit), _features(encoder, x_test)
    fit = fit_linear_head(e_fit, y_fit, k, k)
    head = fit.head
    u = (e_test - head.mean) / head.scale
    pred = (u @ head.weight.T + head.bias).argmax(1)
    return {"test_accuracy": round(float((pred == y_test).mean()), 4),
            "lambda": fit.regularisation["l2"], "converged": fit.convergence["converged"]}


def _cell_accuracy(grid: Path, method: str, setting: str, seed: int) -> float | None:
    path = grid / "cells" / f"{Cell(method, setting, seed).id}.json"
    if not path.is_file():
        return None
    return round(float(json.loads(path.read_text())["test_accuracy"]), 4)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", required=True, type=Path, help="a table2 grid directory")
    ap.add_argument("--data", required=True, help="the grid's labelled dataset")
    ap.add_argument("--only", nargs="+", metavar="DIGEST", help="probe only these encoders")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset(args.data)
    labels, _ = supervised_labels(ds)
    k = len(ds.class_names)
    rows = []
    for cost_file in sorted((args.grid / "encoders").glob("*/pretrain-cost.json")):
        if args.only and cost_file.parent.name not in args.only:
            continue
        key = json.loads(cost_file.read_text())["key"]
        method, seed = key["method"], int(key["seed"])
        # no split in the key: pretrained on the unlabelled corpus
        setting = key.get("split", "unlabelled/100")
        split = Cell(method, setting, seed).split  # what that setting's cells fine-tune on
        encoder, config = load_encoder(cost_file.parent)
        norm = Normalizer.from_dict(config["normalization"])
        splits = make_splits(labels, split, seed, n_classes=k)
        fit_idx = np.sort(np.concatenate([splits.train, splits.val]))
        x_fit, x_test = normalize(norm, ds, fit_idx), normalize(norm, ds, splits.test)
        y_fit, y_test = labels[fit_idx], labels[splits.test]
        torch.manual_seed(seed)
        random = build_encoder(ModelConfig.from_dict(config["model"])).eval()
        rows.append({
            "method": method, "setting": setting, "seed": seed, "fit_samples": int(fit_idx.size),
            "probe_pretrained": _probe(encoder, x_fit, y_fit, x_test, y_test, k),
            "probe_random": _probe(random, x_fit, y_fit, x_test, y_test, k),
            "finetuned": _cell_accuracy(args.grid, method, setting, seed),
            "finetuned_none": _cell_accuracy(args.grid, "none", setting, seed),
        })
        print(f"{method} {setting} seed {seed}: probe {rows[-1]['probe_pretrained']} "
              f"random {rows[-1]['probe_random']}", file=sys.stderr)
    doc = {"cpu": cpu_label(), "grid": str(args.grid), "data": args.data, "rows": rows}
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    print(f"linear probes of {args.grid}'s encoders ({doc['cpu']}); test accuracy %")
    print("| method | setting | seed | fit on | probe, pretrained | probe, random init "
          "| fine-tuned | fine-tuned, none |")
    print("|---|---|---|---|---|---|---|---|")

    def pct(v: float | None) -> str:
        return "—" if v is None else f"{100 * v:.1f}"

    for r in sorted(rows, key=lambda r: (r["setting"], r["method"], r["seed"])):
        print(f"| {r['method']} | {r['setting']} | {r['seed']} | {r['fit_samples']} | "
              f"{pct(r['probe_pretrained']['test_accuracy'])} | "
              f"{pct(r['probe_random']['test_accuracy'])} | {pct(r['finetuned'])} | "
              f"{pct(r['finetuned_none'])} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
