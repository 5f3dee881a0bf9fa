"""Draw three sample sweeps of different materials: docs/img/sample_sweeps.png.

    python scripts/plot_sample_sweeps.py [--out docs/img/sample_sweeps.png]
"""

from __future__ import annotations

import argparse

import numpy as np

from tactedge.data.materials import labelled_bank
from tactedge.data.synth import SweepStream, synthesize
from tactedge.errors import require


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/img/sample_sweeps.png")
    ap.add_argument("--materials", nargs=3, default=["denim", "aluminium", "foam"])
    args = ap.parse_args()
    mpl = require("matplotlib", "plot", "drawing the sample sweeps")
    mpl.use("Agg")  # type: ignore[attr-defined]
    import matplotlib.pyplot as plt

    names = [m.name for m in labelled_bank(36)]
    ds = synthesize(materials=36, per_class=1, seed=0)
    fig, axes = plt.subplots(3, 3, figsize=(14, 8.5), gridspec_kw={"width_ratios": [2.2, 1.4, 1]})
    rate = ds.geometry.rate_hz
    for row, name in enumerate(args.materials):
        k = names.index(name)
        stream = SweepStream(k, seed=1).read(int(3.2 * rate)).astype(float)
        t = np.arange(len(stream)) / rate
        ax = axes[row, 0]
        ax.plot(t, stream, lw=0.5)
        ax.set_ylabel(f"{name}\ndigits")
        ax.set_title("live stream: gap, contact, sliding, release (16 taxels)" if row == 0 else "")
        sample = ds.windows()[k].astype(float)
        ts = np.arange(sample.shape[0]) / rate
        ax = axes[row, 1]
        ax.plot(ts, sample, lw=0.4)
        ax.set_title("dataset sample: middle 1000 steps" if row == 0 else "")
        ax = axes[row, 2]
        seg = slice(400, 700)
        for j, taxel in enumerate((4, 5, 6, 7)):  # one row of taxels, along the sweep
            x = sample[seg, taxel] - sample[seg, taxel].mean()
            ax.plot(ts[seg], x + 12 * j, lw=0.7, label=f"taxel {taxel}")
        ax.set_title("one taxel row, along the sweep: the texture\narrives ~100 steps later at "
                     "the next taxel" if row == 0 else "", fontsize=9)
        ax.set_yticks([])
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle("tactedge synthetic skin: three materials of different families "
                 "(4×4 taxels, 750 Hz, 8-bit)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
