"""The synthetic skin: physics-inspired sweeps over the materials of ``materials.py``.

One sweep (``docs/synthetic-skin.md`` has the full model and its calibration):

* kinematics — contact onset (rise time set by hardness), a sliding phase at
  3 cm/s ±20 % with a slow speed wobble, 1 N ±20 % normal force, release;
  the sample is the middle two thirds (1000 of 1500 steps at 750 Hz);
* texture — a 2-D random surface with the material's spectrum, read by each
  taxel at its own position as the finger slides, so the same texture reaches
  the next taxel along the sweep ``pitch / speed`` later (4 mm / 3 cm/s ≈ 100
  steps); speed turns the spatial spectrum into a vibration spectrum;
* hardness — static pressure level, contact area and rise time; friction —
  stick-slip events and a leading-edge pressure tilt; creep;
* the sensor — per-taxel gain and offset spread of one fixed skin, day-to-day
  offset and gain changes, slow drift, white noise, mains hum, a soft
  compression, 8-bit quantization and saturation at the ADC's maximum.

Everything is vectorized over sweeps and deterministic per seed. This module
draws the campaigns (materials, days, sweep parameters) and streams;
:mod:`tactedge.data.physics` renders a batch of sweeps to digits.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from tactedge.data.format import Dataset
from tactedge.data.materials import (
    WORLD_MATERIALS,
    Material,
    check_world_material,
    labelled_bank,
    unlabelled_bank,
)
from tactedge.data.physics import FORCE_N, PITCH_MM, SPEED_MM_S
from tactedge.data.physics import Skin as _Skin
from tactedge.data.physics import render as _render
from tactedge.errors import ConfigError
from tactedge.geometry import SensorGeometry

__all__ = ["DAY_CHANGES", "NEW_MATERIALS", "N_DAYS", "SYNTH_VERSION", "SweepStream",
           "at_reference", "campaign_of", "no_contact_level", "no_contact_levels",
           "skin_gain_offset", "synthesize"]

# Bump whenever the generated data change; recorded in every dataset's meta.
SYNTH_VERSION = 2

SWEEP_S = 2.0
_CHUNK = 48  # sweeps rendered at once (bounds memory; results do not depend on it)
N_DAYS = 4  # recording days of a corpus (TactMat's plan), unless asked for more
# What a recording day changes: per-taxel offsets and gains, the materials' hardness
# (temperature) and the force bias.
DAY_CHANGES = ("offset", "gain", "hardness", "force")
_SESSION = 10  # TactMat: the material was changed every 10 sweeps
# Numbered materials past the world's named ones a live skin may sweep (sim://).
NEW_MATERIALS = 64


def skin_gain_offset(taxels: int, skin: int = 0
                     ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(gain [T], offset [T] in digits at 8 bits)`` of synthetic skin ``skin``: the truth
    a drift refit is measured against (each day adds its own changes on top)."""
    if not (isinstance(skin, int) and skin >= 0):
        raise ConfigError(f"skin must be a non-negative integer, got {skin!r}")
    s = _Skin.make(taxels, skin)
    return s.gain.copy(), s.offset.copy()


def _days(rng: np.random.Generator, n: int, taxels: int) -> dict[str, npt.NDArray[np.float64]]:
    """Day-to-day changes: offsets, gains, material temperature (hardness scale)."""
    return {
        "offset": rng.normal(0, 2.5, (n, taxels)),
        "gain": np.exp(rng.normal(0, 0.04, (n, taxels))),
        "hardness": np.exp(rng.normal(0, 0.03, n)),
        "force": np.exp(rng.normal(0, 0.04, n)),
    }


def _smooth(rng: np.random.Generator, b: int, s: int, rate: float,
            cutoff_hz: float) -> npt.NDArray[np.float64]:
    """``[b, s]`` zero-mean unit-variance noise band-limited to ``cutoff_hz``."""
    f = np.fft.rfftfreq(s, 1.0 / rate)
    w = rng.normal(size=(b, f.size)) + 1j * rng.normal(size=(b, f.size))
    w *= np.exp(-0.5 * (f / cutoff_hz) ** 2)
    w[:, 0] = 0
    x = np.fft.irfft(w, s, axis=1)
    return np.asarray(x / (x.std(axis=1, keepdims=True) + 1e-12), np.float64)


def _sweep_params(rng: np.random.Generator, mats: list[Material], mat_idx: npt.NDArray[np.int64],
                  motion: npt.NDArray[np.int64], duration: float) -> dict[str, Any]:
    """Per-sweep random numbers; motion 0 = sweep, 1 = press, 2 = rotate, 3 = other speed."""
    b = mat_idx.size
    speed = SPEED_MM_S * rng.uniform(0.8, 1.2, b)
    speed = np.where(motion == 3, rng.uniform(8.0, 90.0, b), speed)
    force = FORCE_N * rng.uniform(0.8, 1.2, b)
    force = np.where(motion == 1, rng.uniform(0.4, 2.5, b), force)
    return {
        "mat": mat_idx,
        "speed": speed,
        "force": force,
        "slide": (motion != 1).astype(np.float64),
        "theta": rng.normal(0, np.deg2rad(4), b),
        "omega": np.where(motion == 2, rng.uniform(-1.2, 1.2, b), 0.0),  # rad/s
        "cy": rng.normal(0, 0.35 * PITCH_MM, b),
        "cx": rng.normal(0, 0.35 * PITCH_MM, b),
        "t_on": duration * rng.uniform(0.02, 0.10, b),
        "t_off": duration * rng.uniform(0.90, 0.98, b),
        "drift": rng.normal(0, 0.6, b),  # digits over one sweep
        "seed": rng.integers(0, 2**63 - 1, b),
    }


def _quantize(digits: npt.NDArray[np.float32], geometry: SensorGeometry) -> npt.NDArray[Any]:
    dtype = np.uint8 if geometry.adc_bits <= 8 else np.uint16
    return np.clip(np.rint(digits), 0, geometry.adc_max).astype(dtype)


@dataclass(frozen=True, eq=False)
class _Campaign:
    """Every random draw of one :func:`synthesize` call, before rendering."""

    bank: list[Material]
    mat_idx: npt.NDArray[np.int64]
    session: npt.NDArray[np.int64]
    n_sessions: int
    day_idx: npt.NDArray[np.int64]
    motion: npt.NDArray[np.int64]
    n_steps: int
    params: dict[str, Any]
    days: dict[str, npt.NDArray[np.float64]]
    skin: _Skin


def _campaign(materials: int, per_class: int, seed: int, geometry: SensorGeometry,
              length: int, corpus: str, skin: int, day_changes: tuple[str, ...],
              days: int = N_DAYS) -> _Campaign:
    unknown = sorted(set(day_changes) - set(DAY_CHANGES))
    if unknown:
        raise ConfigError(f"unknown day changes {unknown}; known: {list(DAY_CHANGES)}")
    if per_class < 1 or length < 8:
        raise ConfigError(f"need per_class >= 1 and length >= 8, got {per_class}, {length}")
    if corpus == "labelled":
        if materials < 1:
            raise ConfigError(f"need at least one material, got {materials}")
        bank = labelled_bank(materials)
    elif corpus == "unlabelled":
        bank = unlabelled_bank(62)
    else:
        raise ConfigError(f"corpus must be 'labelled' or 'unlabelled', got {corpus!r}")
    rng = np.random.default_rng([seed, SYNTH_VERSION, 0 if corpus == "labelled" else 1])
    n_mat = len(bank)
    mat_idx = np.repeat(np.arange(n_mat, dtype=np.int64), per_class)
    within = np.tile(np.arange(per_class), n_mat)
    session = within // _SESSION
    n_sessions = max(1, -(-per_class // _SESSION))
    if not (isinstance(days, int) and not isinstance(days, bool) and 1 <= days <= 10**6):
        raise ConfigError(f"days must be an integer within 1..1000000, got {days!r}")
    if days <= max(n_sessions, N_DAYS):  # a recording plan: whole sessions on a day
        day_idx = (session * days // n_sessions).astype(np.int64)
    else:  # more days than sessions (domain randomisation): days change within a session
        day_idx = (within * days // per_class).astype(np.int64)
    if corpus == "labelled":
        motion = np.zeros(mat_idx.size, np.int64)
    else:
        motion = rng.choice(4, size=mat_idx.size, p=[0.4, 0.2, 0.2, 0.2]).astype(np.int64)
    # a sample is the middle 1.33 s of a SWEEP_S = 2 s sweep: the sweep is 1.5 samples long
    n_steps = int(round(length * 1.5))
    duration = n_steps / geometry.rate_hz
    p = _sweep_params(rng, bank, mat_idx, motion, duration)
    # drawn after the sweeps: another number of days gives the same touches on other days
    drawn = _days(rng, days, geometry.taxels)
    for what in set(DAY_CHANGES) - set(day_changes):  # drawn all the same: same sweeps
        drawn[what] = np.zeros_like(drawn[what]) if what == "offset" \
            else np.ones_like(drawn[what])
    if not (isinstance(skin, int) and skin >= 0):
        raise ConfigError(f"skin must be a non-negative integer, got {skin!r}")
    return _Campaign(bank, mat_idx, session, n_sessions, day_idx, motion, n_steps, p, drawn,
                     _Skin.make(geometry.taxels, skin))


def no_contact_levels(materials: int = 36, per_class: int = 100, seed: int = 0,
                      geometry: SensorGeometry | None = None, length: int = 1000,
                      corpus: Literal["labelled", "unlabelled"] = "labelled", skin: int = 0,
                      day_changes: tuple[str, ...] = DAY_CHANGES, days: int = N_DAYS
                      ) -> npt.NDArray[np.float64]:
    """``[N, T]``: per sample of ``synthesize`` with the same arguments, the level (raw
    units) its skin reads out of contact on its day: the per-taxel offset plus the day's.
    A converged baseline tracker removes ``levels - reference`` from each sample
    (``tactedge.runtime.baseline``; the reference of a model trained on a recording is
    :func:`no_contact_level` of it). Nothing is rendered: only the draws are repeated."""
    geometry = geometry or SensorGeometry()
    c = _campaign(materials, per_class, seed, geometry, length, corpus, skin, day_changes, days)
    level = c.skin.offset[None, :] + c.days["offset"][c.day_idx]
    out: npt.NDArray[np.float64] = level * (geometry.adc_max / 255.0)
    return out


def no_contact_level(materials: int = 36, per_class: int = 100, seed: int = 0,
                     geometry: SensorGeometry | None = None, length: int = 1000,
                     corpus: Literal["labelled", "unlabelled"] = "labelled", skin: int = 0,
                     day_changes: tuple[str, ...] = DAY_CHANGES, days: int = N_DAYS
                     ) -> npt.NDArray[np.float64]:
    """``[T]``: :func:`no_contact_levels` averaged over the samples: what a recording of
    that campaign reads between touches, and so the reference of baseline tracking for
    a model trained on it."""
    out: npt.NDArray[np.float64] = no_contact_levels(
        materials, per_class, seed, geometry, length, corpus, skin, day_changes, days
    ).mean(axis=0)
    return out


def at_reference(ds: Dataset, reference: npt.ArrayLike | None = None) -> Dataset:
    """A synthetic recording ``ds`` as a converged baseline tracker hands it: each sample's
    no-contact level (:func:`no_contact_levels` of ``campaign_of(ds.meta)``) moved to
    ``reference`` (default: the recording's own mean level), rounded to the digit."""
    g, campaign = ds.geometry, campaign_of(ds.meta)
    ref = (no_contact_level(geometry=g, **campaign) if reference is None
           else np.asarray(reference, np.float64))
    shift = no_contact_levels(geometry=g, **campaign) - ref
    raw = np.asarray(ds.samples, np.float64).reshape(len(ds), -1, g.taxels)
    moved = np.clip(np.rint(raw - shift[:, None, :]), 0, g.adc_max)
    return replace(ds, samples=moved.astype(ds.samples.dtype).reshape(ds.samples.shape))


def synthesize(materials: int = 36, per_class: int = 100, seed: int = 0,
               geometry: SensorGeometry | None = None, length: int = 1000,
               corpus: Literal["labelled", "unlabelled"] = "labelled", skin: int = 0,
               day_changes: tuple[str, ...] = DAY_CHANGES, days: int = N_DAYS) -> Dataset:
    """A synthetic dataset: ``materials × per_class`` sweeps ``[N, length, rows, cols]``.

    ``corpus="unlabelled"``: the pretraining corpus of another set-up — other
    materials (62 of them, ``per_class`` each; 100 gives ~6200 samples) and other
    motions (pressing, rotating, other speeds), all labels -1.

    ``skin``: which physical skin (0, the default, is the one the shipped model was
    trained on; another value is a replaced skin with its own per-taxel gain and offset).

    ``day_changes``: which of the day-to-day changes (:data:`DAY_CHANGES`) the days
    apply; fewer renders the same sweeps without the others, to measure what they cost.

    ``days``: recording days the sweeps are spread over (:data:`N_DAYS` by default, whole
    sessions on a day); more days than sessions (and than :data:`N_DAYS`) change days
    within a session, a domain randomisation of the skin and the room rather than a
    recording plan.
    """
    geometry = geometry or SensorGeometry()
    c = _campaign(materials, per_class, seed, geometry, length, corpus, skin, day_changes, days)
    bank, mat_idx, session, day_idx, motion = c.bank, c.mat_idx, c.session, c.day_idx, c.motion
    n_steps, p, drawn, the_skin = c.n_steps, c.params, c.days, c.skin
    n_mat, n_sessions = len(bank), c.n_sessions
    start = (n_steps - length) // 2
    out = np.empty((mat_idx.size, length, geometry.taxels),
                   np.uint8 if geometry.adc_bits <= 8 else np.uint16)
    for lo in range(0, mat_idx.size, _CHUNK):
        hi = min(mat_idx.size, lo + _CHUNK)
        part = {k: v[lo:hi] for k, v in p.items()}
        digits = _render(part, bank, geometry, n_steps, the_skin, drawn, day_idx[lo:hi])
        out[lo:hi] = _quantize(digits[:, start:start + length], geometry)
    labelled = corpus == "labelled"
    motions = np.array(["sweep", "press", "rotate", "speed"])
    prov: dict[str, npt.NDArray[Any]] = {
        "day": day_idx,
        "session": (mat_idx * n_sessions + session).astype(np.int64),
        "source": np.full(mat_idx.size, "synth"),
    }
    if not labelled:
        prov["motion"] = motions[motion]
        prov["material"] = mat_idx.copy()
    return Dataset(
        samples=out.reshape(-1, length, geometry.rows, geometry.cols),
        labels=mat_idx if labelled else np.full(mat_idx.size, -1, np.int64),
        class_names=tuple(m.name for m in bank) if labelled else (),
        geometry=geometry,
        provenance=prov,
        meta={"generator": "tactedge.data.synth", "synth_version": SYNTH_VERSION,
              "seed": int(seed), "corpus": corpus, "materials": n_mat,
              "per_class": int(per_class), "length": int(length),
              "families": [m.family for m in bank], **({"skin": skin} if skin else {}),
              **({"day_changes": list(day_changes)}
                 if tuple(day_changes) != DAY_CHANGES else {}),
              **({"days": int(days)} if days != N_DAYS else {})},
    )


def campaign_of(meta: dict[str, Any]) -> dict[str, Any]:
    """The :func:`synthesize` arguments (all but the geometry) that made a dataset, from its
    header ``meta``: what :func:`no_contact_level` needs to repeat its draws."""
    if meta.get("generator") != "tactedge.data.synth":
        raise ConfigError("not a synthetic-skin dataset: its campaign cannot be repeated")
    return {"materials": int(meta["materials"]), "per_class": int(meta["per_class"]),
            "seed": int(meta["seed"]), "length": int(meta["length"]),
            "corpus": meta.get("corpus", "labelled"), "skin": int(meta.get("skin", 0)),
            "day_changes": tuple(meta.get("day_changes", DAY_CHANGES)),
            "days": int(meta.get("days", N_DAYS))}


class SweepStream:
    """Endless frames of one material being swept, sweep after sweep, for ``sim://``.

    Each sweep is rendered by the same model as :func:`synthesize` (contact,
    sliding, release), followed by an idle gap of 0.2–0.8 s without contact, so
    windows cut from the sliding phase are distributed like dataset samples.
    The stream is a new day of skin ``skin`` (0: the one the shipped model knows; another
    number, a replaced skin); ``read(n)`` returns ``[n, T]``. ``material`` 0..35 is one of
    the world's named materials; up to :data:`NEW_MATERIALS` more are the numbered ones
    ``synthesize(materials=n)`` invents (``material-37`` ...): materials the shipped model
    never saw, to teach it one without hardware.
    """

    def __init__(self, material: int, seed: int = 0, geometry: SensorGeometry | None = None,
                 length: int = 1000, skin: int = 0) -> None:
        self.geometry = geometry or SensorGeometry()
        if WORLD_MATERIALS <= material < WORLD_MATERIALS + NEW_MATERIALS:
            self._bank = labelled_bank(material + 1)
            self.material_info = self._bank[material]
        else:
            try:
                self.material_info = check_world_material(material)
            except ConfigError as exc:
                raise ConfigError(
                    f"{exc}; or {WORLD_MATERIALS}..{WORLD_MATERIALS + NEW_MATERIALS - 1} for "
                    "the numbered materials no shipped model knows (material-37 ...)") from None
            self._bank = labelled_bank(WORLD_MATERIALS)
        self.material = material
        self._rng = np.random.default_rng([seed, SYNTH_VERSION, 2, material])
        self._day = _days(self._rng, 1, self.geometry.taxels)
        skin_gain_offset(self.geometry.taxels, skin)  # refuses a bad skin number
        self._skin = _Skin.make(self.geometry.taxels, skin)
        self._sweep_steps = int(round(length * 1.5))
        self._buf = np.empty((0, self.geometry.taxels), self._dtype)
        self._drift = np.zeros((1, self.geometry.taxels))
        self.sweeps = 0

    @property
    def _dtype(self) -> type[np.unsignedinteger[Any]]:
        return np.uint8 if self.geometry.adc_bits <= 8 else np.uint16

    def _next_sweep(self) -> npt.NDArray[Any]:
        rate = self.geometry.rate_hz
        gap = int(self._rng.uniform(0.2, 0.8) * rate)
        n_steps = gap + self._sweep_steps
        duration = self._sweep_steps / rate
        p = _sweep_params(self._rng, self._bank, np.array([self.material], np.int64),
                          np.zeros(1, np.int64), duration)
        p["t_on"] = p["t_on"] + gap / rate
        p["t_off"] = p["t_off"] + gap / rate
        digits = _render(p, self._bank, self.geometry, n_steps, self._skin, self._day,
                         np.zeros(1, np.int64), self._drift)
        self._drift = self._drift + p["drift"][:, None] * (n_steps / rate) / duration
        self._drift *= 0.9  # drift wanders but stays bounded over hours
        self.sweeps += 1
        return _quantize(digits[0], self.geometry)

    def read(self, n: int) -> npt.NDArray[Any]:
        """The next ``n`` frames, ``[n, T]`` raw units."""
        if n < 0:
            raise ConfigError(f"cannot read {n} frames")
        parts = [self._buf]
        have = self._buf.shape[0]
        while have < n:
            s = self._next_sweep()
            parts.append(s)
            have += s.shape[0]
        allf = np.concatenate(parts) if len(parts) > 1 else self._buf
        out, self._buf = allf[:n], allf[n:]
        return np.ascontiguousarray(out)
