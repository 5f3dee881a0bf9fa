"""``sim://`` — a virtual skin: the firmware emulator behind a fault-injecting wire.

``sim://?material=3&seed=1&skin=0&rate=750&rows=4&cols=4&bits=8&speed=1.0|max
&framing=hid|bulk&faults=drop:0.01,corrupt:0.01,unplug@2000&downtime=0.5``

``material`` is one of the simulated world's 36 named materials, 0..35 in the
labelled bank's order (0 cotton ... 35 corduroy, ``docs/synthetic-skin.md``), or
36..99, the numbered materials the shipped model never saw (``material-37`` ...,
the same ones ``tactedge data synth --materials N`` adds): any other index is
refused with that range. ``skin=N`` sweeps with another physical skin (0, the
default, is the one the shipped model was trained on; any other number a replaced
skin with its own per-taxel gains and offsets, as ``data synth --skin N``).

The whole decode path runs on its bytes. Faults, each ``kind:probability``
(per report) or ``kind@N`` (at the N-th report, 0-based; may repeat):

- ``drop`` the report never arrives; ``corrupt`` 1–3 bytes are flipped;
- ``dup`` the report arrives twice; ``reorder`` it arrives after the next one;
- ``garbage`` random bytes on the wire before it (bulk framing);
- ``saturate`` a hard press: 50 frames at the ADC maximum on some taxels;
- ``reset`` the device reboots (new boot id, sequence from 0);
- ``unplug`` the device vanishes for ``downtime`` seconds, then comes back rebooted.

``SimSource.injected`` counts what the emulator did (:class:`SimCounters`): the ground
truth a soak test holds the decoder's and the stream's counters against. Every frame
the device numbered was delivered, or sent in a dropped or corrupted report, or
skipped in a device-buffer overflow: ``injected.frames = counters.frames +
dropped_frames + corrupted_frames + overflow_frames``, exactly, for any mix of drop,
corrupt, dup, garbage, saturate, reset and unplug (a duplicate, a repeated boot report
included, is refused and counted in ``duplicates``). (``reorder`` breaks the equality
on purpose: after an overflow the decoder may take a late report for a restart.)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from tactedge.data.synth import SweepStream
from tactedge.errors import ConfigError, DeviceDisconnectedError
from tactedge.geometry import SensorGeometry
from tactedge.sources import SourceURL
from tactedge.sources._firmware import FrameGenerator, SimFirmware
from tactedge.sources.base import FrameSource, RawChunk
from tactedge.wire.decoder import DeviceInfo, report_size

__all__ = ["FAULT_KINDS", "FaultPlan", "SimCounters", "SimSource"]

FAULT_KINDS = ("drop", "corrupt", "dup", "reorder", "garbage", "saturate", "reset", "unplug")
SATURATION_FRAMES = 50
MAX_BACKLOG_REPORTS = 256  # the emulated device buffer; beyond it, OVERRUN


@dataclass(frozen=True)
class FaultPlan:
    """Which faults hit which reports: per-report probabilities and fixed report indices."""

    rates: dict[str, float] = field(default_factory=dict)
    at: dict[str, frozenset[int]] = field(default_factory=dict)

    @classmethod
    def parse(cls, spec: str) -> FaultPlan:
        rates: dict[str, float] = {}
        at: dict[str, set[int]] = {}
        for item in filter(None, (s.strip() for s in spec.split(","))):
            kind, sep, value = item.partition("@") if "@" in item else item.partition(":")
            if kind not in FAULT_KINDS or not sep:
                raise ConfigError(
                    f"fault {item!r}: expected KIND:PROBABILITY or KIND@REPORT with KIND one of "
                    f"{', '.join(FAULT_KINDS)}"
                )
            try:
                if sep == "@":
                    index = int(value)
                    if index < 0:
                        raise ValueError
                    at.setdefault(kind, set()).add(index)
                else:
                    p = float(value)
                    if not 0.0 <= p <= 1.0:
                        raise ValueError
                    rates[kind] = p
            except ValueError as exc:
                raise ConfigError(f"fault {item!r}: bad number {value!r}") from exc
        return cls(rates, {k: frozenset(v) for k, v in at.items()})

    def __bool__(self) -> bool:
        return bool(self.rates or self.at)


@dataclass
class SimCounters:
    """What the emulated skin and its wire did (mutable: it grows as the source runs).

    ``frames``: frames the device numbered (in every report it made, plus those an
    overflow skipped); ``*_frames``: how many of them went with each fault;
    ``corrupted``: corrupt reports on the wire (one sent twice counts twice).
    """

    frames: int = 0
    reports: int = 0
    dropped: int = 0
    dropped_frames: int = 0
    corrupted: int = 0
    corrupted_frames: int = 0
    overflow_frames: int = 0
    duplicated: int = 0
    reordered: int = 0
    garbage: int = 0
    saturations: int = 0
    resets: int = 0
    unplugs: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class SimSource(FrameSource):
    """A virtual skin. ``speed=None`` runs as fast as the reader reads (``reports_per_read``
    reports per read); otherwise frames become available at ``rate × speed`` on ``clock``."""

    scheme = "sim"

    def __init__(
        self,
        material: int = 0,
        seed: int = 0,
        *,
        skin: int = 0,
        geometry: SensorGeometry | None = None,
        speed: float | None = 1.0,
        faults: str | FaultPlan = "",
        framing: Literal["hid", "bulk"] = "hid",
        downtime: float = 0.5,
        generator: FrameGenerator | None = None,
        reports_per_read: int = 16,
        serial: str | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        **common: Any,
    ) -> None:
        geometry = geometry or SensorGeometry()
        if framing not in ("hid", "bulk"):
            raise ConfigError(f"sim:// framing must be 'hid' or 'bulk', got {framing!r}")
        if speed is not None and not speed > 0:
            raise ConfigError(f"sim:// speed must be positive or None (max), got {speed}")
        if downtime < 0 or reports_per_read < 1:
            raise ConfigError("sim:// needs downtime >= 0 and reports_per_read >= 1")
        self.material: int | None = None
        self.material_name: str | None = None  # None with a caller's own generator
        if generator is None:
            stream = SweepStream(material, seed, geometry, skin=skin)
            self.material, self.material_name = material, stream.material_info.name
            generator = stream.read
        self.plan = faults if isinstance(faults, FaultPlan) else FaultPlan.parse(faults)
        self.firmware = SimFirmware(
            geometry, generator, seed=seed, serial=serial or f"SIM{material:02d}{seed % 1000:03d}",
            framing=framing,
        )
        self.framing = "stream" if framing == "bulk" else "reports"
        self.speed = speed
        self.downtime = downtime
        self.reports_per_read = reports_per_read
        self._rng = np.random.default_rng([seed, 0xFA17])
        self._index = 0  # reports produced so far (fault schedule index)
        self._held: bytes | None = None  # a report being reordered
        self._unplugged = False
        self._up_at = 0.0
        self.injected = SimCounters()
        super().__init__(geometry, clock=clock, sleep=sleep, **common)
        self._restart_clock()

    @classmethod
    def from_url(cls, url: SourceURL, **options: Any) -> SimSource:
        url.check_keys({"material", "seed", "skin", "rate", "rows", "cols", "bits", "speed",
                        "faults", "framing", "downtime", "reconnect"})
        geometry = SensorGeometry(
            rows=url.get_int("rows", 4), cols=url.get_int("cols", 4),
            rate_hz=url.get_float("rate", 750.0), adc_bits=url.get_int("bits", 8),
        )
        kwargs: dict[str, Any] = {
            "material": url.get_int("material", 0), "seed": url.get_int("seed", 0),
            "skin": url.get_int("skin", 0),
            "geometry": geometry, "speed": url.get_speed(1.0), "faults": url.get("faults", ""),
            "framing": url.get("framing", "hid"), "downtime": url.get_float("downtime", 0.5),
            "reconnect": url.get_bool("reconnect", False),
        }
        kwargs.update(options)
        return cls(**kwargs)

    @property
    def info(self) -> DeviceInfo:
        return self.firmware.info()

    def _restart_clock(self) -> None:
        self._t0 = self._clock()
        self._produced = 0  # frames made available since _t0

    def _hit(self, kind: str, index: int) -> bool:
        if index in self.plan.at.get(kind, ()):
            return True
        p = self.plan.rates.get(kind, 0.0)
        return p > 0.0 and bool(self._rng.random() < p)

    def _due_reports(self, timeout: float | None) -> int:
        if self.speed is None:
            return self.reports_per_read
        fpr = self.firmware.fpr
        pace = self.geometry.rate_hz * self.speed
        while True:
            now = self._clock()
            # the epsilon keeps float rounding from leaving a frame "almost due" forever
            due = int((now - self._t0) * pace + 1e-6) - self._produced
            if due >= fpr:
                k = due // fpr
                if k > MAX_BACKLOG_REPORTS:  # the reader fell behind: the device buffer overflowed
                    skipped = (k - MAX_BACKLOG_REPORTS) * fpr
                    self.firmware.skip(skipped)
                    self.injected.frames += skipped
                    self.injected.overflow_frames += skipped
                    self._produced += skipped
                    k = MAX_BACKLOG_REPORTS
                return k
            wait = self._t0 + (self._produced + fpr) / pace - now
            if timeout is not None and wait > timeout:
                self._sleep(max(0.0, timeout))
                return 0
            self._sleep(max(0.0, wait))

    def _read_raw(self, timeout: float | None) -> RawChunk:
        if self._unplugged:
            raise DeviceDisconnectedError("sim:// skin unplugged")
        k = self._due_reports(timeout)
        out: list[bytes] = []
        fw = self.firmware
        c = self.injected
        for _ in range(k):
            i = self._index
            self._index += 1
            self._produced += fw.fpr
            if self._hit("unplug", i):
                self._unplugged = True
                self._up_at = self._clock() + self.downtime
                c.unplugs += 1
                break
            if self._hit("reset", i):
                fw.boot()
                c.resets += 1
            if self._hit("saturate", i):
                fw.saturate(SATURATION_FRAMES)
                c.saturations += 1
            seq = fw.seq
            report = fw.next_report()
            n = fw.seq - seq
            c.reports += 1
            c.frames += n
            if self._hit("drop", i):
                c.dropped += 1
                c.dropped_frames += n
                continue
            corrupt = self._hit("corrupt", i)
            if corrupt:
                report = self._corrupt(report)
                c.corrupted += 1
                c.corrupted_frames += n
            if self._hit("garbage", i):
                c.garbage += 1
                out.append(self._rng.integers(0, 256, int(self._rng.integers(1, 40)), np.uint8)
                           .tobytes())
            if self._held is not None:
                out.extend([report, self._held])
                self._held = None
                continue
            if self._hit("reorder", i):
                c.reordered += 1
                self._held = report
                continue
            out.append(report)
            if self._hit("dup", i):
                c.duplicated += 1
                c.corrupted += corrupt  # a corrupt report sent twice: two on the wire
                out.append(report)
        if not out and self._unplugged:
            raise DeviceDisconnectedError("sim:// skin unplugged")
        if self.framing == "stream":
            return b"".join(out)
        return out

    def _corrupt(self, report: bytes) -> bytes:
        buf = bytearray(report)
        # only the meaningful bytes: HID padding after the CRC is ignored by any reader
        size = len(buf) if self.firmware.framing == "bulk" else min(len(buf), self._used_bytes())
        flips: dict[int, int] = {}
        last = 0
        for _ in range(int(self._rng.integers(1, 4))):
            at, last = int(self._rng.integers(size)), int(self._rng.integers(1, 256))
            flips[at] = flips.get(at, 0) ^ last
        # Two flips of one byte can cancel: the report would be counted corrupt yet arrive
        # intact, and the books (injected.frames against what was decoded) would not add up.
        for at, mask in flips.items():
            buf[at] ^= mask or last
        return bytes(buf)

    def _used_bytes(self) -> int:
        fw = self.firmware
        return report_size(fw.fmt, fw.fpr, self.geometry.taxels)

    def _reconnect(self) -> bool:
        if self._clock() < self._up_at:
            return False
        self._unplugged = False
        if self._held is not None:  # a report held back for reordering never arrives
            self.injected.dropped += 1
            self.injected.dropped_frames += self.firmware.fpr
            self._held = None
        self.firmware.boot()  # it lost bus power: a fresh boot
        self._restart_clock()
        return True
