"""The /diagnostics rules of ``tactedge ros`` (no ROS needed: they are plain functions)."""

from __future__ import annotations

import copy
import subprocess
import sys
from typing import Any

import pytest

from tactedge.ros.diagnostics import ERROR, OK, WARN, assess, unreachable

HELLO: dict[str, Any] = {"daemon": "0.1.0", "pid": 42, "stride": 75,
                         "source": {"geometry": {"rate_hz": 750.0}},
                         "model": {"warnings": []}}
STATUS: dict[str, Any] = {
    "source": {"url": "sim://", "connected": True,
               "counters": {"frames": 7500, "lost": 0, "crc_errors": 0, "malformed": 0}},
    "frame_rate_hz": 750.0, "prediction_rate_hz": 10.0, "predictions": 100,
    "latency_ms": {"end_to_end": {"p50": 5.0, "p99": 9.0},
                   "inference": {"p50": 4.0, "p99": 8.0}, "windows": 10},
    "clients": {"connected": 1, "dropped_events": 0}, "reloads": {"failed": 0},
    "model": "ab" * 32, "uptime_s": 10.0,
}


def changed(path: str, value: Any, base: dict[str, Any] = STATUS) -> dict[str, Any]:
    doc = copy.deepcopy(base)
    *parents, last = path.split(".")
    cur = doc
    for key in parents:
        cur = cur[key]
    cur[last] = value
    return doc


def test_a_healthy_daemon_is_ok_with_its_figures() -> None:
    a = assess(STATUS, STATUS, HELLO)
    values = dict(a.values)
    assert a.level == OK and a.message == "serving"
    assert values["skin connected"] == "True" and values["frames"] == "7500"
    assert values["latency p99 (ms)"] == "9.000" and values["daemon"] == "0.1.0 pid 42"


def test_an_unplugged_skin_is_an_error() -> None:
    a = assess(changed("source.connected", False), STATUS, HELLO)
    assert a.level == ERROR and "unplugged" in a.message


@pytest.mark.parametrize(("path", "value", "words"), [
    ("source.counters.lost", 3, "3 frames lost"),
    ("source.counters.crc_errors", 2, "2 corrupt reports"),
    ("source.counters.malformed", 1, "1 corrupt reports"),
    ("clients.dropped_events", 5, "5 events dropped"),
    ("reloads.failed", 1, "1 reloads refused"),
    ("frame_rate_hz", 0, "no frames"),
    ("latency_ms.end_to_end.p99", 150.0, "above one stride (100.0 ms)"),
])
def test_trouble_since_the_last_status_is_a_warning(path: str, value: Any, words: str) -> None:
    now = changed(path, value)
    a = assess(now, STATUS, HELLO)
    assert a.level == WARN and words in a.message
    if path not in ("frame_rate_hz", "latency_ms.end_to_end.p99"):
        assert assess(now, now, HELLO).level == OK  # a count that stopped growing is healed


def test_the_first_status_of_a_daemon_has_no_deltas_and_model_warnings_warn() -> None:
    assert assess(changed("source.counters.lost", 9), None, HELLO).level == OK
    hello = {**HELLO, "model": {"warnings": ["int8 kernels saturate on this CPU"]}}
    a = assess(STATUS, STATUS, hello)
    assert a.level == WARN and "saturate" in a.message


def test_no_daemon_is_an_error_that_names_the_socket() -> None:
    a = unreachable("the daemon is stopping", "/run/tactedge/tactedge.sock")
    assert a.level == ERROR and a.values == (("socket", "/run/tactedge/tactedge.sock"),)


def test_the_daemon_and_the_package_never_import_ros() -> None:
    code = ("import sys, tactedge, tactedge.daemon.service, tactedge.commands.daemon, "
            "tactedge.ros.diagnostics, tactedge.commands.ros\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('rclpy', 'std_msgs', 'diagnostic_msgs', 'sensor_msgs', 'rmw'))\n"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    assert out.stdout.strip() == ""
