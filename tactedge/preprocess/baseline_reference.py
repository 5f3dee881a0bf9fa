"""The numpy twin of the C core's baseline tracker: the semantics, defined here.

Per taxel, a no-contact baseline ``b`` (float64, raw units) starts at the bundle's
``reference``; every frame leaves the tracker as ``float32(x) - drift32``, with
``drift32 = float32(b - reference)``: the frame as it would read at the reference.
Frames are taken in blocks of ``K`` (``rate_hz / update_hz``); at the end of each
block, with ``m`` the block's per-taxel mean of the raw values (float64, summed
frame after frame in order):

* (integer frames are summed exactly, float32 frames in float64 in frame order; a
  block holds at most 32768 frames)
* the block's contact statistic is the contact gate's, on the block mean and
  without the clip: ``s = sum_t((m_t - drift_t) - offset_t) * inv_scale_t) / T``
  (float64, summed over taxels in order). ``not (s <= frame_threshold)`` (NaN
  included) is contact: the whole baseline is frozen, and stays frozen for
  ``hold`` blocks (``ceil(hold_s * rate_hz / K)``) after the last contact block;
* otherwise each taxel with ``d = m_t - b_t`` finite and ``d <= band_digits``
  moves by ``clip(d * alpha, -step, +step)``, ``alpha = 1 - exp(-K / (tau_s *
  rate_hz))`` (a slow average with time constant ``tau_s``), ``step =
  rate_digits_per_s * K / rate_hz`` (the bounded rate). ``m`` is the block's sum
  times ``1 / K`` (float64). A taxel more than the band
  above its baseline is pressed, whatever the whole frame says, and stays put.
* the start-up calibration: the first ``acquire`` such blocks after a start or a reset
  (``ceil(acquire_s * rate_hz / K)``; 0: none) move each taxel by ``d * g`` with
  ``g = 1 / (j + 1)``, ``j`` the calibration blocks taken so far, and no rate bound:
  the baseline becomes the running mean of the first untouched blocks, as a skin's
  no-touch calibration at start does, and the slow tracking takes over from there.

The new drift applies from the next frame on. ``reset()`` (a skin reset) puts the
baseline back at the reference and forgets the partial block and the hold. The C
core (``te_tracker_*``) repeats every float operation in this order, so the two
agree bit for bit; tests hold them to it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tactedge.errors import ConfigError
from tactedge.preprocess.inputs import as_frames

__all__ = ["BaselineTracker", "tracker_constants"]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
COUNTERS = ("blocks", "updates", "contact_blocks", "hold_blocks", "band_skips")
MAX_BLOCK = 32768  # TE_TRACKER_MAX_BLOCK: the C core's int32 block sums of uint16 cannot wrap


def _finite(name: str, value: object, minimum: float, strict: bool) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(v) or v < minimum or (strict and v == minimum):
        raise ConfigError(f"{name} must be finite and {'>' if strict else '>='} {minimum:g}, "
                          f"got {value!r}")
    return v


def tracker_constants(rate_hz: float, rate_digits_per_s: float, tau_s: float, hold_s: float,
                      update_hz: float) -> tuple[int, int, float, float]:
    """``(K frames per block, hold blocks, alpha, step)``, computed once for both backends."""
    rate = _finite("rate_hz", rate_hz, 0.0, True)
    per_s = _finite("rate_digits_per_s", rate_digits_per_s, 0.0, True)
    tau = _finite("tau_s", tau_s, 0.0, True)
    hold = _finite("hold_s", hold_s, 0.0, False)
    upd = _finite("update_hz", update_hz, 0.0, True)
    k = max(1, round(rate / upd))
    if k > MAX_BLOCK:
        raise ConfigError(f"update_hz {upd:g} at {rate:g} Hz makes blocks of {k} frames "
                          f"(at most {MAX_BLOCK})")
    hold_blocks = math.ceil(hold * rate / k - 1e-9)
    alpha = -math.expm1(-k / (tau * rate))
    step = per_s * k / rate
    return k, hold_blocks, alpha, step


class BaselineTracker:
    """Per-taxel no-contact baseline tracking of raw frames (see the module docstring).

    ``push(frames [n, T])`` (uint8/uint16/float32; float64 narrowed) → float32
    ``[n, T]``, the frames minus their drift. ``drift`` / ``baseline``: float64 ``[T]``
    now. Counters: ``blocks`` completed, of which ``updates`` moved the baseline,
    ``contact_blocks`` were in contact and ``hold_blocks`` in the hold after one;
    ``band_skips`` counts taxel-blocks left alone for being above the band;
    ``resets``. Not thread-safe.
    """

    def __init__(
        self,
        reference: object,
        *,
        offset: object,
        inv_scale: object,
        frame_threshold: float,
        rate_hz: float,
        rate_digits_per_s: float,
        tau_s: float,
        hold_s: float,
        band_digits: float,
        update_hz: float,
        acquire_s: float = 0.0,
    ) -> None:
        ref = np.array(reference, dtype=np.float64)
        off = np.array(offset, dtype=np.float32).astype(np.float64)
        inv = np.array(inv_scale, dtype=np.float32).astype(np.float64)
        if ref.ndim != 1 or ref.size < 1 or off.shape != ref.shape or inv.shape != ref.shape:
            raise ConfigError(
                f"reference, offset and inv_scale must be 1-D of one length (taxels), got "
                f"{ref.shape}, {off.shape}, {inv.shape}"
            )
        if not (np.all(np.isfinite(ref)) and np.all(np.isfinite(off)) and np.all(np.isfinite(inv))):
            raise ConfigError("reference, offset and inv_scale must be finite")
        self.frame_threshold = _finite("frame_threshold", frame_threshold, -math.inf, False)
        self.band_digits = _finite("band_digits", band_digits, 0.0, True)
        self.block, self.hold_blocks_max, self.alpha, self.step = tracker_constants(
            rate_hz, rate_digits_per_s, tau_s, hold_s, update_hz)
        self.rate_hz = float(rate_hz)
        acq = _finite("acquire_s", acquire_s, 0.0, False)
        self.acquire_blocks = math.ceil(acq * self.rate_hz / self.block - 1e-9)
        self.inv_block = 1.0 / self.block  # the block mean is the sum times this
        for a in (ref, off, inv):
            a.setflags(write=False)
        self.reference: F64 = ref
        self._off, self._inv = off, inv
        self._b: F64 = ref.copy()
        self._acc: F64 = np.zeros_like(ref)  # block sums of float32 frames
        self._iacc: NDArray[np.int64] = np.zeros(ref.shape, np.int64)  # ... of integer frames
        self._drift32: F32 = np.zeros(ref.shape, np.float32)
        self._filled = 0
        self._hold = 0
        self._acquired = 0
        self._last_contact = False
        self.resets = 0
        self._n = dict.fromkeys(COUNTERS, 0)

    def _count(self, name: str) -> int:
        return self._n[name]

    @property
    def blocks(self) -> int:
        """Update blocks completed."""
        return self._count("blocks")

    @property
    def updates(self) -> int:
        """Blocks that moved the baseline (no contact, no hold)."""
        return self._count("updates")

    @property
    def contact_blocks(self) -> int:
        return self._count("contact_blocks")

    @property
    def hold_blocks(self) -> int:
        """Blocks frozen by the hold after a contact."""
        return self._count("hold_blocks")

    @property
    def band_skips(self) -> int:
        """Taxel-blocks left alone for being more than the band above the baseline."""
        return self._count("band_skips")

    @property
    def acquired(self) -> int:
        """Start-up calibration blocks taken since the start or the last reset."""
        return self._acquired

    @property
    def taxels(self) -> int:
        return int(self.reference.shape[0])

    @property
    def baseline(self) -> F64:
        return self._b.copy()

    @property
    def drift(self) -> F64:
        """``baseline - reference`` per taxel (raw units), as the next frame gets it removed."""
        out: F64 = self._b - self.reference
        return out

    @property
    def state(self) -> str:
        """``"contact"`` (the last block was in contact), ``"hold"`` or ``"tracking"``."""
        if self._last_contact:
            return "contact"
        return "hold" if self._hold > 0 else "tracking"

    def counters(self) -> dict[str, int]:
        return {**{k: self._count(k) for k in COUNTERS}, "resets": self.resets}

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(taxels={self.taxels}, block={self.block}, "
                f"state={self.state!r}, max |drift|={float(np.abs(self.drift).max()):.3f})")

    def reset(self) -> None:
        """A skin reset: back to the reference, no partial block, no hold."""
        self._reset_state()
        self.resets += 1

    def _reset_state(self) -> None:
        self._b[:] = self.reference
        self._acc[:] = 0.0
        self._iacc[:] = 0
        self._drift32[:] = 0.0
        self._filled = 0
        self._hold = 0
        self._acquired = 0
        self._last_contact = False

    def _frames(self, frames: object) -> NDArray[Any]:
        return as_frames(frames, self.taxels)

    def push(self, frames: object) -> F32:
        x = self._frames(frames)
        n, k = x.shape[0], self.block
        out = np.empty(x.shape, np.float32)
        i = 0
        integer = x.dtype.kind == "u"
        while i < n:
            take = min(k - self._filled, n - i)
            part = x[i : i + take]
            np.subtract(part.astype(np.float32), self._drift32, out=out[i : i + take])
            if integer:  # exact, in any order
                self._iacc += part.sum(axis=0, dtype=np.int64)
            else:
                # float32 frames: frame after frame in float64 (cumsum is sequential),
                # the C core's running sum
                rows = np.concatenate([self._acc[None, :], part.astype(np.float64)])
                self._acc = np.cumsum(rows, axis=0)[-1]
            self._filled += take
            i += take
            if self._filled == k:
                self._block()
        return out

    def _block(self) -> None:
        m = (self._iacc.astype(np.float64) + self._acc) * self.inv_block
        dr = self._b - self.reference
        terms = ((m - dr) - self._off) * self._inv
        with np.errstate(invalid="ignore"):
            s = float(np.cumsum(terms)[-1]) / float(self.taxels)
        n = self._n
        n["blocks"] += 1
        contact = not (s <= self.frame_threshold)
        self._last_contact = contact
        if contact:
            self._hold = self.hold_blocks_max
            n["contact_blocks"] += 1
        elif self._hold > 0:
            self._hold -= 1
            n["hold_blocks"] += 1
        else:
            acquiring = self._acquired < self.acquire_blocks
            alpha = 1.0 / float(self._acquired + 1) if acquiring else self.alpha
            step = math.inf if acquiring else self.step
            with np.errstate(invalid="ignore", over="ignore"):
                d = m - self._b
                fin = np.isfinite(d)
                ok = fin & (d <= self.band_digits)
                u = np.minimum(np.maximum(d * alpha, -step), step)
            n["band_skips"] += int(np.count_nonzero(fin & ~ok))
            self._b = np.where(ok, self._b + u, self._b)
            n["updates"] += 1
            self._acquired += acquiring
        self._drift32 = (self._b - self.reference).astype(np.float32)
        self._acc = np.zeros_like(self._acc)
        self._iacc = np.zeros_like(self._iacc)
        self._filled = 0
