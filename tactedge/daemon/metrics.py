"""The daemon's counters and latency histograms in the Prometheus text format.

Written as a node_exporter *textfile* (``--metrics-file PATH.prom``): every status
period the serving loop renders what its status event says, plus two cumulative
histograms, and replaces the file atomically (a temporary file in the same folder,
then ``rename``), so the textfile collector reads the previous file or the new one,
never half of one. A file needs no socket, so it works under the unit's
``IPAddressDeny=any``; ``tactedge metrics`` serves the same file over HTTP for setups
that scrape (``docs/daemon.md``, *Metrics*).

Names follow the Prometheus conventions: a ``tactedge_`` prefix, base units in the
name (``_seconds``), ``_total`` on counters, one metric per counter of the source,
the stream and the clients (the status event's fields, ``docs/daemon-protocol.md``
§4.3), labels only where a sum over them means something (``result`` of reloads).

No fsync: a metrics file is rebuilt every period, and losing the last one to a power
cut loses nothing a scrape would not see again a second later.
"""

from __future__ import annotations

import logging
import math
import os
import re
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from tactedge._atomic import check_writable
from tactedge._version import __version__
from tactedge.daemon.scheduling import background

__all__ = ["LATENCY_BUCKETS_S", "MetricsFile", "render"]

log = logging.getLogger(__name__)

# Upper bounds (s) of the latency histograms: from the C core's sub-millisecond
# windows to a model that misses a 750 Hz skin's 100 ms stride by far.
LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03,
                     0.05, 0.1, 0.25, 0.5, 1.0)

# Counters whose status name is not already the Prometheus one.
_RENAMED = {"lost": "lost_frames"}
_HELP_SOURCE = {
    "frames": "Frames decoded from the skin.",
    "lost_frames": "Frames the skin numbered that never arrived (sequence gaps).",
    "crc_errors": "Reports refused for a bad checksum.",
    "malformed": "Reports refused as malformed.",
    "disconnects": "Times the skin went away (unplugged, USB errors).",
    "reconnects": "Times the skin came back.",
}
_NAME_OK = re.compile(r"[^a-zA-Z0-9_]")


class Histogram:
    """A cumulative histogram of seconds: ``observe`` many, render as Prometheus buckets."""

    def __init__(self, bounds: tuple[float, ...] = LATENCY_BUCKETS_S) -> None:
        self.bounds = bounds
        self.counts = [0] * (len(bounds) + 1)  # the last: above every bound (+Inf only)
        self.count = 0
        self.sum = 0.0

    def observe_ms(self, values_ms: Iterable[float]) -> None:
        bounds = self.bounds
        for v in values_ms:
            if not math.isfinite(v):
                continue
            s = v / 1e3
            i = 0
            while i < len(bounds) and s > bounds[i]:
                i += 1
            self.counts[i] += 1
            self.count += 1
            self.sum += s

    def lines(self, name: str, help_: str) -> list[str]:
        out = [f"# HELP {name} {help_}", f"# TYPE {name} histogram"]
        acc = 0
        for bound, n in zip(self.bounds, self.counts, strict=False):
            acc += n
            out.append(f'{name}_bucket{{le="{bound:g}"}} {acc}')
        out.append(f'{name}_bucket{{le="+Inf"}} {self.count}')
        out.append(f"{name}_sum {self.sum:.9g}")
        out.append(f"{name}_count {self.count}")
        return out


def _metric(name: str) -> str:
    return _NAME_OK.sub("_", name)


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _counters(out: list[str], prefix: str, counters: Mapping[str, Any],
              helps: Mapping[str, str], what: str) -> None:
    for key in sorted(counters):
        value = counters[key]
        if isinstance(value, bool) or not isinstance(value, int):
            continue
        base = _metric(_RENAMED.get(key, key))
        name = f"{prefix}_{base}_total"
        out.append(f"# HELP {name} {helps.get(base, f'{what}: {key} (cumulative).')}")
        out.append(f"# TYPE {name} counter")
        out.append(f"{name} {value}")


def _gauge(out: list[str], name: str, help_: str, value: float, labels: str = "") -> None:
    out += [f"# HELP {name} {help_}", f"# TYPE {name} gauge", f"{name}{labels} {float(value)!r}"]


def render(status: Mapping[str, Any], inference: Histogram, end_to_end: Histogram,
           start_time: float) -> str:
    """The Prometheus text exposition of one status body (§4.3) and the histograms."""
    out: list[str] = []
    _gauge(out, "tactedge_build_info", "The daemon's version (always 1).", 1,
           f'{{version="{_escape(__version__)}"}}')
    _gauge(out, "tactedge_start_time_seconds", "When the daemon started, Unix time.",
           start_time)
    source = status.get("source", {})
    _gauge(out, "tactedge_source_connected", "1 while the skin is connected, 0 unplugged.",
           1 if source.get("connected") else 0)
    _counters(out, "tactedge_source", source.get("counters", {}), _HELP_SOURCE,
              "Skin source counter")
    _counters(out, "tactedge_stream", status.get("stream", {}), {},
              "Classifier stream counter")
    clients = dict(status.get("clients", {}))
    _gauge(out, "tactedge_clients", "Clients connected to the socket now.",
           clients.pop("connected", 0))
    _counters(out, "tactedge_clients", clients, {}, "Socket clients counter")
    out += ["# HELP tactedge_reloads_total Model reloads by result (ok, failed, superseded).",
            "# TYPE tactedge_reloads_total counter"]
    for result, n in sorted(status.get("reloads", {}).items()):
        out.append(f'tactedge_reloads_total{{result="{_escape(result)}"}} {n}')
    out += ["# HELP tactedge_predictions_total Prediction events published (the last seq).",
            "# TYPE tactedge_predictions_total counter",
            f"tactedge_predictions_total {int(status.get('predictions', 0))}"]
    _gauge(out, "tactedge_model_info", "The model being served (always 1).", 1,
           f'{{digest="{_escape(str(status.get("model", "")))}"}}')
    for key, name, help_ in (("frame_rate_hz", "tactedge_frame_rate_hertz",
                              "Frames per second over the last status period."),
                             ("prediction_rate_hz", "tactedge_prediction_rate_hertz",
                              "Windows per second over the last status period.")):
        if status.get(key) is not None:
            _gauge(out, name, help_, float(status[key]))
    out += inference.lines("tactedge_inference_seconds",
                           "Model time per classified window.")
    out += end_to_end.lines("tactedge_prediction_latency_seconds",
                            "From a window's last frame arriving from the skin to its "
                            "prediction queued for the clients (classified windows).")
    return "\n".join(out) + "\n"


class MetricsFile:
    """The textfile the serving loop rewrites every status period (``path`` None: off).

    A folder that cannot take the file is refused at start (ConfigError); a write
    that fails later (a full disk) is logged once and retried next period, never a
    reason to stop serving. With ``background``, :meth:`write` only renders the text
    (tens of microseconds) and a thread of its own replaces the file: the file system
    (milliseconds on a busy SD card) never holds up the serving loop; a text not yet
    written when the next comes is replaced by it."""

    def __init__(self, path: str | os.PathLike[str] | None, start_time: float,
                 background: bool = False) -> None:
        self.path = None if path is None else check_writable(path, force=True,
                                                              what="--metrics-file")
        self.start_time = start_time
        self.inference = Histogram()
        self.end_to_end = Histogram()
        self.writes = 0
        self._failing = False
        self._pending: str | None = None
        self._cond = threading.Condition()
        if background and self.path is not None:
            threading.Thread(target=self._writer, name="tactedge-metrics", daemon=True).start()
        self._background = background

    def observe_ms(self, inference: Iterable[float], end_to_end: Iterable[float]) -> None:
        """Fold one period's classified windows into the histograms."""
        if self.path is not None:
            self.inference.observe_ms(inference)
            self.end_to_end.observe_ms(end_to_end)

    def write(self, status: Mapping[str, Any]) -> None:
        if self.path is None:
            return
        text = render(status, self.inference, self.end_to_end, self.start_time)
        if not self._background:
            self._replace(self.path, text)
            return
        with self._cond:
            self._pending = text
            self._cond.notify()

    def _writer(self) -> None:
        assert self.path is not None
        background("tactedge-metrics")
        while True:
            with self._cond:
                while self._pending is None:
                    self._cond.wait()
                text, self._pending = self._pending, None
            self._replace(self.path, text)

    def _replace(self, path: Path, text: str) -> None:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # not *.prom
        try:
            tmp.write_text(text, encoding="utf-8")
            os.chmod(tmp, 0o644)  # node_exporter runs as its own account
            os.replace(tmp, path)
        except OSError as exc:
            if not self._failing:
                log.warning("cannot write the metrics file %s: %s (retrying every period)",
                            path, exc.strerror or exc)
            self._failing = True
            tmp.unlink(missing_ok=True)
            return
        if self._failing:
            log.warning("the metrics file %s is written again", path)
        self._failing = False
        self.writes += 1
