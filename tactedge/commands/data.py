"""``tactedge data synth|info|convert|import|split|plot``: make, inspect and convert datasets."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tactedge._atomic import atomic_write_text
from tactedge._cli_types import COUNT, RATE, SEED, InputPath, Number, OutputFile
from tactedge.data import load_dataset, save_dataset
from tactedge.data.arrays import dataset_from_arrays
from tactedge.data.materials import WORLD_MATERIALS
from tactedge.data.splits import make_splits
from tactedge.data.synth import DAY_CHANGES, N_DAYS, synthesize
from tactedge.errors import ConfigError, DatasetError, require
from tactedge.geometry import SensorGeometry

_TAXELS = Number(lo=1, hi=4096, integer=True)
_BITS = Number(lo=1, hi=16, integer=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    _synth_arguments(sub)
    i = sub.add_parser("info", help="describe a dataset (tactedge or TactMat .h5)")
    i.add_argument("path", type=InputPath())
    i.add_argument("--verify", action="store_true", help="check checksums / the TactMat hash")
    i.add_argument("--json", action="store_true", help="print one JSON document")
    c = sub.add_parser("convert", help="convert a dataset (e.g. tactmat.h5) to the tactedge format")
    c.add_argument("path", type=InputPath())
    c.add_argument("--out", required=True, type=OutputFile())
    # The non-finite rule always applies (dropped and counted); kept for old scripts.
    c.add_argument("--drop-nonfinite", action="store_true", help=argparse.SUPPRESS)
    _import_arguments(sub)
    pl = sub.add_parser("plot", help="draw samples of a dataset to a PNG (all taxels over time)")
    pl.add_argument("path", type=InputPath())
    pl.add_argument("--out", required=True, type=OutputFile(), help="PNG to write")
    pl.add_argument("--index", type=Number(lo=0, hi=2**62, integer=True), nargs="+",
                    help="sample indices (default: one per "
                    "class for up to 6 classes)")
    sp = sub.add_parser("split", help="print the study's split of a dataset as JSON")
    sp.add_argument("path", type=InputPath())
    sp.add_argument("--split", default="full", choices=("full", "50/50", "80/20", "95/5"))
    sp.add_argument("--seed", type=SEED, default=0)
    sp.add_argument("--out", type=OutputFile(), help="write split.json here instead of stdout")


def _synth_arguments(sub: Any) -> None:
    s = sub.add_parser("synth", help="write a synthetic dataset (the simulated skin)")
    s.add_argument("--out", required=True, type=OutputFile(), help="output dataset file")
    s.add_argument("--materials", type=COUNT, default=36, help="classes (labelled corpus)")
    s.add_argument("--per-class", type=COUNT, default=100, help="sweeps per material")
    s.add_argument("--seed", type=SEED, default=0)
    s.add_argument("--skin", type=SEED, default=0,
                   help="which physical skin: 0 (default) the one the shipped model was trained "
                        "on, another number a replaced skin (its own per-taxel gains, offsets)")
    s.add_argument("--corpus", choices=("labelled", "unlabelled"), default="labelled",
                   help="'unlabelled': the ~6200-sample pretraining corpus of another set-up")
    s.add_argument("--rows", type=_TAXELS, default=4)
    s.add_argument("--cols", type=_TAXELS, default=4)
    s.add_argument("--rate", type=RATE, default=750.0, help="sample rate, Hz")
    s.add_argument("--bits", type=_BITS, default=8, help="ADC bits")
    s.add_argument("--length", type=Number(lo=8, hi=10**7, integer=True), default=1000,
                   help="steps per sample")
    s.add_argument("--day-changes", type=_day_changes, default=DAY_CHANGES, metavar="LIST",
                   help="what a recording day changes, of " + ",".join(DAY_CHANGES)
                        + " (default: all) or 'none'; without offset, the days read as the "
                          "runtime's baseline tracker hands them")
    s.add_argument("--days", type=COUNT, default=N_DAYS,
                   help=f"recording days the sweeps are spread over (default {N_DAYS}: whole "
                        "sessions on a day; more days than sessions change days within a "
                        "session, for training across many draws of the day)")
    s.add_argument("--json", action="store_true", help="print a JSON summary")


def _day_changes(text: str) -> tuple[str, ...]:
    if text.strip() == "none":
        return ()
    parts = tuple(p.strip() for p in text.split(",") if p.strip())
    unknown = [p for p in parts if p not in DAY_CHANGES]
    if unknown or not parts:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give some of {','.join(DAY_CHANGES)}, or 'none'")
    return tuple(c for c in DAY_CHANGES if c in parts)  # in the generator's order


def _import_arguments(sub: Any) -> None:
    im = sub.add_parser(
        "import", help="a dataset from numpy arrays (.npy / .npz) in any axis order",
        description="Import samples and labels held as numpy arrays. The layout names the "
                    "samples array's axes: N samples, L steps, R rows and C cols, or T taxels "
                    "flattened row-major (e.g. N,R,C,L or N,L,T).")
    im.add_argument("path", type=InputPath(),
                    help="samples: a .npy file, or a .npz holding samples (and labels)")
    im.add_argument("--out", required=True, type=OutputFile(), help="dataset file to write")
    im.add_argument("--layout", required=True, help="axis order of the samples, e.g. N,R,C,L")
    im.add_argument("--rate", type=RATE, required=True, help="sample rate, Hz")
    im.add_argument("--adc-bits", type=_BITS, default=8,
                    help="the ADC's resolution; values at 2**bits-1 count as saturated "
                         "(default 8)")
    im.add_argument("--rows", type=_TAXELS, default=None, help="taxel rows (needed with a T axis)")
    im.add_argument("--cols", type=_TAXELS, default=None, help="taxel columns (needed with T)")
    im.add_argument("--samples-key", default=None,
                    help="array name in a .npz (default: 'samples', or its only array)")
    lab = im.add_mutually_exclusive_group()
    lab.add_argument("--labels", default=None,
                     help="a .npy of labels, or the name of an array in the .npz "
                          "(default: the .npz's 'labels')")
    lab.add_argument("--unlabelled", action="store_true", help="an unlabelled corpus")
    names = im.add_mutually_exclusive_group()
    names.add_argument("--classes", default=None, help="class names, comma-separated")
    names.add_argument("--classes-file", default=None, type=InputPath(),
                       help="class names, one a line")
    im.add_argument("--force", action="store_true", help="replace an existing --out")
    im.add_argument("--json", action="store_true", help="print a JSON summary")


def run(args: argparse.Namespace) -> int:
    action: str = args.action
    handler = {"synth": _synth, "info": _info, "convert": _convert, "import": _import,
               "split": _split, "plot": _plot}[action]
    return handler(args)


def _summary(ds: Any, path: str) -> dict[str, Any]:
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


def _fits_in_memory(args: argparse.Namespace, geometry: Any) -> None:
    """Refuse a corpus larger than half the machine's memory before drawing any of it."""
    n = args.per_class * (args.materials if args.corpus == "labelled" else 62)
    need = n * args.length * geometry.taxels * (1 if geometry.adc_bits <= 8 else 2)
    try:
        have = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return  # the system does not say: let the allocation decide
    if need > have // 2:
        raise ConfigError(f"{n} samples × {args.length} steps × {geometry.taxels} taxels need "
                          f"{need / 2**30:.1f} GiB, more than half of this machine's "
                          f"{have / 2**30:.1f} GiB; ask for fewer (--per-class, --length)")


def _synth(args: argparse.Namespace) -> int:
    geometry = SensorGeometry(rows=args.rows, cols=args.cols, rate_hz=args.rate,
                              adc_bits=args.bits)
    _fits_in_memory(args, geometry)
    t0 = time.perf_counter()
    ds = synthesize(materials=args.materials, per_class=args.per_class, seed=args.seed,
                    geometry=geometry, length=args.length, corpus=args.corpus, skin=args.skin,
                    day_changes=args.day_changes, days=args.days)
    t1 = time.perf_counter()
    save_dataset(ds, args.out)
    summary = _summary(ds, args.out)
    invented = [c for c in ds.class_names[WORLD_MATERIALS:]]
    if invented:
        # Past the world's 36 named materials the generator invents numbered ones: say so,
        # they are materials no shipped model knows (what --add teaches it).
        summary["new_materials"] = invented
        print(f"note: {invented[0]}..{invented[-1]} are {len(invented)} invented materials "
              f"beyond the world's {WORLD_MATERIALS} named ones (no shipped model knows them)",
              file=sys.stderr)
    summary["seconds"] = {"synthesize": round(t1 - t0, 2),
                          "write": round(time.perf_counter() - t1, 2)}
    if args.json:
        _print(summary, True)
    else:
        print(f"wrote {args.out}: {len(ds)} samples in {t1 - t0:.1f} s", file=sys.stderr)
    return 0


def _info(args: argparse.Namespace) -> int:
    ds = load_dataset(args.path, verify=args.verify)
    summary = _summary(ds, args.path)
    summary["verified"] = bool(args.verify)
    _print(summary, args.json)
    return 0


def _drop_nonfinite(ds: Any) -> Any:
    """The dataset rule, said aloud: samples holding NaN/Inf are dropped and counted."""
    clean = ds.drop_nonfinite()
    if clean is not ds:
        print(f"dropped {len(ds) - len(clean)} of {len(ds)} samples holding NaN/Inf",
              file=sys.stderr)
    return clean


def _convert(args: argparse.Namespace) -> int:
    ds = _drop_nonfinite(load_dataset(args.path))
    save_dataset(ds, args.out)
    print(f"wrote {args.out}: {len(ds)} samples", file=sys.stderr)
    return 0


def _load_npy(path: Path, what: str) -> Any:
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError as exc:
        raise DatasetError(f"{path}: no such {what} file") from exc
    except (OSError, ValueError, EOFError) as exc:
        raise DatasetError(f"{path}: not a numpy .npy/.npz file ({exc})") from exc


def _import_arrays(args: argparse.Namespace) -> tuple[Any, Any, str]:
    """``(samples, labels or None, samples name)`` from the files the user named."""
    src = Path(args.path)
    loaded = _load_npy(src, "samples")
    labels = None
    if isinstance(loaded, np.lib.npyio.NpzFile):
        with loaded as npz:
            keys = list(npz.files)
            key = args.samples_key or ("samples" if "samples" in keys else
                                       keys[0] if len(keys) == 1 else None)
            if key is None or key not in keys:
                raise DatasetError(f"{src}: no samples array {key or 'samples'!r} "
                                   f"(it holds {keys}; choose one with --samples-key)")
            samples = npz[key]
            lab_key = args.labels if args.labels in keys else (
                "labels" if args.labels is None and "labels" in keys else None)
            if lab_key is not None and not args.unlabelled:
                labels = npz[lab_key]
        name = f"{src.name}:{key}"
    else:
        if args.samples_key:
            raise DatasetError("--samples-key names an array inside a .npz; "
                               f"{src.name} is a single .npy array")
        samples, name = loaded, src.name
    if labels is None and args.labels is not None:
        lab_path = Path(args.labels)
        if not lab_path.is_file():
            raise DatasetError(f"--labels {args.labels}: no such file (nor an array of {src.name})")
        labels = _load_npy(lab_path, "labels")
        if isinstance(labels, np.lib.npyio.NpzFile):
            raise DatasetError(f"--labels {args.labels}: give a .npy array, not a .npz")
        labels = np.asarray(labels)
    if labels is None and not args.unlabelled:
        raise DatasetError("no labels: give --labels FILE.npy (or a .npz key), "
                           "or --unlabelled for a corpus without labels")
    return samples, labels, name


def _class_names(args: argparse.Namespace) -> list[str] | None:
    if args.classes is not None:
        names = [c.strip() for c in args.classes.split(",")]
    elif args.classes_file is not None:
        try:
            text = Path(args.classes_file).read_text(encoding="utf-8")
        except OSError as exc:
            raise DatasetError(f"--classes-file {args.classes_file}: cannot read it "
                               f"({exc.strerror or exc})") from exc
        names = [ln.strip() for ln in text.splitlines() if ln.strip()]
    else:
        return None
    if not names or any(not c for c in names):
        raise DatasetError("class names must not be empty")
    return names


def _import(args: argparse.Namespace) -> int:
    out = Path(args.out)  # checked by the CLI before this runs (tactedge._cli_types)
    samples, labels, name = _import_arrays(args)
    ds = dataset_from_arrays(
        samples, labels, layout=args.layout, rate_hz=args.rate, adc_bits=args.adc_bits,
        rows=args.rows, cols=args.cols, class_names=_class_names(args),
        meta={"generator": "tactedge data import", "source": name,
              "source_shape": [int(d) for d in np.shape(samples)],
              "source_dtype": str(samples.dtype), "layout": args.layout.upper()},
    )
    ds = _drop_nonfinite(ds)
    save_dataset(ds, out)
    if args.json:
        _print(_summary(ds, str(out)), True)
    else:
        print(f"wrote {out}: {len(ds)} samples × {ds.length} steps, {ds.geometry.rows}×"
              f"{ds.geometry.cols} taxels, {ds.n_classes} classes", file=sys.stderr)
    return 0


def _split(args: argparse.Namespace) -> int:
    ds = load_dataset(args.path)
    sp = make_splits(ds.labels, args.split, args.seed, n_classes=ds.n_classes)
    text = json.dumps(sp.to_dict())
    if args.out:

        atomic_write_text(args.out, text)
    else:
        print(text)
    return 0


def _plot(args: argparse.Namespace) -> int:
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
    fig.savefig(args.out, dpi=100)
    plt.close(fig)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0
