"""Sensor-level augmentation: training windows as another day of the skin would give them.

What a recording day changes on a tactile skin is the sensor, not the material:
every taxel's no-touch offset and gain move, the materials' hardness follows the
temperature, the hand presses a little harder or softer, slides a little faster,
and now and then a taxel reads nothing. A model that only ever saw the training
days reads those days' absolute levels (``docs/training.md``, "New-day accuracy").
Each training batch is therefore redrawn through a random sensor:

* ``offset``: per sample and taxel, ``N(0, offset)`` digits (at 8 bits) added to
  the no-touch level;
* ``gain``: per sample and taxel, the signal above the no-touch level times
  ``exp(N(0, gain))``;
* ``force``: per sample, one ``exp(N(0, force))`` on every taxel's signal (force
  bias and the materials' hardness scale the pressure together);
* ``speed``: per sample, time stretched by ``exp(U(-speed, speed))`` about the
  window's centre (linear interpolation, edges held);
* ``dropout``: each taxel of each sample, with probability ``dropout``, reads its
  no-touch level (a dead or disconnected taxel).

The augmentation works on normalized windows (what the training loop holds):
the normalizer is affine per taxel, so a change in digits is a known change in
normalized units, and the result is clipped exactly as the runtime's normalizer
clips (``±clip`` and the ADC's range). The no-touch level of each taxel is
estimated from the training windows (their ``BASE_QUANTILE`` quantile: the
taxels far from the contact patch read little more than the offset).

Every draw comes from ``numpy.random.default_rng([seed, 13, epoch, step])``, like
the masks (:mod:`tactedge.train.masks`): a step's augmentation is a pure function
of (seed, epoch, step), so a resumed run trains bit for bit as an unbroken one.
Evaluation (validation, test, export, the runtime) never augments.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from tactedge.errors import ConfigError

__all__ = ["AUGMENT_STREAM", "DAY_SCALE", "INGREDIENTS", "Augmentation", "SensorAugment",
           "augment_rng"]

AUGMENT_STREAM = 13
BASE_QUANTILE = 0.01
INGREDIENTS = ("offset", "gain", "force", "speed", "dropout")


@dataclass(frozen=True)
class Augmentation:
    """Strengths of each ingredient; 0 turns it off. Offsets are digits at 8 bits."""

    offset: float = 0.0
    gain: float = 0.0
    force: float = 0.0
    speed: float = 0.0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v >= 0):
                raise ConfigError(f"augmentation {f.name} must be a finite number >= 0, got {v!r}")
        if self.dropout >= 1:
            raise ConfigError(f"augmentation dropout must be < 1, got {self.dropout}")
        if self.speed >= 1:
            raise ConfigError(f"augmentation speed must be < 1 (log-stretch), got {self.speed}")

    @property
    def active(self) -> bool:
        return any(getattr(self, f.name) > 0 for f in fields(self))

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    def without(self, *names: str) -> Augmentation:
        unknown = sorted(set(names) - set(INGREDIENTS))
        if unknown:
            raise ConfigError(f"unknown augmentation ingredients {unknown}; known: "
                              f"{list(INGREDIENTS)}")
        return replace(self, **{n: 0.0 for n in names})

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> Augmentation:
        if not d:
            return cls()
        unknown = sorted(set(d) - set(INGREDIENTS))
        if unknown:
            raise ConfigError(f"unknown augmentation ingredients {unknown}; known: "
                              f"{list(INGREDIENTS)}")
        return cls(**{k: float(v) for k, v in d.items()})

    @classmethod
    def parse(cls, text: str) -> Augmentation:
        """``"day"`` (:data:`DAY_SCALE`), ``"none"``, or ``"offset=2.5,gain=0.04,..."``;
        ``"day,-speed"`` is the day scale without one ingredient."""
        out = cls()
        for part in (p.strip() for p in text.split(",") if p.strip()):
            if part == "day":
                out = DAY_SCALE
            elif part == "none":
                out = cls()
            elif part.startswith("-"):
                out = out.without(part[1:])
            elif "=" in part:
                k, _, v = part.partition("=")
                try:
                    value = float(v)
                except ValueError:
                    raise ConfigError(f"augmentation {k}: {v!r} is not a number") from None
                if k.strip() not in INGREDIENTS:
                    raise ConfigError(f"unknown augmentation ingredient {k.strip()!r}; known: "
                                      f"{list(INGREDIENTS)}")
                out = replace(out, **{k.strip(): value})
            else:
                raise ConfigError(f"cannot read augmentation {part!r}: use 'day', 'none', "
                                  "'-INGREDIENT' or INGREDIENT=VALUE "
                                  f"({', '.join(INGREDIENTS)})")
        return out


# Twice the scale of one recording day (docs/training.md, "Sensor augmentation"): offsets
# twice the day-to-day spread the synthetic skin documents (2.5 digits), gains and force at
# about twice theirs. A margin, not yet chosen on held-out days (scripts/augment_ablation.py).
DAY_SCALE = Augmentation(offset=5.0, gain=0.08, force=0.08, speed=0.05, dropout=0.01)


def augment_rng(seed: int, epoch: int, step: int) -> np.random.Generator:
    return np.random.default_rng([seed, AUGMENT_STREAM, epoch, step])


class SensorAugment:
    """Applies an :class:`Augmentation` to normalized batches ``[B, 1, L, T]``.

    ``offset``/``inv_scale``: the run's normalizer (per taxel); ``base``: each taxel's
    no-touch level in normalized units (:meth:`fit_base`); ``digits_per_8bit``: the
    ADC's ``adc_max / 255`` (an offset in 8-bit digits is that many raw units).
    """

    def __init__(self, aug: Augmentation, offset: npt.ArrayLike, inv_scale: npt.ArrayLike,
                 base: npt.ArrayLike, clip: float, adc_max: int | None = 255) -> None:
        self.aug = aug
        self.inv_scale = np.asarray(inv_scale, np.float32)
        self.base = np.asarray(base, np.float32)
        off = np.asarray(offset, np.float32)
        self.digits = np.float32((adc_max or 255) / 255.0)
        if adc_max is None:
            lo, hi = np.full_like(off, -clip), np.full_like(off, clip)
        else:  # the ADC's range, in normalized units, inside the normalizer's clip
            lo = np.maximum(-clip, -off * self.inv_scale)
            hi = np.minimum(clip, (adc_max - off) * self.inv_scale)
        self.lo, self.hi = lo.astype(np.float32), hi.astype(np.float32)

    @staticmethod
    def fit_base(x: npt.NDArray[np.float32], max_samples: int = 512) -> npt.NDArray[np.float32]:
        """Per-taxel no-touch level of normalized windows ``x [N, L, T]``."""
        if x.shape[0] == 0:
            raise ConfigError("no training windows to estimate the no-touch level from")
        step = max(1, x.shape[0] // max_samples)
        sub = x[::step].reshape(-1, x.shape[-1])
        return np.quantile(sub, BASE_QUANTILE, axis=0).astype(np.float32)

    def __call__(self, xb: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        a = self.aug
        if not a.active:
            return xb
        b, _, length, taxels = xb.shape
        dev = xb.device

        def t(v: npt.NDArray[Any]) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(v, np.float32)).to(dev)

        base = t(self.base).view(1, 1, 1, taxels)
        # Every draw is made whether or not its ingredient is on (zeros of it do nothing),
        # so turning one ingredient off leaves the others' draws unchanged: an ablation
        # changes one thing.
        gain = np.exp(rng.normal(0.0, 1.0, (b, taxels)) * a.gain)
        force = np.exp(rng.normal(0.0, 1.0, (b, 1)) * a.force)
        shift = rng.normal(0.0, 1.0, (b, taxels)) * a.offset * self.digits * self.inv_scale
        stretch = np.exp(rng.uniform(-1.0, 1.0, b) * a.speed)
        dead = rng.random((b, taxels)) < a.dropout
        x = xb
        if a.speed > 0:
            c = (length - 1) / 2.0
            pos = np.clip(c + (np.arange(length)[None, :] - c) * stretch[:, None], 0, length - 1)
            i0 = np.minimum(np.floor(pos).astype(np.int64), length - 2)
            fr = t(pos - i0).view(b, 1, length, 1)
            i0t = torch.from_numpy(i0).to(dev).view(b, 1, length, 1).expand(b, 1, length, taxels)
            x0 = torch.gather(x, 2, i0t)
            x1 = torch.gather(x, 2, i0t + 1)
            x = x0 + (x1 - x0) * fr
        scale = t(gain * force).view(b, 1, 1, taxels)
        x = base + (x - base) * scale
        if a.dropout > 0:
            x = torch.where(torch.from_numpy(dead).to(dev).view(b, 1, 1, taxels), base, x)
        x = x + t(shift).view(b, 1, 1, taxels)
        x = torch.maximum(torch.minimum(x, t(self.hi).view(1, 1, 1, taxels)),
                          t(self.lo).view(1, 1, 1, taxels))
        return x.contiguous(memory_format=_layout_of(xb))


def _layout_of(x: torch.Tensor) -> torch.memory_format:
    cl = x.is_contiguous(memory_format=torch.channels_last)
    if x.dim() == 4 and cl and not x.is_contiguous():
        return torch.channels_last
    return torch.contiguous_format
