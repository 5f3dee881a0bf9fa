"""The synthetic skin's physics: one batch of sweeps rendered to digits.

Kinematics, texture vibration, the contact patch, stick-slip and the sensor, each a
stage of :func:`render` (``docs/synthetic-skin.md`` has the model and its
calibration); :mod:`tactedge.data.synth` draws what is rendered.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.data.materials import WORLD_SEED, Material
from tactedge.geometry import SensorGeometry

__all__ = ["FORCE_N", "PITCH_MM", "SPEED_MM_S", "Skin", "ramp", "render"]

PITCH_MM = 4.0
SPEED_MM_S = 30.0
FORCE_N = 1.0
DX_MM = 0.025  # texture grid resolution: finer than one step of travel at 3 cm/s


@dataclass(frozen=True)
class Skin:
    """One physical skin: per-taxel gain and offset (fixed by WORLD_SEED and ``skin``).

    ``skin=0`` is the skin every dataset has used so far; another number draws
    another skin (a replaced one: new per-taxel gains and offsets, same materials)."""

    gain: npt.NDArray[np.float64]  # [T]
    offset: npt.NDArray[np.float64]  # [T] digits at 8 bits

    @classmethod
    def make(cls, taxels: int, skin: int = 0) -> Skin:
        rng = np.random.default_rng([WORLD_SEED, 7, taxels] + ([skin] if skin else []))
        return cls(gain=np.exp(rng.normal(0, 0.15, taxels)), offset=rng.normal(18, 5, taxels))


def ramp(t: npt.NDArray[np.float64], t0: npt.NDArray[np.float64],
          dur: float | npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Smooth 0 -> 1 step starting at ``t0`` (per sweep) lasting ``dur``."""
    u = np.clip((t[None, :] - t0[:, None]) / dur, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _texture(rng: np.random.Generator, m: Material, n: int, tracks: int) -> npt.NDArray[np.float64]:
    """``[tracks, n]`` 1-D texture profiles on a ``DX_MM`` grid, std = total amplitude."""
    k = np.fft.rfftfreq(n, DX_MM)  # cycles per mm
    kk = np.maximum(k, 0.05)
    rough = kk ** (-m.slope)
    kp = 1.0 / m.period_mm
    peak = np.exp(-0.5 * (np.log(kk / kp) / max(m.bandwidth, 0.03)) ** 2)
    skin = 1.0 / (1.0 + (k / 4.0) ** 2)  # the elastomer cover blurs the finest detail
    rough *= m.rough**2 / rough.sum()
    peak *= m.periodic**2 / peak.sum()
    amp = np.sqrt((rough + peak) * skin)
    amp[0] = 0
    w = rng.normal(size=(tracks, k.size)) + 1j * rng.normal(size=(tracks, k.size))
    g = np.fft.irfft(w * amp, n, axis=1)
    total = np.sqrt(m.rough**2 + m.periodic**2)
    return np.asarray(g * (total / (g.std(axis=1, keepdims=True) + 1e-12)), np.float64)


F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class _Motion:
    """One batch of sweeps' kinematics, ``[B, S]`` (``along``/``lat``: ``[B, S, T]``)."""

    since_on: F64  # seconds since the press began (0 before)
    env: F64  # contact envelope, 0..1
    force: F64  # N
    moving: F64  # 0..1 sliding
    travel: F64  # mm slid so far
    along: F32  # taxel position along the sweep, mm
    lat: F32  # ... and across it
    wob: F64  # [B, 2] two slow phases per sweep


def render(p: dict[str, Any], mats: list[Material], geometry: SensorGeometry, n_steps: int,
            skin: Skin, day: dict[str, npt.NDArray[np.float64]], day_idx: npt.NDArray[np.int64],
            drift0: npt.NDArray[np.float64] | None = None) -> npt.NDArray[np.float32]:
    """Digits (float, before quantization) ``[B, n_steps, T]`` for the sweeps in ``p``:
    kinematics, texture vibration, contact patch, stick-slip, then the sensor. Each
    sweep's generator is drawn from in that order (the results depend on it)."""
    rate = geometry.rate_hz
    t = np.arange(n_steps) / rate
    rr, cc = np.divmod(np.arange(geometry.taxels), geometry.cols)
    # [B, S, T] arrays are float32: half the memory traffic, precision to spare
    pos_r = ((rr - (geometry.rows - 1) / 2) * PITCH_MM).astype(np.float32)
    pos_c = ((cc - (geometry.cols - 1) / 2) * PITCH_MM).astype(np.float32)
    rngs = [np.random.default_rng(int(s)) for s in p["seed"]]
    mat = [mats[int(i)] for i in p["mat"]]
    hard = np.array([m.hardness for m in mat]) * day["hardness"][day_idx]
    hard = np.clip(hard, 0.02, 1.0)
    mu = np.array([m.friction for m in mat])
    mo = _kinematics(p, hard, t, rate, n_steps / rate, rngs, day["force"][day_idx], pos_r, pos_c)
    vib = _vibration(p, mat, rngs, mo, geometry, n_steps)
    static, shape = _patch(p, mat, hard, mu, mo, pos_r, pos_c)
    slip = _stick_slip(mu, hard, mo, rngs, n_steps, rate)
    pressure = static + (vib + slip[..., None]) * np.sqrt(shape) * mo.env.astype(np.float32)[
        ..., None]
    np.maximum(pressure, 0.0, out=pressure)
    # soft compression of the transducer
    pressure = np.float32(400.0) * (1 - np.exp(pressure * np.float32(-1 / 400.0)))
    return _sensor(pressure, p, skin, day, day_idx, t, mo.wob, rngs, geometry, drift0)


def _kinematics(p: dict[str, Any], hard: F64, t: F64, rate: float, dur: float,
                rngs: list[np.random.Generator], day_force: F64, pos_r: F32,
                pos_c: F32) -> _Motion:
    """Contact envelope, force, sliding speed and travelled distance."""
    tau_rise = np.minimum(0.02 + 0.12 * (1 - hard), 0.1 * dur)
    tau_fall = np.minimum(0.015 + 0.05 * (1 - hard), 0.05 * dur)
    since_on = np.maximum(t[None, :] - p["t_on"][:, None], 0.0)
    env = (1 - np.exp(-since_on / tau_rise[:, None])) * (t[None, :] >= p["t_on"][:, None])
    after = np.maximum(t[None, :] - p["t_off"][:, None], 0.0)
    env *= np.exp(-after / tau_fall[:, None])
    wob = np.stack([r.standard_normal(2) for r in rngs])  # two slow phases per sweep
    slow = np.sin(2 * np.pi * 0.7 * t[None, :] + wob[:, :1] * 3) * 0.5 + np.sin(
        2 * np.pi * 1.3 * t[None, :] + wob[:, 1:] * 3) * 0.5
    force = (p["force"] * day_force)[:, None] * (1 + 0.04 * slow) * env
    ramp_len = min(0.15, 0.1 * dur)
    moving = ramp(t, p["t_on"] + 1.5 * tau_rise, ramp_len) * (
        1 - ramp(t, p["t_off"] - ramp_len, ramp_len)) * p["slide"][:, None]
    speed = p["speed"][:, None] * (1 + 0.05 * slow[:, ::-1]) * moving
    travel = np.cumsum(speed, axis=1) / rate  # mm
    theta = p["theta"][:, None] + p["omega"][:, None] * t[None, :]
    cos = np.cos(theta).astype(np.float32)[..., None]
    sin = np.sin(theta).astype(np.float32)[..., None]
    along = pos_c * cos + pos_r * sin  # [B, S, T] taxel position along the sweep
    lat = -pos_c * sin + pos_r * cos
    return _Motion(since_on, env, force, moving, travel, along, lat, wob)


def _vibration(p: dict[str, Any], mat: list[Material], rngs: list[np.random.Generator],
               mo: _Motion, geometry: SensorGeometry, n_steps: int) -> npt.NDArray[Any]:
    """Texture: three 1-D tracks mixed across the sweep by the material's coherence,
    damped by the material, growing with force and speed."""
    rate, b, taxels = geometry.rate_hz, len(mat), geometry.taxels
    travel = mo.travel
    span = float(travel[:, -1].max()) + 2 * PITCH_MM * max(geometry.rows, geometry.cols)
    n_tex = 1 << int(np.ceil(np.log2(span / DX_MM + 8)))
    x = (travel.astype(np.float32)[..., None] + mo.along
         + np.float32(span / 2 - float(travel[:, -1].max()) / 2)) * np.float32(1 / DX_MM)
    np.clip(x, 0, n_tex - 1.001, out=x)
    lam = 8.0  # mm, lateral correlation length of non-coherent textures
    vib: npt.NDArray[Any] = np.empty((b, n_steps, taxels), np.float32)
    for i, m in enumerate(mat):
        g = _texture(rngs[i], m, n_tex, 3).astype(np.float32)
        i0 = x[i].astype(np.int64)
        fr = x[i] - i0
        h = [gi[i0] * (1 - fr) + gi[i0 + 1] * fr for gi in g]
        ph = 2 * np.pi * mo.lat[i] / lam
        vib[i] = np.sqrt(m.coherence) * h[0] + np.sqrt(1 - m.coherence) * (
            np.cos(ph) * h[1] + np.sin(ph) * h[2])
    # the material damps high frequencies; vibration grows with force and speed
    f = np.fft.rfftfreq(n_steps, 1 / rate)
    damp = np.array([m.damping_hz for m in mat])
    lowpass = 1 / np.sqrt(1 + (f[None, :, None] / damp[:, None, None]) ** 2)
    vib = np.fft.irfft(np.fft.rfft(vib, axis=1) * lowpass.astype(np.float32), n_steps, axis=1)
    vib *= (np.sqrt(np.maximum(mo.force, 0) / FORCE_N) * np.sqrt(p["speed"][:, None] / SPEED_MM_S)
            * np.sqrt(mo.moving)).astype(np.float32)[..., None]
    return vib  # float32 throughout: numpy's FFT keeps single precision


def _patch(p: dict[str, Any], mat: list[Material], hard: F64, mu: F64, mo: _Motion,
           pos_r: F32, pos_c: F32) -> tuple[F32, F32]:
    """The contact patch (static pressure and its shape): softer materials spread the
    force over more taxels."""
    force = mo.force
    creep = np.array([m.creep for m in mat])
    sig = ((3.0 + 4.0 * (1 - hard))[:, None] * np.sqrt(np.maximum(force, 1e-3) / FORCE_N))
    dr = (pos_r[None, :] - p["cy"][:, None]).astype(np.float32)[:, None, :]  # [B, 1, T]
    dc = (pos_c[None, :] - p["cx"][:, None]).astype(np.float32)[:, None, :]
    sa, sl = (1.3 * sig).astype(np.float32)[..., None], sig.astype(np.float32)[..., None]
    shape = np.exp(-0.5 * ((dc / sa) ** 2 + (dr / sl) ** 2))
    creep_t = 1 + creep[:, None] * (1 - np.exp(-mo.since_on / 0.4))
    # level: peak pressure of a force spread over the patch (60 digits/N over 25 mm²)
    amp_s = (60.0 * 25.0 / (1.3 * sig * sig) * force * creep_t).astype(np.float32)
    moving, along = mo.moving, mo.along
    tilt = 1 + (0.08 / PITCH_MM) * (mu[:, None] * moving).astype(np.float32)[..., None] * along
    static = amp_s[..., None] * shape * tilt
    return static, shape


def _stick_slip(mu: F64, hard: F64, mo: _Motion, rngs: list[np.random.Generator],
                n_steps: int, rate: float) -> F32:
    """A slip each time the stored shear passes a threshold."""
    d_ss = 0.8 + 3.0 * np.clip(1.2 - mu, 0.05, None)
    a_ss = 30.0 * np.clip(mu - 0.35, 0, None) ** 2 * (1 - 0.5 * hard)
    phase = mo.travel / d_ss[:, None]
    jitter = np.stack([r.normal(0, 0.25, n_steps) for r in rngs]).cumsum(axis=1) * 0.02
    events = np.diff(np.floor(phase + jitter), axis=1, prepend=0) > 0
    amp = np.stack([r.lognormal(0, 0.4, n_steps) for r in rngs]) * events * a_ss[:, None]
    kt = np.arange(min(n_steps, int(0.08 * rate))) / rate
    kernel = -np.exp(-kt / 0.02) + 0.5 * np.sin(2 * np.pi * 140 * kt) * np.exp(-kt / 0.008)
    nfft = n_steps + kernel.size
    slip = np.fft.irfft(np.fft.rfft(amp, nfft, axis=1) * np.fft.rfft(kernel, nfft), nfft,
                        axis=1)[:, :n_steps]
    out: F32 = (slip * mo.force / FORCE_N).astype(np.float32)
    return out


def _sensor(pressure: F32, p: dict[str, Any], skin: Skin, day: dict[str, F64],
            day_idx: npt.NDArray[np.int64], t: F64, wob: F64, rngs: list[np.random.Generator],
            geometry: SensorGeometry, drift0: F64 | None) -> F32:
    """The skin's transduction: per-taxel gain and offset (of the day), drift, mains hum
    and noise, in digits of the geometry's ADC."""
    b, n_steps, taxels = pressure.shape
    dur = n_steps / geometry.rate_hz
    gain = (skin.gain[None, :] * day["gain"][day_idx]).astype(np.float32)
    offset = skin.offset[None, :] + day["offset"][day_idx]
    d0 = np.zeros((b, taxels)) if drift0 is None else drift0
    drift = d0[:, None, :] + (p["drift"][:, None] * t[None, :] / max(dur, 1e-9))[..., None]
    hum = 0.3 * np.sin(2 * np.pi * 50 * t[None, :] + wob[:, :1] * 7)
    base = (offset[:, None, :] + drift + hum[..., None]).astype(np.float32)
    noise = np.stack([r.standard_normal((n_steps, taxels), dtype=np.float32) for r in rngs])
    digits = base + gain[:, None, :] * pressure + np.float32(0.7) * noise
    return np.asarray(digits * np.float32(geometry.adc_max / 255.0), np.float32)
