"""What ``/diagnostics`` says about the daemon: the OK / WARN / ERROR rules, without ROS.

The bridge turns each ``status`` event of the daemon (``docs/daemon-protocol.md``
§4.3) into one ``diagnostic_msgs/DiagnosticStatus``; this module decides its level,
message and values, so the rules are tested where ROS 2 is not installed.

The rules (``docs/ros.md``), first match wins:

ERROR
  the daemon is unreachable or stopping, or its last status is older than
  :data:`STALE_PERIODS` status periods; or the skin is unplugged
  (``source.connected`` false).
WARN
  since the previous status: frames were lost or reports were corrupt on the
  wire, events were dropped for a slow client, a reload was refused; or the skin
  is connected but sent no frame over the last period; or the window latency p99
  is above one stride of the skin (the daemon cannot keep up); or the model
  carries warnings (``model.warnings`` of hello, e.g. saturating int8 kernels).
OK
  otherwise.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["ERROR", "OK", "STALE", "STALE_PERIODS", "WARN", "Assessment", "assess", "unreachable"]

# The byte values of diagnostic_msgs/DiagnosticStatus.level.
OK, WARN, ERROR, STALE = 0, 1, 2, 3
# A status older than this many periods means the daemon is gone (or wedged).
STALE_PERIODS = 2.5

Status = Mapping[str, Any]


@dataclass(frozen=True)
class Assessment:
    level: int
    message: str
    values: tuple[tuple[str, str], ...] = ()


def _delta(now: Status, before: Status | None, *path: str) -> int:
    def get(doc: Status | None) -> int:
        cur: Any = doc
        for key in path:
            if not isinstance(cur, Mapping):
                return 0
            cur = cur.get(key, 0)
        return int(cur) if isinstance(cur, int | float) else 0

    return get(now) - get(before) if before is not None else 0


def _ms(v: Any) -> str:
    return "-" if v is None else f"{float(v):.3f}"


def _values(status: Status, hello: Status) -> tuple[tuple[str, str], ...]:
    src = status.get("source", {})
    c = src.get("counters", {})
    lat = status.get("latency_ms", {})
    e2e, inf = lat.get("end_to_end", {}), lat.get("inference", {})
    clients = status.get("clients", {})
    return (
        ("skin", str(src.get("url", ""))),
        ("skin connected", str(bool(src.get("connected")))),
        ("frames", str(c.get("frames", 0))),
        ("lost frames", str(c.get("lost", 0))),
        ("corrupt reports", str(c.get("crc_errors", 0) + c.get("malformed", 0))),
        ("frame rate (Hz)", str(status.get("frame_rate_hz", "-"))),
        ("prediction rate (Hz)", str(status.get("prediction_rate_hz", "-"))),
        ("predictions", str(status.get("predictions", 0))),
        ("latency p50 (ms)", _ms(e2e.get("p50"))),
        ("latency p99 (ms)", _ms(e2e.get("p99"))),
        ("inference p50 (ms)", _ms(inf.get("p50"))),
        ("inference p99 (ms)", _ms(inf.get("p99"))),
        ("model", str(status.get("model", ""))),
        ("clients", str(clients.get("connected", 0))),
        ("dropped events", str(clients.get("dropped_events", 0))),
        ("reloads failed", str(status.get("reloads", {}).get("failed", 0))),
        ("uptime (s)", str(status.get("uptime_s", 0))),
        ("daemon", f"{hello.get('daemon', '?')} pid {hello.get('pid', '?')}"),
    )


def assess(status: Status, previous: Status | None, hello: Status) -> Assessment:
    """The level of one status body, given the one before it (None: the first of a daemon)."""
    values = _values(status, hello)
    src = status.get("source", {})
    if not src.get("connected", False):
        return Assessment(ERROR, "skin unplugged; the daemon waits for it", values)
    warn: list[str] = []
    lost = _delta(status, previous, "source", "counters", "lost")
    corrupt = (_delta(status, previous, "source", "counters", "crc_errors")
               + _delta(status, previous, "source", "counters", "malformed"))
    if lost > 0:
        warn.append(f"{lost} frames lost")
    if corrupt > 0:
        warn.append(f"{corrupt} corrupt reports")
    dropped = _delta(status, previous, "clients", "dropped_events")
    if dropped > 0:
        warn.append(f"{dropped} events dropped for slow clients")
    refused = _delta(status, previous, "reloads", "failed")
    if refused > 0:
        warn.append(f"{refused} reloads refused")
    if status.get("frame_rate_hz") == 0:
        warn.append("no frames from the skin")
    p99 = status.get("latency_ms", {}).get("end_to_end", {}).get("p99")
    geometry = hello.get("source", {}).get("geometry", {})
    rate, stride = geometry.get("rate_hz"), hello.get("stride")
    if p99 is not None and rate and stride and p99 > 1e3 * stride / rate:
        warn.append(f"latency p99 {p99:.1f} ms is above one stride ({1e3 * stride / rate:.1f} ms)")
    model_warnings = hello.get("model", {}).get("warnings", [])
    if model_warnings:
        warn.append(f"model warning: {model_warnings[0]}")
    if warn:
        return Assessment(WARN, "; ".join(warn), values)
    return Assessment(OK, "serving", values)


def unreachable(why: str, socket: str) -> Assessment:
    """The ERROR the bridge publishes while it has no daemon."""
    return Assessment(ERROR, why, (("socket", socket),))
