"""``tactedge data synth|info|convert|split``: make, inspect and convert datasets."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    s = sub.add_parser("synth", help="write a synthetic dataset (the simulated skin)")
    s.add_argument("--out", required=True, help="output dataset file")
    s.add_argument("--materials", type=int, default=36, help="classes (labelled corpus)")
    s.add_argument("--per-class", type=int, default=100, help="sweeps per material")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--corpus", choices=("labelled", "unlabelled"), default="labelled",
                   help="'unlabelled': the ~6200-sample pretraining corpus of another set-up")
    s.add_argument("--rows", type=int, default=4)
    s.add_argument("--cols", type=int, default=4)
    s.add_argument("--rate", type=float, default=750.0, help="sample rate, Hz")
    s.add_argument("--bits", type=int, default=8, help="ADC bits")
    s.add_argument("--length", type=int, default=1000, help="steps per sample")
    s.add_argument("--json", action="store_true", help="print a JSON summary")

    i = sub.add_parser("info", help="describe a dataset (tactedge or TactMat .h5)")
    i.add_argument("path")
    i.add_argument("--verify", action="store_true", help="check checksums / the TactMat hash")
    i.add_argument("--json", action="store_true", help="print one JSON document")

    c = sub.add_parser("convert", help="convert a dataset (e.g. tactmat.h5) to the tactedge format")
    c.add_argument("path")
    c.add_argument("--out", required=True)
    c.add_argument("--drop-nonfinite", action="store_true",
                   help="drop samples holding NaN/Inf instead of refusing")

    pl = sub.add_parser("plot", help="draw samples of a dataset to a PNG (all taxels over time)")
    pl.add_argument("path")
    pl.add_argument("--out", required=True, help="PNG to write")
    pl.add_argument("--index", type=int, nargs="+", help="sample indices (default: one per "
                    "class for up to 6 classes)")

    sp = sub.add_parser("split", help="print the study's split of a dataset as JSON")
    sp.add_argument("path")
    sp.add_argument("--split", default="full", choices=("full", "50/50", "80/20", "95/5"))
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--out", help="write split.json here instead of stdout")


def run(args: argparse.Namespace) -> int:
    action: str = args.action
    handler = {"synth": _synth, "info": _info, "convert": _convert, "split": _split,
               "plot": _plot}[action]
    return handler(args)


def _summary(ds: Any, path: str) -> dict[str, Any]:
    import numpy as np

    counts = ds.class_counts()
    w = ds.samples
    prov = {}
    for k, v in ds.provenance.items():
        u = np.unique(v)
        prov[k] = {"distinct": int(u.size), "examples": [x.item() for x in u[:5]]}
    return {
        "path": path,
        "n": len(ds),
        "length": ds.length,
        "dtype": str(w.dtype),
        "geometry": ds.geometry.to_dict(),
        "classes": ds.n_classes,
        "class_names": list(ds.class_names),
        "per_class": {"min": int(counts.min()) if counts.size else 0,
                      "max": int(counts.max()) if counts.size else 0,
                      "empty": [ds.class_names[i] for i in np.flatnonzero(counts == 0)]},
        "unlabelled": int((ds.labels == -1).sum()),
        "nonfinite_samples": int(ds.nonfinite_count),
        "provenance": prov,
        "meta": {k: v for k, v in ds.meta.items() if k != "families"},
    }


def _print(summary: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, indent=2, sort_keys=True))
        return
    g = summary["geometry"]
    print(f"{summary['path']}: {summary['n']} samples × {summary['length']} steps, "
          f"{g['rows']}×{g['cols']} taxels @ {g['rate_hz']:g} Hz, {g['adc_bits']}-bit "
          f"({summary['dtype']})")
    pc = summary["per_class"]
    if summary["classes"]:
        print(f"  classes: {summary['classes']} ({pc['min']}..{pc['max']} per class"
              + (f", EMPTY: {', '.join(pc['empty'])}" if pc["empty"] else "") + ")"
              + (f", unlabelled: {summary['unlabelled']}" if summary["unlabelled"] else ""))
    else:
        print(f"  no classes: an unlabelled corpus ({summary['unlabelled']} samples)")
    if summary["nonfinite_samples"]:
        print(f"  WARNING: {summary['nonfinite_samples']} samples contain NaN/Inf")
    for k, v in summary["provenance"].items():
        print(f"  provenance {k}: {v['distinct']} distinct, e.g. {v['examples']}")
    if summary["meta"]:
        print(f"  meta: {json.dumps(summary['meta'], sort_keys=True)}")


def _synth(args: argparse.Namespace) -> int:
    import time

    from tactedge.data import save_dataset
    from tactedge.data.synth import synthesize
    from tactedge.geometry import SensorGeometry

    geometry = SensorGeometry(rows=args.rows, cols=args.cols, rate_hz=args.rate,
                              adc_bits=args.bits)
    t0 = time.perf_counter()
    ds = synthesize(materials=args.materials, per_class=args.per_class, seed=args.seed,
                    geometry=geometry, length=args.length, corpus=args.corpus)
    t1 = time.perf_counter()
    save_dataset(ds, args.out)
    summary = _summary(ds, args.out)
    summary["seconds"] = {"synthesize": round(t1 - t0, 2),
                          "write": round(time.perf_counter() - t1, 2)}
    if args.json:
        _print(summary, True)
    else:
        print(f"wrote {args.out}: {len(ds)} samples in {t1 - t0:.1f} s", file=sys.stderr)
    return 0


def _info(args: argparse.Namespace) -> int:
    from tactedge.data import load_dataset

    ds = load_dataset(args.path, verify=args.verify)
    summary = _summary(ds, args.path)
    summary["verified"] = bool(args.verify)
    _print(summary, args.json)
    return 0


def _convert(args: argparse.Namespace) -> int:
    from tactedge.data import load_dataset, save_dataset

    ds = load_dataset(args.path)
    if args.drop_nonfinite:
        ds = ds.drop_nonfinite()
    else:
        ds.require_finite()
    save_dataset(ds, args.out)
    print(f"wrote {args.out}: {len(ds)} samples", file=sys.stderr)
    return 0


def _split(args: argparse.Namespace) -> int:
    from tactedge.data import load_dataset
    from tactedge.data.splits import make_splits

    ds = load_dataset(args.path)
    sp = make_splits(ds.labels, args.split, args.seed, n_classes=ds.n_classes)
    text = json.dumps(sp.to_dict())
    if args.out:
        from tactedge._atomic import atomic_write_text

        atomic_write_text(args.out, text)
    else:
        print(text)
    return 0


def _plot(args: argparse.Namespace) -> int:
    import numpy as np

    from tactedge.data import load_dataset
    from tactedge.errors import ConfigError, require

    ds = load_dataset(args.path)
    if args.index:
        idx = list(args.index)
        bad = [i for i in idx if not 0 <= i < len(ds)]
        if bad:
            raise ConfigError(f"sample indices {bad} outside 0..{len(ds) - 1}")
    else:
        classes = [c for c in range(ds.n_classes) if (ds.labels == c).any()][:6]
        idx = [int(np.flatnonzero(ds.labels == c)[0]) for c in classes] or list(
            range(min(3, len(ds))))
    if not idx:
        raise ConfigError(f"{args.path} holds no samples to plot")
    mpl: Any = require("matplotlib", "plot", "drawing samples")
    mpl.use("Agg")
    plt: Any = require("matplotlib.pyplot", "plot", "drawing samples")
    fig, axes = plt.subplots(len(idx), 1, figsize=(10, 2.2 * len(idx)), squeeze=False)
    rate = ds.geometry.rate_hz
    for ax, i in zip(axes[:, 0], idx, strict=True):
        w = np.asarray(ds.windows()[i], dtype=np.float64)
        ax.plot(np.arange(w.shape[0]) / rate, w, lw=0.5)
        label = ds.class_names[ds.labels[i]] if ds.labels[i] >= 0 else "unlabelled"
        ax.set_ylabel("digits")
        ax.set_title(f"sample {i}: {label}", fontsize=9, loc="left")
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    from pathlib import Path

    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)
    plt.close(fig)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0
