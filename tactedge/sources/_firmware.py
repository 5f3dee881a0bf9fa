"""A skin firmware emulator: frames from a generator, packed into real protocol-v1 bytes.

It behaves like the firmware described in ``firmware_protocol/PROTOCOL.md``: a
random boot id per power-up, sequence numbers and a µs clock that restart at
boot, the BOOT flag on the first report, SATURATED on reports holding an ADC
maximum, and OVERRUN when its buffer overflowed and frames were skipped.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError
from tactedge.geometry import SensorGeometry
from tactedge.wire.decoder import (
    HID_REPORT_BYTES,
    DeviceInfo,
    Flag,
    SampleFormat,
    encode_report,
    frame_bulk,
    frames_per_report,
    report_size,
)
from tactedge.wire.layouts import device_info_problem, period_us_for

FrameGenerator = Callable[[int], npt.NDArray[Any]]  # n -> [n, T] raw units


class SimFirmware:
    """Emulated device. ``framing="hid"`` gives padded 64-byte input reports (larger when one
    frame does not fit, as on a high-speed endpoint); ``"bulk"`` gives framed bulk bytes."""

    def __init__(
        self,
        geometry: SensorGeometry,
        generator: FrameGenerator,
        *,
        seed: int = 0,
        serial: str = "SIM00000",
        framing: Literal["hid", "bulk"] = "hid",
    ) -> None:
        self.geometry = geometry
        self.generator = generator
        self.framing = framing
        self.serial = serial
        self.fmt = SampleFormat.for_bits(geometry.adc_bits)
        self.fpr = frames_per_report(geometry.taxels, self.fmt)
        problem = device_info_problem(geometry, self.fpr, 1)
        if problem is not None:  # what a real skin's DEVICE_INFO would be refused for
            raise ConfigError(f"no protocol-v1 skin is {geometry.rows}x{geometry.cols} at "
                              f"{geometry.rate_hz:g} Hz, {geometry.adc_bits}-bit: {problem}")
        size = report_size(self.fmt, self.fpr, geometry.taxels)
        self.report_bytes = max(HID_REPORT_BYTES, size)
        self.period_us = period_us_for(geometry.rate_hz)
        self._rng = np.random.default_rng([seed, 0xF1])
        self.boots = 0
        self.boot()

    def boot(self) -> None:
        """Power-up: a new boot id; sequence and clock restart at 0."""
        self.boot_id = int(self._rng.integers(1, 1 << 16))
        self.seq = 0
        self.boots += 1
        self._boot_flag = True
        self._overrun = False
        self._saturate_left = 0

    def info(self) -> DeviceInfo:
        return DeviceInfo(
            serial=self.serial, geometry=self.geometry, frames_per_report=self.fpr,
            boot_id=self.boot_id, streaming=True, bulk=self.framing == "bulk",
        )

    def saturate(self, frames: int) -> None:
        """A hard press: the next ``frames`` frames sit at the ADC maximum on some taxels."""
        self._saturate_left = max(self._saturate_left, frames)
        self._sat_mask = self._rng.random(self.geometry.taxels) < 0.5
        self._sat_mask[self._rng.integers(self.geometry.taxels)] = True

    def skip(self, frames: int) -> None:
        """The host did not read in time: the buffer overflowed and ``frames`` were dropped."""
        if frames > 0:
            self.seq += frames
            self._overrun = True

    def time_us(self, seq: int) -> int:
        return round(seq * 1e6 / self.geometry.rate_hz)

    def next_report(self) -> bytes:
        n = self.fpr
        frames = np.asarray(self.generator(n))
        if frames.shape != (n, self.geometry.taxels):
            want = (n, self.geometry.taxels)
            raise ValueError(f"frame generator gave {frames.shape}, need {want}")
        frames = frames.astype(self.fmt.dtype)
        top = self.geometry.adc_max
        if self._saturate_left > 0:
            k = min(n, self._saturate_left)
            frames[:k, self._sat_mask] = top
            self._saturate_left -= k
        flags = 0
        if self._boot_flag:
            flags |= Flag.BOOT
            self._boot_flag = False
        if self._overrun:
            flags |= Flag.OVERRUN
            self._overrun = False
        if (frames >= top).any():
            flags |= Flag.SATURATED
        report = encode_report(
            self.seq, self.time_us(self.seq), np.minimum(frames, top), boot_id=self.boot_id,
            period_us=self.period_us, flags=flags, fmt=self.fmt,
            pad_to=self.report_bytes if self.framing == "hid" else None,
        )
        self.seq += n
        return frame_bulk(report) if self.framing == "bulk" else report
