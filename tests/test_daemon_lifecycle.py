"""The daemon's life under systemd: notify messages, signals, reloads, an unplugged skin."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
from daemon_harness import TINY_SIM, Daemon, connect_when_serving
from runtime_bundles import make_metadata, model_bytes, write_bundle

from tactedge.geometry import SensorGeometry


def kinds(messages: list[str]) -> list[str]:
    """The notify messages reduced to what they announce, repeats of WATCHDOG/STATUS folded."""
    out: list[str] = []
    for m in messages:
        first = m.split("\n")[0].split("=")[0]
        if not out or out[-1] != first or first not in ("WATCHDOG", "STATUS"):
            out.append(first)
    return out


def test_notify_messages_in_order(tmp_path: Path) -> None:
    tiny = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--status-period", "0.1")
    n = d.notify
    ready = n.wait_for(lambda m: m.startswith("READY=1"))
    assert ready == 0, n.messages  # nothing before READY: the model is loaded, the socket listens
    assert "STATUS=serving" in n.messages[0]
    assert os.path.exists(d.socket)
    n.wait_for(lambda m: m == "WATCHDOG=1")
    n.wait_for(lambda m: m.startswith("STATUS=serving; skin connected; "))
    at = len(n.messages)
    d.signal(signal.SIGHUP)
    i = n.wait_for(lambda m: m.startswith("RELOADING=1"), start=at)
    assert "MONOTONIC_USEC=" in n.messages[i]
    n.wait_for(lambda m: m.startswith("READY=1"), start=i)
    assert d.stop() == 0
    assert n.messages[-1] == "STOPPING=1"
    seq = kinds(n.messages)
    assert seq[0] == "READY" and seq[-1] == "STOPPING" and seq.count("STOPPING") == 1
    r = seq.index("RELOADING")
    # the bundle is prepared off the serving loop, which goes on feeding the watchdog
    # meanwhile, and the status period may end during the preparation: only WATCHDOG and
    # STATUS may come between RELOADING and its READY
    back = r + 1 + next(i for i, k in enumerate(seq[r + 1:]) if k not in ("WATCHDOG", "STATUS"))
    assert seq[back] == "READY" and "WATCHDOG" in seq[1:r] and "STATUS" in seq[1:r]


def test_without_notify_socket_everything_is_silent(tmp_path: Path) -> None:
    tiny = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny),
               env={"NOTIFY_SOCKET": ""}, wait_ready=False)
    c = connect_when_serving(d.socket, lambda: d.proc.poll() is None, d.log)
    assert c.hello["event"] == "hello"
    assert d.stop() == 0
    assert d.notify.messages == [] and "cannot notify" not in d.log()


def test_watchdog_only_when_asked_and_only_for_this_pid(tmp_path: Path) -> None:
    tiny = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--status-period", "0.1",
               env={"WATCHDOG_PID": "1"})  # another process's watchdog: not ours to feed
    d.notify.wait_for(lambda m: m.startswith("STATUS=serving; skin connected; "))
    assert d.stop() == 0
    assert "WATCHDOG=1" not in d.notify.messages


def test_sigterm_under_load_with_a_stalled_client(tmp_path: Path) -> None:
    tiny = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--stall-timeout", "600")
    readers = [d.client() for _ in range(3)]
    stalled = d.client(rcvbuf=4096)
    stalled.send('subscribe {"probabilities": true}')  # never reads again
    for r in readers:
        r.until(lambda e: e["event"] == "prediction")
    d.signal(signal.SIGTERM)
    t0 = time.monotonic()
    rc = d.wait()
    print(f"SIGTERM to exit under load with a stalled client: {time.monotonic() - t0:.3f} s")
    assert rc == 0, d.log()
    assert not d.socket.exists()
    for r in readers:  # each reader gets a goodbye, then the end
        ev = r.until(lambda e: e["event"] == "bye")
        assert ev["reason"] == "stopping"
        with pytest.raises(EOFError):
            r.read_line()
    assert d.notify.messages[-1] == "STOPPING=1"


def test_sigint_stops_it_too_and_json_logs_are_json(tmp_path: Path) -> None:
    import json

    tiny = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--log-format", "json")
    d.signal(signal.SIGINT)
    assert d.wait() == 0 and not d.socket.exists()
    records = [json.loads(line) for line in d.log().splitlines()]
    assert records and all({"time", "level", "logger", "message"} <= set(r) for r in records)
    assert any("serving" in r["message"] for r in records)


@pytest.mark.slow
def test_sighup_and_reload_requests_with_good_and_bad_bundles(tmp_path: Path) -> None:
    models = tmp_path / "models"
    models.mkdir()
    live = write_bundle(models / "live.onnx")
    write_bundle(models / "other.onnx", seed=7)
    write_bundle(models / "wide.onnx", make_metadata(geometry=SensorGeometry(rows=2, cols=8)))
    outside = write_bundle(tmp_path / "outside.onnx", seed=9)
    (models / "escape.onnx").symlink_to(outside)
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(live), "--models-dir",
               str(models))
    try:
        c = d.client()
        c.send('subscribe {"events": ["prediction", "model"]}')
        first = c.hello["model"]["digest"]

        def sighup_result() -> dict:  # type: ignore[type-arg]
            d.signal(signal.SIGHUP)
            return c.until(lambda e: e["event"] == "model")

        data = live.read_bytes()
        live.write_bytes(data[: len(data) // 2])  # a half-written file
        ev = sighup_result()
        assert not ev["ok"] and ev["origin"] == "SIGHUP" and "ONNX" in ev["reason"]
        assert ev["model"]["digest"] == first
        write_bundle(live, make_metadata(geometry=SensorGeometry(rows=2, cols=8)))
        ev = sighup_result()
        assert not ev["ok"] and "2×8" in ev["reason"] and ev["model"]["digest"] == first
        p = c.until(lambda e: e["event"] == "prediction")
        assert p["model"] == first  # the old model kept serving through both refusals
        live.write_bytes(model_bytes(seed=3))
        ev = sighup_result()
        assert ev["ok"] and ev["model"]["digest"] not in (first, None)
        second = ev["model"]["digest"]
        c.until(lambda e: e["event"] == "prediction" and e["model"] == second)

        for name, why in [("../outside.onnx", "plain file name"), ("sub/x.onnx", "plain file"),
                          (".hidden", "plain file"), ("escape.onnx", "outside --models-dir"),
                          ("missing.onnx", "no model"), ("wide.onnx", "2×8")]:
            r = c.reply(f'reload {{"model": "{name}", "id": "{name}"}}')
            assert r["ok"] is False and why in r["error"], (name, r)
            assert r["model"]["digest"] == second
        c.send('reload {"model": "other.onnx"}')
        ev = c.until(lambda e: e["event"] == "model")  # told to all, before the reply
        assert ev["ok"] and ev["origin"] == "request" and ev["requested"] == "other.onnx"
        r = c.read()
        assert r["event"] == "reply" and r["ok"]
        assert r["model"]["path"] == str(models / "other.onnx") == ev["model"]["path"]
        assert c.reply("status")["status"]["reloads"]["failed"] >= 8
        new = d.client().hello  # a new client is told the model now served
        assert new["model"]["digest"] == r["model"]["digest"]
    finally:
        assert d.stop() == 0


def test_reload_by_name_needs_a_models_dir(tmp_path: Path) -> None:
    tiny = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny))
    try:
        r = d.client().reply('reload {"model": "m.onnx"}')
        assert not r["ok"] and "--models-dir" in r["error"]
    finally:
        assert d.stop() == 0


@pytest.mark.slow  # a real unplug, 4 s of waiting for the skin to come back
def test_unplug_and_replug(tmp_path: Path) -> None:
    tiny = write_bundle(tmp_path / "m.onnx")
    src = "sim://?material=1&seed=3&speed=1&faults=unplug@100&downtime=3"
    d = Daemon(tmp_path, "--source", src, "--model", str(tiny), "--status-period", "0.1")
    try:
        c = d.client()
        c.send('subscribe {"events": ["status"]}')
        down = c.until(lambda e: e["event"] == "status" and not e["source"]["connected"])
        assert down["source"]["counters"]["disconnects"] == 1
        i = d.notify.wait_for(lambda m: "UNPLUGGED" in m)
        # The serving loop lives on while the skin is away: the watchdog keeps ticking.
        d.notify.wait_for(lambda m: m == "WATCHDOG=1", start=i + 1)
        back = c.until(lambda e: e["event"] == "status" and e["source"]["connected"])
        assert back["source"]["counters"]["reconnects"] == 1
        c.until(lambda e: e["event"] == "status"
                and e["stream"]["predictions"] > back["stream"]["predictions"])
        assert back["stream"]["gaps"] + back["stream"]["lost_frames"] >= 0
    finally:
        assert d.stop() == 0


def test_a_skin_of_the_wrong_geometry_is_refused_at_start(tmp_path: Path) -> None:
    tiny = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", "sim://?rows=2&cols=8", "--model", str(tiny),
               wait_ready=False)
    assert d.wait() == 1 and "2×8" in d.log()
    assert not d.socket.exists() and d.notify.messages == []
