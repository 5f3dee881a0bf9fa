"""Classify every sample of a recorded dataset with a bundle and print the accuracy.

    python examples/classify_dataset.py DATASET [--model BUNDLE]

DATASET is a tactedge dataset file (``tactedge record`` / ``tactedge data synth``) or
a TactMat ``.h5``. Samples must have the bundle's window length; no torch needed.
"""

from __future__ import annotations

import argparse

import numpy as np

import tactedge as te


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset")
    parser.add_argument("--model", default=None, help="bundle (.onnx); default: the shipped one")
    parser.add_argument("--batch", type=int, default=64, help="windows per inference call")
    args = parser.parse_args()

    clf = te.Classifier.load(args.model or te.default_model_path())
    ds = te.load_dataset(args.dataset)
    clf.check_geometry(ds.geometry)  # same grid, rate and ADC as the model was trained on
    windows = ds.windows()  # [N, L, T] raw units, possibly a memmap: read batch by batch
    predicted = np.empty(len(windows), np.int64)
    for i in range(0, len(windows), args.batch):
        logits, _embedding = clf.predict(windows[i : i + args.batch])
        predicted[i : i + args.batch] = logits.argmax(axis=1)

    # Compare by name: the dataset's class order need not be the model's.
    labelled = ds.labels >= 0
    truth = np.array([ds.class_names[k] for k in ds.labels[labelled]])
    names = np.array(clf.class_names)[predicted[labelled]]
    if truth.size:
        print(f"accuracy {np.mean(truth == names):.3f} on {truth.size} labelled samples")
    names_out, counts = np.unique(np.array(clf.class_names)[predicted], return_counts=True)
    for name, count in zip(names_out, counts, strict=True):
        print(f"  {name:<16} {count}")


if __name__ == "__main__":
    main()
