"""Draw the time-based multi-block masks on one sweep: docs/img/masks.png (like the study's Fig. 1).

    python scripts/plot_masks.py [--out docs/img/masks.png] [--seed 0]

Top: one synthetic 4×4-taxel sweep (1000 steps × 16 taxels). Middle: the MAE mask
(75 % of time hidden in 3 blocks; every taxel of a span at once). Bottom: JEPA —
the context the sparse encoder sees, and the 4 target blocks on the encoded
sequence (10 positions of the prepool latent), removed from the context.
"""

from __future__ import annotations

import argparse

import numpy as np

from tactedge.data.synth import synthesize
from tactedge.errors import require
from tactedge.train.masks import MaskSettings, TimeBlockMasker, latent_cells


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/img/masks.png")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    mpl = require("matplotlib", "plot", "drawing the masks")
    mpl.use("Agg")  # type: ignore[attr-defined]
    import matplotlib.pyplot as plt

    ds = synthesize(materials=1, per_class=1, seed=args.seed)
    x = np.asarray(ds.windows()[0], dtype=np.float32).T  # [T, L]
    cells = latent_cells(x.shape[1], pools=(10, 10))
    masker = TimeBlockMasker(cells, MaskSettings())
    mae = masker.mae(1, args.seed, 1, 1)
    jepa = masker.jepa(1, args.seed, 1, 1)
    fig, axes = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True)
    kw = {"aspect": "auto", "interpolation": "nearest", "cmap": "viridis"}
    axes[0].imshow(x, **kw)
    axes[0].set_title("one sweep: 1000 steps × 16 taxels (8-bit digits)")
    axes[1].imshow(np.where(mae.visible[0], x, np.nan), **kw)
    axes[1].imshow(np.ones_like(x), aspect="auto", cmap="Greys", vmin=0, vmax=3,
                   alpha=np.where(mae.visible[0], 0.0, 1.0)[None].repeat(x.shape[0], 0))
    axes[1].set_title(f"MAE: {1 - mae.visible[0].mean():.0%} of time hidden in 3 blocks "
                      "(all taxels of a span)")
    axes[2].imshow(np.where(jepa.visible[0], x, np.nan), **kw)
    colours = ["tab:red", "tab:orange", "tab:pink", "tab:cyan"]
    span = x.shape[1] // masker.positions
    for j, target in enumerate(jepa.targets[0]):
        c = np.flatnonzero(target)
        inset = 0.25 * j  # overlapping targets stay visible side by side
        axes[2].add_patch(plt.Rectangle((c[0] * span - 0.5 + 8 * inset, -0.5 + inset),
                                        c.size * span - 16 * inset, x.shape[0] - 2 * inset,
                                        fill=False, edgecolor=colours[j % 4], linewidth=2))
    axes[2].set_title("JEPA: context (shown) and 4 target blocks on the 10 encoded positions "
                      "(outlined), removed from the context")
    for p in range(1, masker.positions):
        axes[2].axvline(p * span - 0.5, color="white", linewidth=0.5, alpha=0.6)
    for ax in axes:
        ax.set_ylabel("taxel")
    axes[2].set_xlabel("time step (750 Hz)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
