"""The one interface every frame source honours, and the work they all share.

A backend implements three small private methods (the python-can pattern):
``_read_raw(timeout)`` returns HID reports (``framing = "reports"``) or bulk
bytes (``framing = "stream"``), empty on timeout, and raises
:class:`DeviceDisconnectedError` when the device goes away; ``_reconnect()``
tries once to get it back; ``_close_raw()`` releases it. The base decodes,
counts, applies timeouts, reconnects with backoff and accounts the gap.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from types import TracebackType
from typing import Any, ClassVar, Literal, Self

from tactedge.errors import DeviceDisconnectedError, SourceError
from tactedge.frame import FrameBatch
from tactedge.geometry import SensorGeometry
from tactedge.wire.decoder import Decoder, SampleFormat

__all__ = ["EndOfStream", "FrameSource", "SourceCounters"]

log = logging.getLogger(__name__)

RawChunk = list[bytes] | bytes


class EndOfStream(Exception):
    """Raised by ``_read_raw`` of a finite source (replay) when nothing is left."""


@dataclass(frozen=True)
class SourceCounters:
    """A snapshot of a source's counters. ``corrupt`` = ``crc_errors + malformed``."""

    frames: int = 0
    reports: int = 0
    crc_errors: int = 0
    malformed: int = 0
    wrong_layout: int = 0
    relearns: int = 0
    lost: int = 0
    gaps: int = 0
    duplicates: int = 0
    late: int = 0
    resets: int = 0
    overruns: int = 0
    saturated: int = 0
    garbage_bytes: int = 0
    disconnects: int = 0
    reconnects: int = 0
    timeouts: int = 0

    @property
    def corrupt(self) -> int:
        return self.crc_errors + self.malformed

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class FrameSource:
    """A skin, real or virtual: a context manager and an iterator of :class:`FrameBatch`.

    ``reconnect``: on disconnect, retry with exponential backoff from
    ``backoff`` up to ``backoff_max`` seconds (so a returning device is picked
    up within ``backoff_max`` of its return), mark the gap in ``lost_before``,
    and go on; give up after ``reconnect_timeout`` seconds (``None``: never).
    ``clock``/``sleep`` are injectable so tests run on a fake clock.
    """

    scheme: ClassVar[str] = ""
    framing: Literal["reports", "stream"] = "reports"  # what _read_raw returns

    def __init__(
        self,
        geometry: SensorGeometry,
        *,
        reconnect: bool = False,
        reconnect_timeout: float | None = None,
        backoff: float = 0.05,
        backoff_max: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.geometry = geometry
        self.reconnect = reconnect
        self.reconnect_timeout = reconnect_timeout
        self._backoff = (backoff, backoff_max)
        self._clock = clock
        self._sleep = sleep
        self._decoder = Decoder(geometry.taxels, SampleFormat.for_bits(geometry.adc_bits))
        self._closed = False
        self._exhausted = False
        self._down_since: float | None = None
        self._retry_at = 0.0
        self._delay = backoff
        self._extra = {"disconnects": 0, "reconnects": 0, "timeouts": 0}
        # called with (t_host, raw chunk) for every read: `tactedge record --capture` uses it
        self.tap: Callable[[float, RawChunk], None] | None = None

    # -- backend hooks ------------------------------------------------------------------

    def _read_raw(self, timeout: float | None) -> RawChunk:
        raise NotImplementedError

    def _reconnect(self) -> bool:
        """Try once to reopen the device; ``False`` if it is not back yet."""
        return False

    def _close_raw(self) -> None:
        pass

    # -- public -------------------------------------------------------------------------

    @property
    def counters(self) -> SourceCounters:
        return SourceCounters(**self._decoder.counters.as_dict(), **self._extra)

    @property
    def restarts(self) -> int:
        """Device resets plus reconnects so far: a consumer that keeps state about the
        skin itself (the baseline tracker) starts over when this grows. Cheap enough to
        read every batch, unlike :attr:`counters` (a snapshot of every counter)."""
        return self._decoder.counters.resets + self._extra["reconnects"]

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def exhausted(self) -> bool:
        """A finite source (replay) has delivered everything."""
        return self._exhausted

    @property
    def connected(self) -> bool:
        return self._down_since is None

    def read(self, timeout: float | None = None) -> FrameBatch:
        """The next frames; an empty batch when ``timeout`` seconds pass without any.

        ``timeout=None`` waits until frames arrive (or the stream ends). A source
        closed from another thread meanwhile stops: this call returns an empty batch
        and never reconnects (or restarts the device) after the close.
        """
        if self._closed:
            raise SourceError(f"{self.scheme}:// source is closed")
        deadline = None if timeout is None else self._clock() + max(0.0, timeout)
        while not self._exhausted and not self._closed:
            now = self._clock()
            if self._down_since is not None and not self._try_reconnect(now):
                wake = self._retry_at if deadline is None else min(self._retry_at, deadline)
                if deadline is not None and now >= deadline:
                    break
                self._sleep(max(0.0, wake - now))
                continue
            remaining = None if deadline is None else max(0.0, deadline - now)
            try:
                raw = self._read_raw(remaining)
            except DeviceDisconnectedError:
                if self._closed:
                    break  # closed under us: the backend's handle is gone, not the device
                self._on_disconnect()
                continue
            except EndOfStream:
                self._exhausted = True
                break
            t_host = self._clock()
            if self.tap is not None and raw:
                self.tap(t_host, raw)
            if isinstance(raw, list):
                batch = self._decoder.feed_reports(raw, t_host)
            else:
                batch = self._decoder.feed_stream(raw, t_host)
            if len(batch):
                return batch
            if deadline is not None and self._clock() >= deadline:
                break
        if not self._exhausted and not self._closed:
            self._extra["timeouts"] += 1
        return self._empty()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close_raw()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __iter__(self) -> Iterator[FrameBatch]:
        while not self._closed and not self._exhausted:
            batch = self.read(None)
            if len(batch):
                yield batch

    def __repr__(self) -> str:
        g = self.geometry
        return f"<{type(self).__name__} {g.rows}x{g.cols} @ {g.rate_hz:g} Hz>"

    # -- shared machinery ---------------------------------------------------------------

    def _empty(self) -> FrameBatch:
        fmt = SampleFormat.for_bits(self.geometry.adc_bits)
        return FrameBatch.empty(self.geometry.taxels, fmt.dtype)

    def _on_disconnect(self) -> None:
        self._extra["disconnects"] += 1
        self._decoder.mark_gap()
        if not self.reconnect:
            raise DeviceDisconnectedError(
                f"the {self.scheme}:// device disconnected; open it with reconnect=True "
                "to wait for it and resume"
            )
        log.warning("%r disconnected; retrying every <= %.2g s", self, self._backoff[1])
        now = self._clock()
        self._down_since = now
        self._retry_at = now
        self._delay = self._backoff[0]

    def _try_reconnect(self, now: float) -> bool:
        assert self._down_since is not None
        if now < self._retry_at:
            return False
        if self.reconnect_timeout is not None and now - self._down_since > self.reconnect_timeout:
            raise DeviceDisconnectedError(
                f"the {self.scheme}:// device did not come back within "
                f"{self.reconnect_timeout:g} s"
            )
        if self._closed:
            return False
        if self._reconnect():
            if self._closed:
                # close() ran in another thread while the device was reopened: release
                # what the reconnect just acquired (a STOP to the device, the handle)
                self._close_raw()
                return False
            log.warning("%r reconnected after %.2f s", self, now - self._down_since)
            self._down_since = None
            self._extra["reconnects"] += 1
            return True
        self._retry_at = now + self._delay
        self._delay = min(self._delay * 2, self._backoff[1])
        return False

    @classmethod
    def from_url(cls, url: Any, **options: Any) -> FrameSource:
        raise NotImplementedError
