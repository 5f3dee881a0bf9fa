"""The synthetic skin's materials: families of similar surfaces, each a few physical numbers.

A material is described by what a sliding tactile skin can feel (see
``docs/synthetic-skin.md``): hardness (static pressure level, contact area,
rise time, damping), friction (stick-slip, pressure tilt), a texture spectrum
(a periodic component at a spatial period plus broadband roughness with a
spectral slope, and how coherent it is across the sweep) and viscoelastic
creep. Members of one family share a centre and differ by a small,
seeded deviation, so they are genuinely confusable.

The bank is fixed (``WORLD_SEED``): every seed of ``synthesize`` and every
``SweepStream`` see the same 36 materials; the seed only changes the sweeps.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError

__all__ = ["FAMILIES", "WORLD_MATERIALS", "Material", "check_world_material", "labelled_bank",
           "unlabelled_bank"]

WORLD_SEED = 0x7AC7ED6E


@dataclass(frozen=True)
class Material:
    name: str
    family: str
    hardness: float  # 0 soft .. 1 hard
    friction: float  # Coulomb coefficient, drives stick-slip
    period_mm: float  # dominant spatial period of the texture
    periodic: float  # amplitude of the periodic component (digits at 1 N, 3 cm/s)
    rough: float  # amplitude of the broadband roughness (digits)
    slope: float  # spectral slope of the roughness, P(k) ~ k^-slope
    bandwidth: float  # relative width of the periodic peak (0 = pure tone)
    coherence: float  # 0..1, how alike the texture is across the sweep direction
    creep: float  # fractional pressure rise during sliding (viscoelasticity)
    damping_hz: float  # vibration low-pass of the material

    def vector(self) -> npt.NDArray[np.float64]:
        return np.array([getattr(self, f.name) for f in fields(self)[2:]], np.float64)


# family -> (member names, centre); centres are typical values, not measurements.
FAMILIES: dict[str, tuple[tuple[str, ...], Material]] = {}


def _family(name: str, members: tuple[str, ...], *values: float) -> None:
    FAMILIES[name] = (members, Material(name, name, *values))


_MEMBERS = {
    "woven": ("cotton", "linen", "denim", "canvas"),
    "pile": ("felt", "fleece", "velvet", "towel"),
    "paper": ("paper", "cardboard", "newspaper", "kraft"),
    "wood": ("pine", "oak", "plywood", "cork"),
    "plastic": ("acrylic", "pvc", "polystyrene", "bubble-wrap"),
    "metal": ("aluminium", "steel", "brushed-steel", "mesh"),
    "elastomer": ("foam", "sponge", "rubber-mat", "silicone"),
    "leather": ("leather", "suede", "faux-leather", "vinyl"),
    "coarse": ("sandpaper", "carpet", "doormat", "corduroy"),
}
#                E    mu   per  perA rough slope  bw  coh creep damp
_CENTRES = {
    "woven": (.30, .60, 0.8, 4.0, 2.0, 1.0, .15, .7, .15, 250),
    "pile": (.15, .70, 2.0, 1.5, 3.0, 1.5, .40, .3, .25, 120),
    "paper": (.60, .40, 0.3, 1.0, 2.5, 0.8, .50, .2, .05, 300),
    "wood": (.85, .45, 1.2, 3.0, 2.0, 1.2, .30, .9, .02, 350),
    "plastic": (.90, .30, 3.0, 0.8, 0.8, 1.6, .50, .5, .03, 350),
    "metal": (1.0, .25, 0.5, 1.5, 1.0, 1.0, .20, .8, .00, 400),
    "elastomer": (.10, .95, 1.5, 0.5, 1.5, 1.8, .50, .3, .35, 80),
    "leather": (.45, .75, 0.6, 0.8, 2.2, 1.3, .40, .3, .12, 200),
    "coarse": (.70, .80, 1.8, 6.0, 5.0, 0.6, .20, .6, .05, 300),
}
for _name, _values in _CENTRES.items():
    _family(_name, _MEMBERS[_name], *_values)

# The named materials of the labelled world: what sim:// can simulate (0..35).
WORLD_MATERIALS = sum(len(members) for members in _MEMBERS.values())

# How far a member strays from its family centre, per parameter: (kind, scale);
# "log" multiplies by exp(N(0, s)), "lin" adds N(0, s) and clips to the valid range.
_SPREAD: dict[str, tuple[str, float]] = {
    "hardness": ("lin", 0.06), "friction": ("lin", 0.06), "period_mm": ("log", 0.18),
    "periodic": ("log", 0.30), "rough": ("log", 0.25), "slope": ("lin", 0.15),
    "bandwidth": ("log", 0.25), "coherence": ("lin", 0.10), "creep": ("lin", 0.04),
    "damping_hz": ("log", 0.15),
}
_RANGE: dict[str, tuple[float, float]] = {
    "hardness": (0.02, 1.0), "friction": (0.05, 1.2), "slope": (0.2, 2.5),
    "coherence": (0.0, 1.0), "creep": (0.0, 0.6), "bandwidth": (0.03, 1.0),
}


def _member(centre: Material, name: str, rng: np.random.Generator, scale: float) -> Material:
    changes: dict[str, Any] = {}
    for f, (kind, s) in _SPREAD.items():
        v = float(getattr(centre, f))
        z = float(rng.normal()) * s * scale
        v = v * float(np.exp(z)) if kind == "log" else v + z
        lo, hi = _RANGE.get(f, (-np.inf, np.inf))
        changes[f] = float(np.clip(v, lo, hi))
    return replace(centre, name=name, **changes)


def labelled_bank(n: int, spread: float = 0.8) -> list[Material]:
    """The first ``n`` materials of the labelled world (36 named ones, then numbered)."""
    rng = np.random.default_rng([WORLD_SEED, 1])
    out: list[Material] = []
    fams = list(FAMILIES.items())
    for _fam, (members, centre) in fams:
        for m in members:
            out.append(_member(centre, m, rng, spread))
    i = 0
    while len(out) < n:
        _fam, (_members, centre) = fams[i % len(fams)]
        out.append(_member(centre, f"material-{len(out) + 1:02d}", rng, spread))
        i += 1
    return out[:n]


def check_world_material(index: int) -> Material:
    """The labelled world's material ``index``, or a ``ConfigError`` that gives the range.

    A live skin (``sim://?material=``) sweeps one of the ``WORLD_MATERIALS`` named
    materials; ``labelled_bank(n)`` with ``n`` beyond them invents numbered ones for
    bigger synthetic datasets, which a ``sim://`` index never reaches.
    """

    bank = labelled_bank(WORLD_MATERIALS)
    if not 0 <= index < WORLD_MATERIALS:
        raise ConfigError(
            f"material {index} is not one of the simulated world's {WORLD_MATERIALS} materials: "
            f"give 0..{WORLD_MATERIALS - 1} (0 {bank[0].name}, 1 {bank[1].name}, ..., "
            f"{WORLD_MATERIALS - 1} {bank[-1].name}; docs/synthetic-skin.md lists them)")
    return bank[index]


def unlabelled_bank(n: int = 62) -> list[Material]:
    """Other materials for the unlabelled corpus: same families, other members, wider spread."""
    rng = np.random.default_rng([WORLD_SEED, 2])
    fams = list(FAMILIES.values())
    return [_member(fams[i % len(fams)][1], f"other-{i:02d}", rng, 1.6) for i in range(n)]
