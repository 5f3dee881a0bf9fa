"""``replay://PATH[?speed=1.0|max]`` — play a recorded session back through the decoder.

PATH is a raw capture (``tactedge record --capture``, ``.tecap``): its bytes are
decoded again, with their original timing (``speed=1.0``, or faster/slower) or
as fast as the reader reads (``speed=max``). PATH may also be a tactedge dataset
(``tactedge record --out``): its windows are replayed as frames at the
geometry's rate, with a gap marked between windows (they are not contiguous).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np

from tactedge.data import load_dataset
from tactedge.errors import ConfigError, SourceError
from tactedge.geometry import SensorGeometry
from tactedge.sources import SourceURL
from tactedge.sources.base import EndOfStream, FrameSource, RawChunk
from tactedge.sources.tecap import BULK, MAGIC, read_capture
from tactedge.wire.decoder import SampleFormat, encode_report, frames_per_report
from tactedge.wire.layouts import device_info_problem, period_us_for

__all__ = ["ReplaySource"]

_BATCH = 64  # records per read at speed=max


class ReplaySource(FrameSource):
    scheme = "replay"

    def __init__(self, path: str | Path, *, speed: float | None = 1.0,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, **common: Any) -> None:
        self.path = Path(path)
        if speed is not None and not speed > 0:
            raise ConfigError(f"replay:// speed must be positive or None (max), got {speed}")
        self.speed = speed
        if not self.path.is_file():
            raise SourceError(f"replay://{self.path}: no such file")
        with open(self.path, "rb") as f:
            magic = f.read(len(MAGIC))
        self._pending: tuple[float, int, bytes] | None = None
        if magic == MAGIC:
            self.header, self._records = read_capture(self.path)
            geometry = SensorGeometry.from_dict(self.header["geometry"])
            self._windows: Iterator[Any] | None = None
        else:
            ds = load_dataset(self.path)
            self.header = {"format": "tactedge-dataset", "meta": ds.meta}
            geometry = ds.geometry
            fmt = SampleFormat.for_bits(geometry.adc_bits)
            problem = device_info_problem(geometry, frames_per_report(geometry.taxels, fmt), 1)
            if problem is not None:  # its windows travel as protocol-v1 reports
                raise SourceError(f"replay://{self.path}: protocol v1 cannot carry this "
                                  f"dataset's frames: {problem}")
            self._records = iter(())
            self._windows = iter(ds.windows())
        self._seq = 0
        self.framing = "stream" if self.header.get("framing") == "stream" else "reports"
        super().__init__(geometry, clock=clock, sleep=sleep, **common)
        self._t0 = self._clock()

    @classmethod
    def from_url(cls, url: SourceURL, **options: Any) -> ReplaySource:
        url.check_keys({"speed"})
        if not url.target:
            raise ConfigError("replay:// needs a path, e.g. replay://session.tecap")
        kwargs: dict[str, Any] = {"speed": url.get_speed(1.0)}
        kwargs.update(options)
        return cls(url.target, **kwargs)

    def _read_raw(self, timeout: float | None) -> RawChunk:
        if self._windows is not None:
            return self._next_window()
        if self.speed is None:
            chunk = list(islice(self._records, _BATCH))
            if not chunk:
                raise EndOfStream
            return self._pack(chunk)
        first = self._pending or next(self._records, None)
        self._pending = None
        if first is None:
            raise EndOfStream
        wait = self._t0 + first[0] / self.speed - self._clock()
        if wait > 0:
            if timeout is not None and wait > timeout:
                self._pending = first
                self._sleep(timeout)
                return []
            self._sleep(wait)
        chunk = [first]
        now = self._clock()
        for rec in self._records:  # everything else already due goes in the same read
            if self._t0 + rec[0] / self.speed > now or len(chunk) >= _BATCH:
                self._pending = rec
                break
            chunk.append(rec)
        return self._pack(chunk)

    @staticmethod
    def _pack(chunk: list[tuple[float, int, bytes]]) -> RawChunk:
        if chunk[0][1] == BULK:
            return b"".join(data for _, _, data in chunk)
        return [data for _, _, data in chunk]

    def _next_window(self) -> RawChunk:
        assert self._windows is not None
        window = next(self._windows, None)
        if window is None:
            raise EndOfStream
        frames = np.asarray(window)
        if self._seq:
            self._decoder.mark_gap()  # windows of a dataset are not contiguous in time
        fmt = SampleFormat.for_bits(self.geometry.adc_bits)
        fpr = frames_per_report(self.geometry.taxels, fmt)
        period = period_us_for(self.geometry.rate_hz)
        reports = []
        for i in range(0, len(frames), fpr):
            part = frames[i : i + fpr]
            reports.append(encode_report(self._seq, self._seq * period, part, boot_id=1,
                                         period_us=period, fmt=fmt))
            self._seq += len(part)
        if self.speed is not None:
            self._sleep(len(frames) / (self.geometry.rate_hz * self.speed))
        return reports
