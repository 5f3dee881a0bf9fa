"""What the daemon says about itself: the hello line, status periods, the status line.

:class:`StatusBoard` keeps what a status period measures (frame and window rates,
inference and end-to-end latency) and the skin's connection, and builds from them
the ``hello`` event every client gets on connect, the body of a ``status`` event and
reply, and the one line the service manager shows (``STATUS=``). Publishing a period
stays with the serving loop (:meth:`~tactedge.daemon.service.Service._publish_status`),
which owns when it happens.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

import numpy as np

from tactedge._version import __version__
from tactedge.daemon import protocol
from tactedge.daemon.host import ServiceHost
from tactedge.daemon.metrics import MetricsFile

__all__ = ["StatusBoard"]

# the service's log, whichever of its parts writes the line
log = logging.getLogger("tactedge.daemon.service")

_LATENCY_SAMPLES = 20_000  # per status period, at most (memory bound at any frame rate)


def _pct(values: deque[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None}
    a = np.fromiter(values, np.float64, len(values))
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": round(float(p50), 4), "p99": round(float(p99), 4)}


def _baseline_status(tracker: Any) -> dict[str, Any] | None:
    """The stream's baseline tracker as the status shows it (None: the model asks for none):
    each taxel's drift from the bundle's reference in raw digits, its state, whether its
    start-up calibration is still to come, and its counters."""
    if tracker is None:
        return None
    return {"drift": [round(float(v), 3) for v in tracker.drift], "state": tracker.state,
            "calibrating": tracker.acquired < tracker.acquire_blocks, **tracker.counters()}


class StatusBoard:
    """The status of the service ``host``, running since ``started`` (monotonic)."""

    def __init__(self, host: ServiceHost, started: float, metrics: MetricsFile) -> None:
        self._host = host
        self.started = started
        self.metrics = metrics
        self._inf: deque[float] = deque(maxlen=_LATENCY_SAMPLES)
        self._e2e: deque[float] = deque(maxlen=_LATENCY_SAMPLES)
        self._last_period: dict[str, Any] = {}
        self._connected = True
        self._down_since: float | None = None
        self._period_start = started
        self._period_frames = 0
        self._period_preds = 0

    def hello(self) -> bytes:
        """The ``hello`` event, as the model and the skin are now."""
        h = self._host
        g = h.source.geometry
        return protocol.encode({
            "event": "hello",
            "protocol": protocol.PROTOCOL_VERSION,
            "daemon": __version__,
            "pid": os.getpid(),
            # the classifier's: a reload is geometry-checked, so the stream takes it too
            "model": protocol.model_info(h.clf.bundle),
            "source": {"url": h.cfg.source, "geometry": {
                "rows": g.rows, "cols": g.cols, "rate_hz": g.rate_hz, "adc_bits": g.adc_bits}},
            "stride": h.stride(),
            "fuse": h.cfg.fuse,
            "status_period_s": h.cfg.status_period,
            "events": list(protocol.DEFAULT_EVENTS),
            "probabilities": False,
        })

    # -- what a period measures --------------------------------------------------------

    def start_period(self, now: float) -> None:
        """The first period begins (the serving loop starts)."""
        self._period_start = now
        self._period_frames = 0
        self._period_preds = 0

    def latency(self, inference_ms: float, end_to_end_ms: float) -> None:
        """One window's latencies (an in-contact prediction)."""
        self._inf.append(inference_ms)
        self._e2e.append(end_to_end_ms)

    def windows(self, n: int) -> None:
        """``n`` more predictions published this period."""
        self._period_preds += n

    def end_period(self, now: float) -> None:
        """Close the period: its rates and latency percentiles, into the metrics too."""
        dt = max(now - self._period_start, 1e-9)
        frames = self._host.stream.stats.frames
        self._last_period = {
            "period_s": round(dt, 4),
            "frame_rate_hz": round((frames - self._period_frames) / dt, 2),
            "prediction_rate_hz": round(self._period_preds / dt, 2),
            "latency_ms": {"inference": _pct(self._inf), "end_to_end": _pct(self._e2e),
                           "windows": len(self._inf)},
        }
        self.metrics.observe_ms(self._inf, self._e2e)
        self._inf.clear()
        self._e2e.clear()
        self._period_start, self._period_frames, self._period_preds = now, frames, 0

    # -- the skin's connection ---------------------------------------------------------

    def connection_changed(self, now: float) -> bool:
        """Has the skin gone or come back since the last look? (Logged once each way.)"""
        connected = self._host.source.connected
        if connected == self._connected:
            return False
        self._connected = connected
        self._down_since = None if connected else now
        if connected:
            log.warning("the skin is back")
        else:
            log.warning("the skin is unplugged; waiting for it (the service keeps running)")
        return True

    # -- what is told ------------------------------------------------------------------

    def text(self) -> str:
        h = self._host
        clients = h.server.clients if hasattr(h, "server") else 0
        model = h.clf.bundle.digest[:12]
        if not h.source.connected:
            since = 0.0 if self._down_since is None else time.monotonic() - self._down_since
            return (f"skin UNPLUGGED for {since:.0f} s, waiting for it; model {model}; "
                    f"{clients} clients")
        rate = self._last_period.get("prediction_rate_hz")
        rate_text = "" if rate is None else f"{rate:.1f} windows/s; "
        return f"serving; skin connected; {rate_text}model {model}; {clients} clients"

    def body(self, now: float, predictions: int, reloads: Mapping[str, int]) -> dict[str, Any]:
        """The body of a status event or reply."""
        h = self._host
        stats = asdict(h.stream.stats)
        stats.pop("extra", None)
        c = h.server.counters
        source: dict[str, Any] = {"url": h.cfg.source, "connected": h.source.connected,
                                  "counters": h.source.counters.as_dict()}
        injected = getattr(h.source, "injected", None)
        if injected is not None:  # sim://: what the emulator did, the ground truth of a soak
            source["injected"] = injected.as_dict()
        return {
            "uptime_s": round(now - self.started, 3),
            "source": source,
            "stream": stats,
            **self._last_period,
            "clients": {"connected": h.server.clients, **asdict(c)},
            "model": h.clf.bundle.digest,
            "stream_model": h.stream.model.digest,
            "reloads": dict(reloads),
            "fuse": h.cfg.fuse,
            "predictions": predictions,
            "baseline": _baseline_status(h.stream.tracker),
            "scheduling": h.scheduling.to_dict(),
        }
