"""``tactedge eval RUN_DIR|BUNDLE --data PATH``: scores on the fixed test set, or on another file.

What is scored depends on whether ``--data`` is the file the model was trained on
(the bundle's ``provenance.dataset_sha256``, a run's ``data.sha256``; a run written
before digests were recorded falls back to the path):

* the same file: its test set — a RUN_DIR's ``split.json`` indices; a BUNDLE's
  recorded test indices, else its split name and seed redrawn with the same rule the
  training used (a ``held-out:KEY`` split is redrawn by whole groups). Its kind is
  the split's: ``new-day`` for held-out days or sessions, ``same-day`` for the
  study's splits, which share the training days;
* another file: every labelled sample of it (``cross-recording``) — a split drawn on
  one file means nothing on another, so none is redrawn there.

``--scope test`` insists on the test set (and refuses another file), ``--scope all``
scores the whole file either way. A RUN_DIR is scored with its torch checkpoint; a
BUNDLE through the robot's own runtime, ``Classifier.load(path).predict(raw)`` (no
torch). Both apply training's non-finite-sample rule. A dataset whose classes differ
from the model's is refused with the difference named.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge._cli_types import InputPath, OutputFile
from tactedge.data import load_dataset
from tactedge.data.prepare import check_matches, normalize, supervised_labels
from tactedge.data.splits import split_kind, test_indices_from_provenance
from tactedge.errors import ConfigError, GeometryMismatchError
from tactedge.preprocess import Normalizer
from tactedge.runtime.classifier import Classifier
from tactedge.runtime.integrity import file_sha256
from tactedge.runtime.scoring import classification_report, plot_confusion


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", metavar="RUN_DIR|BUNDLE", type=InputPath(dirs=True),
                        help="run directory or .onnx bundle")
    parser.add_argument("--data", required=True, metavar="PATH", type=InputPath(),
                        help="the dataset trained on, or another recording (scored whole)")
    parser.add_argument(
        "--scope", choices=["auto", "test", "all"], default="auto",
        help="auto (default): the test set when --data is the training file, else the whole "
             "file; test: the test set only (refuses another file); all: every labelled sample",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.add_argument("--plot", metavar="PNG", type=OutputFile(),
                        help="write the normalized confusion matrix")
    parser.add_argument("--device", default="cpu", help="torch device for a RUN_DIR (default cpu)")


def _scope(asked: str, trained_on: str | None, data: Path, same: bool | None) -> dict[str, Any]:
    """``{"scope": "test" | "all", "same_file", "note"}`` for ``--scope asked``."""
    if asked == "test" and not same:
        why = ("is another file than" if same is False
               else "cannot be matched (no digest recorded) with")
        raise ConfigError(f"--scope test: {data.name} {why} the training file {trained_on!r}; "
                          "its test split means nothing on another file (--scope all scores "
                          "the whole file)")
    scope = "test" if asked == "test" or (asked == "auto" and same) else "all"
    note = None
    if same is None:
        note = "the model records no digest of its training file: scored as another recording"
    elif scope == "all" and same:
        note = "the whole training file, training samples included (--scope all)"
    return {"scope": scope, "same_file": same, "note": note}


def _score_indices(scope: dict[str, Any], labels: npt.NDArray[np.int64],
                   test: npt.NDArray[np.int64] | None) -> npt.NDArray[np.int64]:
    if scope["scope"] == "test":
        assert test is not None
        return test
    return np.flatnonzero(labels >= 0).astype(np.int64)


def _what(scope: dict[str, Any], split: str, data: Path) -> dict[str, Any]:
    """The result's description of what was scored, its kind first."""
    if scope["scope"] == "test":
        kind = split_kind(split)
        scored = (f"the test set of split {split} of the training file"
                  + (" (the test shares the training days)" if kind == "same-day" else ""))
    else:
        kind = "cross-recording" if not scope["same_file"] else "training-file"
        scored = f"every labelled sample of {data.name}"
    return {"test_kind": kind, "scored": scored, "same_file": scope["same_file"],
            **({"note": scope["note"]} if scope["note"] else {})}


def _eval_run(run_dir: Path, args: argparse.Namespace) -> dict[str, Any]:
    # why: a run directory holds a torch checkpoint; scoring a bundle needs no torch
    from tactedge.train.evaluate import predict_logits
    from tactedge.train.run import load_run

    model, config, splits = load_run(run_dir)
    data = Path(args.data)
    ds = load_dataset(data)
    check_matches(ds, config)
    trained = config.get("data") or {}
    if trained.get("sha256"):
        same: bool | None = file_sha256(data) == trained["sha256"]
    elif trained.get("path"):
        same = Path(trained["path"]).resolve() == data.resolve()
    else:
        same = None
    scope = _scope(args.scope, Path(str(trained.get("path", "?"))).name, data, same)
    labels, _ = supervised_labels(ds)
    if scope["scope"] == "test":
        splits.check_fits(ds.samples.shape[0])
    test = _score_indices(scope, labels, splits.test)
    norm = Normalizer.from_dict(config["normalization"])
    x = normalize(norm, ds, test)
    model.to(args.device)
    logits = predict_logits(model, x, args.device)
    report = classification_report(labels[test], logits.argmax(1), ds.class_names)
    return {"target": str(run_dir), "kind": "run", "method": config["method"],
            "split": splits.name, "seed": splits.seed, **_what(scope, splits.name, data),
            **report}


def _eval_bundle(path: Path, args: argparse.Namespace) -> dict[str, Any]:
    clf = Classifier.load(path)
    meta = clf.metadata
    data = Path(args.data)
    ds = load_dataset(data)
    config = {
        "geometry": meta.geometry.to_dict(),
        "window": meta.window.to_dict(),
        "class_names": list(meta.class_names),
    }
    check_matches(ds, config)
    labels, _ = supervised_labels(ds)
    prov = meta.provenance
    digest = prov.get("dataset_sha256")
    same = None if not isinstance(digest, str) else file_sha256(data) == digest
    scope = _scope(args.scope, prov.get("dataset"), data, same)
    name, seed = str(prov.get("split", "?")), prov.get("split_seed", prov.get("seed"))
    test = None
    if scope["scope"] == "test":
        test, name, seed = test_indices_from_provenance(prov, labels, len(ds.class_names),
                                                        ds.provenance)
        if test.size and test.max() >= ds.samples.shape[0]:
            raise GeometryMismatchError(f"the bundle's test set indexes sample {test.max()} of "
                                        f"only {ds.samples.shape[0]}: another dataset?")
    test = _score_indices(scope, labels, test)
    n, length = ds.samples.shape[:2]
    raw = ds.samples.reshape(n, length, ds.geometry.taxels)
    preds: list[npt.NDArray[np.int64]] = []
    for i in range(0, test.size, 128):
        logits, _ = clf.predict(np.ascontiguousarray(raw[test[i : i + 128]]))
        preds.append(np.asarray(logits).argmax(1))
    pred = np.concatenate(preds) if preds else np.zeros(0, dtype=np.int64)
    report = classification_report(labels[test], pred, ds.class_names)
    return {"target": str(path), "kind": "bundle", "precision": meta.precision,
            "method": prov.get("method"), "split": name, "seed": seed,
            **_what(scope, name, data), **report}


def _table(result: dict[str, Any]) -> str:
    lines = [
        f"{result['target']} ({result['kind']}, {result.get('method')}): trained with split "
        f"{result['split']}, seed {result['seed']}",
        f"{result['test_kind']} accuracy {result['accuracy']:.1%} on {result['n']} samples: "
        f"{result['scored']}",
        *([f"note: {result['note']}"] if result.get("note") else []),
        "per-class accuracy:",
    ]
    items = list(result["per_class_accuracy"].items())
    width = max((len(name) for name, _ in items), default=4)
    for name, acc in items:
        lines.append(f"  {name:<{width}}  " + ("   n/a" if acc is None else f"{acc:6.1%}"))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    target = Path(args.target)
    if target.is_dir():
        result = _eval_run(target, args)
    elif target.is_file():
        result = _eval_bundle(target, args)
    else:
        raise ConfigError(f"{target}: neither a run directory nor a bundle file")
    if args.plot:
        plot_confusion(result, list(result["per_class_accuracy"]), Path(args.plot),
                       title=f"{result.get('method')} {result['split']}: "
                       f"{result['accuracy']:.1%} (n = {result['n']})")
        result["plot"] = args.plot
    print(json.dumps(result, indent=2) if args.json else _table(result))
    return 0
