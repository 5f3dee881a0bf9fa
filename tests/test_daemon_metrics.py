"""The daemon's Prometheus textfile and ``tactedge metrics``: read back with
prometheus_client's own parser, from a running daemon."""

from __future__ import annotations

import http.client
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from daemon_harness import HANG_S, TINY_SIM, Daemon
from runtime_bundles import write_bundle

from tactedge.commands.metrics import CONTENT_TYPE, make_server
from tactedge.daemon.metrics import LATENCY_BUCKETS_S, Histogram, MetricsFile, render

parser = pytest.importorskip("prometheus_client.parser",
                             reason="prometheus-client is in the dev extra")


def families(text: str) -> dict[str, Any]:
    return {f.name: f for f in parser.text_string_to_metric_families(text)}


def value(fams: dict[str, Any], name: str, **labels: str) -> float:
    """The sample ``name`` (a counter's family is named without its ``_total``)."""
    for fam in fams.values():
        for s in fam.samples:
            if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()):
                return float(s.value)
    raise KeyError(name)


STATUS: dict[str, Any] = {
    "uptime_s": 3.0,
    "source": {"url": "sim://", "connected": False,
               "counters": {"frames": 1500, "lost": 7, "crc_errors": 2, "reconnects": 1}},
    "stream": {"frames": 1490, "windows": 19, "predictions": 17, "no_contact": 2},
    "frame_rate_hz": 750.0, "prediction_rate_hz": 10.0,
    "clients": {"connected": 2, "accepted": 5, "dropped_events": 3},
    "model": "ab" * 32, "reloads": {"ok": 1, "failed": 2, "superseded": 0},
    "predictions": 19,
}


def test_render_follows_the_prometheus_conventions() -> None:
    inf, e2e = Histogram(), Histogram()
    inf.observe_ms([0.3, 4.0, 4.0, 2000.0, float("nan")])
    e2e.observe_ms([1.5])
    fams = families(render(STATUS, inf, e2e, start_time=1.7e9))
    # counters: _total in the exposition, type counter, one per counter of the status
    assert fams["tactedge_source_lost_frames"].type == "counter"
    assert value(fams, "tactedge_source_lost_frames_total") == 7
    assert value(fams, "tactedge_source_frames_total") == 1500
    assert value(fams, "tactedge_stream_predictions_total") == 17
    assert value(fams, "tactedge_clients_dropped_events_total") == 3
    assert value(fams, "tactedge_reloads_total", result="failed") == 2
    assert value(fams, "tactedge_predictions_total") == 19
    assert fams["tactedge_clients"].type == "gauge" and value(fams, "tactedge_clients") == 2
    assert value(fams, "tactedge_source_connected") == 0
    assert value(fams, "tactedge_model_info", digest="ab" * 32) == 1
    assert value(fams, "tactedge_start_time_seconds") == 1.7e9
    # histograms in seconds, cumulative buckets, +Inf = count; NaN is not observed
    h = fams["tactedge_inference_seconds"]
    assert h.type == "histogram"
    buckets = {s.labels["le"]: s.value for s in h.samples if s.name.endswith("_bucket")}
    assert buckets["0.0005"] == 1 and buckets["0.005"] == 3 and buckets["1"] == 3
    assert buckets["+Inf"] == 4 == value(fams, "tactedge_inference_seconds_count")
    assert value(fams, "tactedge_inference_seconds_sum") == pytest.approx(2.0083)
    assert len(buckets) == len(LATENCY_BUCKETS_S) + 1
    assert value(fams, "tactedge_prediction_latency_seconds_count") == 1
    for name, fam in fams.items():
        assert name.startswith("tactedge_") and fam.documentation, name


def test_a_failed_write_is_retried_and_never_leaves_a_partial_file(tmp_path: Path) -> None:
    target = tmp_path / "tactedge.prom"
    m = MetricsFile(target, 0.0)
    m.write(STATUS)
    assert m.writes == 1 and value(families(target.read_text()), "tactedge_predictions_total") == 19
    target.unlink()
    target.mkdir()  # os.replace onto a folder fails: logged, the loop goes on
    m.write({**STATUS, "predictions": 20})
    assert m.writes == 1 and sorted(os.listdir(tmp_path)) == ["tactedge.prom"]
    target.rmdir()
    m.write({**STATUS, "predictions": 21})
    assert m.writes == 2 and value(families(target.read_text()), "tactedge_predictions_total") == 21


def test_off_without_a_path_and_a_bad_folder_is_refused_at_start(tmp_path: Path) -> None:
    off = MetricsFile(None, 0.0)
    off.observe_ms([1.0], [1.0])
    off.write(STATUS)
    assert off.writes == 0 and off.inference.count == 0
    tiny = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--metrics-file",
               str(tmp_path / "nowhere" / "t.prom"), wait_ready=False)
    assert d.wait() == 1 and "--metrics-file" in d.log() and "does not exist" in d.log()


@pytest.fixture
def daemon_with_metrics(tmp_path: Path) -> Iterator[tuple[Daemon, Path]]:
    tiny = write_bundle(tmp_path / "m.onnx")
    prom = tmp_path / "textfile" / "tactedge.prom"
    prom.parent.mkdir()
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--status-period", "0.2",
               "--metrics-file", str(prom))
    try:
        yield d, prom
    finally:
        d.stop()


def test_the_running_daemon_writes_what_its_status_says(
        daemon_with_metrics: tuple[Daemon, Path]) -> None:
    d, prom = daemon_with_metrics
    c = d.client()
    first = c.until(lambda e: e["event"] == "status")
    # written by the daemon's own thread after the event: wait for it (a hang guard only)
    end = time.monotonic() + HANG_S
    while not (prom.exists() and value(families(prom.read_text()), "tactedge_predictions_total")
               >= first["predictions"]):
        assert time.monotonic() < end, "no metrics file after a status event"
        c.until(lambda e: e["event"] == "status")
    fams = families(prom.read_text())
    assert value(fams, "tactedge_source_frames_total") >= first["source"]["counters"]["frames"]
    assert value(fams, "tactedge_predictions_total") >= first["predictions"] > 0
    assert value(fams, "tactedge_source_connected") == 1
    assert value(fams, "tactedge_model_info", digest=c.hello["model"]["digest"]) == 1
    assert value(fams, "tactedge_prediction_latency_seconds_count") > 0
    assert os.listdir(prom.parent) == ["tactedge.prom"]  # no temporary file left beside it
    assert oct(prom.stat().st_mode & 0o777) == "0o644"


def _get(port: int, path: str) -> tuple[int, str, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.request("GET", path)
        r = conn.getresponse()
        return r.status, r.getheader("Content-Type") or "", r.read()
    finally:
        conn.close()


def test_tactedge_metrics_serves_the_file_and_refuses_a_stale_one(tmp_path: Path) -> None:
    prom = tmp_path / "t.prom"
    server = make_server(prom, ("127.0.0.1", 0), max_age=60.0)
    port = server.server_address[1]
    t = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05},
                         daemon=True)
    t.start()
    try:
        assert _get(port, "/metrics")[0] == 503  # no file yet
        MetricsFile(prom, 0.0).write(STATUS)
        code, ctype, body = _get(port, "/metrics")
        assert code == 200 and ctype == CONTENT_TYPE
        assert value(families(body.decode()), "tactedge_predictions_total") == 19
        assert _get(port, "/")[0] == 404
        os.utime(prom, (1.0, 1.0))  # a file a stopped daemon left behind
        code, _, body = _get(port, "/metrics")
        assert code == 503 and b"old" in body
    finally:
        server.shutdown()
        server.server_close()
