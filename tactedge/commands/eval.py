"""``tactedge eval RUN_DIR|BUNDLE --data PATH``: scores on the fixed test set.

A RUN_DIR is scored with its torch checkpoint on the test indices recorded in
its ``split.json``; a BUNDLE (an ``.onnx`` file) through the robot's own
runtime, ``Classifier.load(path).predict(raw)``, on the test set named by its
provenance (the recorded test indices when present, else the split name and
seed redrawn with the same rule the training used). Both apply the same
non-finite-sample rule as training, so the same file gives the same test set.
A bundle needs no torch.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge._cli_types import InputPath, OutputFile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", metavar="RUN_DIR|BUNDLE", type=InputPath(dirs=True),
                        help="run directory or .onnx bundle")
    parser.add_argument("--data", required=True, metavar="PATH", type=InputPath(),
                        help="the dataset trained on")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.add_argument("--plot", metavar="PNG", type=OutputFile(),
                        help="write the normalized confusion matrix")
    parser.add_argument("--device", default="cpu", help="torch device for a RUN_DIR (default cpu)")


def _test_indices_from_provenance(prov: dict[str, Any], labels: npt.NDArray[np.int64],
                                  k: int) -> tuple[npt.NDArray[np.int64], str, int]:
    from tactedge.data.splits import make_splits
    from tactedge.errors import DatasetError

    split = prov.get("split")
    # The split's own seed when the bundle records it, else the training seed (the same
    # number for runs written by ``tactedge train``).
    seed = prov.get("split_seed")
    if seed is None:
        seed = prov.get("seed", 0)
    if isinstance(split, dict):
        if "test" in split:
            return np.asarray(split["test"], dtype=np.int64), str(split.get("name", "?")), int(
                split.get("seed", seed)
            )
        name, seed = split.get("name"), split.get("seed", seed)
    else:
        name = split
    if not isinstance(name, str) or not isinstance(seed, int):
        raise DatasetError(f"the bundle's provenance names no usable split: {split!r}")
    splits = make_splits(labels, name, seed, n_classes=k)
    return splits.test, name, seed


def _eval_run(run_dir: Path, args: argparse.Namespace) -> dict[str, Any]:
    from tactedge.data import load_dataset
    from tactedge.data.prepare import check_matches, normalize, supervised_labels
    from tactedge.evaluate import classification_report
    from tactedge.preprocess import Normalizer
    from tactedge.train.evaluate import predict_logits
    from tactedge.train.run import load_run

    model, config, splits = load_run(run_dir)
    ds = load_dataset(args.data)
    check_matches(ds, config)
    splits.check_fits(ds.samples.shape[0])
    labels, _ = supervised_labels(ds)
    test = splits.test
    norm = Normalizer.from_dict(config["normalization"])
    x = normalize(norm, ds, test)
    model.to(args.device)
    logits = predict_logits(model, x, args.device)
    report = classification_report(labels[test], logits.argmax(1), ds.class_names)
    return {"target": str(run_dir), "kind": "run", "method": config["method"],
            "split": splits.name, "seed": splits.seed, **report}


def _eval_bundle(path: Path, args: argparse.Namespace) -> dict[str, Any]:
    from tactedge.data import load_dataset
    from tactedge.data.prepare import check_matches, supervised_labels
    from tactedge.errors import GeometryMismatchError
    from tactedge.evaluate import classification_report
    from tactedge.runtime.classifier import Classifier

    clf = Classifier.load(path)
    meta = clf.metadata
    ds = load_dataset(args.data)
    config = {
        "geometry": meta.geometry.to_dict(),
        "window": meta.window.to_dict(),
        "class_names": list(meta.class_names),
    }
    check_matches(ds, config)
    labels, _ = supervised_labels(ds)
    test, name, seed = _test_indices_from_provenance(meta.provenance, labels, len(ds.class_names))
    if test.size and test.max() >= ds.samples.shape[0]:
        raise GeometryMismatchError(f"the bundle's test set indexes sample {test.max()} of "
                                    f"only {ds.samples.shape[0]}: another dataset?")
    n, length = ds.samples.shape[:2]
    raw = ds.samples.reshape(n, length, ds.geometry.taxels)
    preds: list[npt.NDArray[np.int64]] = []
    for i in range(0, test.size, 128):
        logits, _ = clf.predict(np.ascontiguousarray(raw[test[i : i + 128]]))
        preds.append(np.asarray(logits).argmax(1))
    pred = np.concatenate(preds) if preds else np.zeros(0, dtype=np.int64)
    report = classification_report(labels[test], pred, ds.class_names)
    return {"target": str(path), "kind": "bundle", "precision": meta.precision,
            "method": meta.provenance.get("method"), "split": name, "seed": seed, **report}


def _table(result: dict[str, Any]) -> str:
    lines = [
        f"{result['target']} ({result['kind']}, {result.get('method')}): split "
        f"{result['split']}, seed {result['seed']}",
        f"test accuracy {result['accuracy']:.1%} on {result['n']} samples",
        "per-class accuracy:",
    ]
    items = list(result["per_class_accuracy"].items())
    width = max((len(name) for name, _ in items), default=4)
    for name, acc in items:
        lines.append(f"  {name:<{width}}  " + ("   n/a" if acc is None else f"{acc:6.1%}"))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from tactedge.errors import ConfigError

    target = Path(args.target)
    if target.is_dir():
        result = _eval_run(target, args)
    elif target.is_file():
        result = _eval_bundle(target, args)
    else:
        raise ConfigError(f"{target}: neither a run directory nor a bundle file")
    if args.plot:
        from tactedge.evaluate import plot_confusion

        plot_confusion(result, list(result["per_class_accuracy"]), Path(args.plot),
                       title=f"{result.get('method')} {result['split']}: "
                       f"{result['accuracy']:.1%} (n = {result['n']})")
        result["plot"] = args.plot
    print(json.dumps(result, indent=2) if args.json else _table(result))
    return 0
