"""Time-based multi-block masks, made by the data pipeline (never inside a model).

The study's masking (Fig. 1): a mask hides *time spans*, every taxel of a span
at once — never taxel columns (the mistake a public CNN-JEPA re-implementation
on TactMat made). Two resolutions matter:

* the **input** time axis, ``L`` steps (1000 on TactMat), where the MAE hides
  the window and where the sparse context encoder applies its mask;
* the **encoded** sequence, ``t`` positions (10 for the ``prepool`` latent on
  1000-step windows, 16 for the ``reshape`` latent), where JEPA's targets live
  and where MAE's learnable token replaces hidden positions. ``cells[s]`` maps
  input step ``s`` to its encoded position; a position counts as visible if any
  step under it is visible — the rule max-pooling the mask through the encoder
  gives, so the masker and the sparse encoder agree by construction.

Blocks are placed on a grid of ``G`` equal cells over the input (default: 10 per
encoded position, at most ``L``). A mask with ratio ``r`` hides exactly
``round(r·G)`` cells in exactly ``N`` separate blocks (random block lengths and
gaps, drawn as compositions of the counts), so the ratio asked for is the ratio
obtained — unlike rejection sampling (I-JEPA's ``MaskCollator``) whose ratio
and block count drift.

* MAE: :meth:`TimeBlockMasker.mae` — ``visible`` hides ``ratio`` (0.75–0.80 in
  the study's text, 0.70 in its Table I) of the input in ``N`` blocks.
* JEPA: :meth:`TimeBlockMasker.jepa` — ``L`` target blocks, each covering a
  fraction in ``target_scale`` (0.15–0.20) of the encoded sequence, drawn
  independently (they may overlap, as in I-JEPA); the context is sampled like
  the MAE mask (``context_ratio`` hidden, 0.60 in Table I) and every context step
  under a target position is removed, so nothing is predicted from itself.

Every draw comes from ``numpy.random.default_rng([seed, 11, epoch, step])``: the
masks of a step are a pure function of (seed, epoch, step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError

__all__ = ["MaskSet", "MaskSettings", "TimeBlockMasker", "latent_cells", "mask_rng"]

B1 = npt.NDArray[np.bool_]
I64 = npt.NDArray[np.int64]
MASK_STREAM = 11
MAX_TRIES = 100  # context draws per sample before the settings are declared unworkable


def mask_rng(seed: int, epoch: int, step: int) -> np.random.Generator:
    return np.random.default_rng([seed, MASK_STREAM, epoch, step])


def latent_cells(length: int, pools: tuple[int, ...] | None = None,
                 positions: int | None = None) -> I64:
    """``int64 [L]``: the encoded position of every input step.

    ``pools``: the time pools in front of the latent (ceil-mode, as TacNet-II's):
    step ``s`` lands in ``s // prod(pools)``. ``positions``: a latent with no real
    time axis (the study's channel-to-time reshape) is taken to spread evenly
    over the window: ``s * positions // L``.
    """
    steps = np.arange(length, dtype=np.int64)
    if (pools is None) == (positions is None):
        raise ConfigError("latent_cells needs exactly one of pools or positions")
    if pools is not None:
        return steps // int(np.prod(np.asarray(pools, dtype=np.int64)))
    assert positions is not None
    if not 1 <= positions <= length:
        raise ConfigError(f"{positions} encoded positions cannot map onto {length} steps")
    return steps * positions // length


@dataclass(frozen=True)
class MaskSettings:
    """The knobs of the study's masking (defaults: its text and Table I)."""

    mae_ratio: float = 0.75  # share of the input the MAE hides; Table I: 0.70
    context_ratio: float = 0.60  # share of the input JEPA's context hides (Table I)
    blocks: int = 3  # N: blocks per MAE / context mask (the study does not say; 3)
    targets: int = 4  # L: JEPA target blocks (I-JEPA's default)
    target_scale: tuple[float, float] = (0.15, 0.20)  # of the encoded sequence, per block
    grid: int | None = None  # cells blocks snap to; None: 10 per encoded position, <= L

    def to_dict(self) -> dict[str, object]:
        return {"mae_ratio": self.mae_ratio, "context_ratio": self.context_ratio,
                "blocks": self.blocks, "targets": self.targets,
                "target_scale": list(self.target_scale), "grid": self.grid}


@dataclass(frozen=True)
class MaskSet:
    """One batch's masks (True = visible for ``visible``/``visible_latent``, True = target).

    ``visible: [B, L]`` input steps the encoder sees; ``visible_latent: [B, t]``
    encoded positions with any visible step; ``targets: [B, n, t]`` JEPA's target
    blocks (``n == 0`` for an MAE mask).
    """

    visible: B1
    visible_latent: B1
    targets: B1


class TimeBlockMasker:
    """Draws :class:`MaskSet` batches for windows of ``len(cells)`` steps; see the module doc."""

    def __init__(self, cells: I64, settings: MaskSettings | None = None) -> None:
        self.cells = np.asarray(cells, dtype=np.int64)
        self.settings = s = settings or MaskSettings()
        self.length = int(self.cells.size)
        if self.length < 1 or (np.diff(self.cells) < 0).any() or self.cells[0] != 0:
            raise ConfigError("cells must map steps 0..L-1 monotonically onto positions from 0")
        self.positions = int(self.cells[-1]) + 1
        grid = s.grid if s.grid is not None else min(self.length, 10 * self.positions)
        if not 1 <= grid <= self.length:
            raise ConfigError(f"mask grid {grid} must lie in 1..{self.length} (the window)")
        self.grid = grid
        self.edges = (np.arange(grid + 1, dtype=np.int64) * self.length) // grid
        for name, ratio in (("MAE mask ratio", s.mae_ratio),
                            ("JEPA context mask ratio", s.context_ratio)):
            self._check_ratio(name, ratio)
        lo, hi = s.target_scale
        if not 0.0 < lo <= hi < 1.0:
            raise ConfigError(f"target scale {s.target_scale} must satisfy 0 < lo <= hi < 1")
        if s.targets < 1:
            raise ConfigError(f"need at least one target block, got {s.targets}")
        self.target_len = (max(1, round(lo * self.positions)), max(1, round(hi * self.positions)))
        if s.targets * self.target_len[1] >= self.positions:
            raise ConfigError(
                f"{s.targets} target blocks of up to {self.target_len[1]} positions "
                f"({hi:.0%} of {self.positions}) do not fit the encoded sequence of "
                f"{self.positions} positions with room left for a context: use fewer or "
                "smaller target blocks, or a latent with more positions"
            )

    def _check_ratio(self, name: str, ratio: float) -> None:
        if not (math.isfinite(ratio) and 0.0 < ratio < 1.0):
            raise ConfigError(f"{name} {ratio} must lie strictly between 0 and 1")
        hidden = round(ratio * self.grid)
        n = self.settings.blocks
        if n < 1:
            raise ConfigError(f"need at least one mask block, got {n}")
        if not (n <= hidden and n - 1 <= self.grid - hidden and hidden < self.grid):
            raise ConfigError(
                f"{name} {ratio} hides {hidden} of {self.grid} grid cells: that cannot be "
                f"{n} separate blocks with something left visible"
            )

    # -- drawing ---------------------------------------------------------------------
    def _blocks(self, rng: np.random.Generator, ratio: float) -> B1:
        """``bool [G]`` grid mask, True = hidden: exactly round(ratio·G) cells in N blocks."""
        g, n = self.grid, self.settings.blocks
        hidden = round(ratio * g)
        # Block lengths: a random composition of `hidden` into n positive parts.
        cuts = np.sort(rng.choice(np.arange(1, hidden), size=n - 1, replace=False)) \
            if n > 1 else np.zeros(0, dtype=np.int64)
        lengths = np.diff(np.concatenate([[0], cuts, [hidden]]))
        # Gaps: n + 1 parts of the visible cells, the n - 1 inner ones at least 1 wide.
        spare = g - hidden - (n - 1)
        bars = np.sort(rng.choice(spare + n, size=n, replace=False))
        gaps = np.diff(np.concatenate([[-1], bars, [spare + n]])) - 1
        gaps[1:-1] += 1
        out = np.zeros(g, dtype=bool)
        pos = 0
        for i in range(n):
            pos += int(gaps[i])
            out[pos : pos + int(lengths[i])] = True
            pos += int(lengths[i])
        return out

    def _to_steps(self, grid_mask: B1) -> B1:
        return np.repeat(grid_mask, np.diff(self.edges))

    def _latent_any(self, visible: B1) -> B1:
        out = np.zeros(self.positions, dtype=bool)
        np.logical_or.at(out, self.cells, visible)
        return out

    def mae(self, batch: int, seed: int, epoch: int, step: int) -> MaskSet:
        rng = mask_rng(seed, epoch, step)
        vis = np.stack([~self._to_steps(self._blocks(rng, self.settings.mae_ratio))
                        for _ in range(batch)]) if batch else np.zeros((0, self.length), bool)
        lat = np.stack([self._latent_any(v) for v in vis]) if batch else \
            np.zeros((0, self.positions), bool)
        return MaskSet(vis, lat, np.zeros((batch, 0, self.positions), dtype=bool))

    def jepa(self, batch: int, seed: int, epoch: int, step: int) -> MaskSet:
        rng = mask_rng(seed, epoch, step)
        s, t = self.settings, self.positions
        vis = np.zeros((batch, self.length), dtype=bool)
        lat = np.zeros((batch, t), dtype=bool)
        tgt = np.zeros((batch, s.targets, t), dtype=bool)
        lo, hi = self.target_len
        for b in range(batch):
            for j in range(s.targets):
                k = int(rng.integers(lo, hi + 1))
                start = int(rng.integers(0, t - k + 1))
                tgt[b, j, start : start + k] = True
            covered = tgt[b].any(axis=0)
            for _ in range(MAX_TRIES):
                v = ~self._to_steps(self._blocks(rng, s.context_ratio))
                v &= ~covered[self.cells]  # no context step under a target position
                if v.any():
                    break
            else:
                raise ConfigError(
                    f"no context left after {MAX_TRIES} draws: context ratio "
                    f"{s.context_ratio} with {s.targets} targets of up to {hi} positions"
                )
            vis[b], lat[b] = v, self._latent_any(v)
        return MaskSet(vis, lat, tgt)
