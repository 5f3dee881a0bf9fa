from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import pytest


def _load() -> Any:
    return importlib.import_module("tactedge.bench.soak_daemon")


def _status(**stream: int) -> dict[str, Any]:
    st = {"frames": 1000, "lost_frames": 42, "gaps": 2, "windows": 12, "dropped_gap": 2,
          "no_contact": 6, "predictions": 4}
    st.update(stream)
    counters = {"frames": 1000, "lost": 40, "crc_errors": 3, "malformed": 1,
                "disconnects": 1, "reconnects": 1}
    injected = {"frames": 1100, "dropped_frames": 20, "corrupted_frames": 8, "corrupted": 4,
                "overflow_frames": 72, "unplugs": 1, "resets": 0}
    return {"source": {"counters": counters, "injected": injected}, "stream": st,
            "predictions": 10}  # published: 4 classified + 6 not in contact


def test_accounting_balances_and_catches_a_lost_frame() -> None:
    soak = _load()
    ok = soak.account(_status())
    assert all(ok["checks"].values()) and ok["skin_frames"] == 1100
    assert not all(soak.account(_status(frames=999))["checks"].values())
    assert not all(soak.account(_status(predictions=5))["checks"].values())
    doc = _status()
    doc["source"]["injected"]["frames"] += 2
    assert not all(soak.account(doc)["checks"].values())
    doc = _status()
    doc["source"]["counters"]["crc_errors"] -= 1
    assert not all(soak.account(doc)["checks"].values())
    del doc["source"]["injected"]
    assert not all(soak.account(doc)["checks"].values())


@pytest.mark.slow
def test_short_soak_passes(tmp_path: Path) -> None:
    soak = _load()
    doc = soak.soak(0.5, tmp_path)
    failed = [k for k, v in doc["checks"].items() if not v]
    assert not failed, (failed, doc)
    assert doc["clients"].get("steady_prediction", 0) > 0
    assert doc["accounting"]["frames_decoded"] > 0


def test_status_carries_the_emulators_ground_truth(tmp_path: Path) -> None:
    from daemon_harness import TINY_SIM, Daemon
    from runtime_bundles import write_bundle

    tiny = write_bundle(tmp_path / "tiny.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM + "&faults=drop:0.05", "--model", str(tiny),
               "--status-period", "0.2")
    try:
        c = d.client()
        c.send('{"request": "subscribe", "events": ["status"]}')
        s = c.until(lambda e: e["event"] == "status" and e["source"]["counters"]["frames"] > 0
                    and e["source"]["injected"]["dropped"] > 0)
        inj, got = s["source"]["injected"], s["source"]["counters"]
        # taken between two reads of the serving loop: every numbered frame is accounted for
        assert inj["frames"] == got["frames"] + inj["dropped_frames"] + inj["overflow_frames"]
        assert s["stream"]["frames"] == got["frames"]
    finally:
        d.stop()


def test_a_reload_is_judged_on_its_own_model_event_not_another_clients() -> None:
    soak = _load()
    ours = soak._model_event(origin="request", requested="good2.onnx")
    churn = {"event": "model", "ok": False, "origin": "request",
             "requested": "../../etc/passwd", "reason": "must be a plain file name"}
    good = {"event": "model", "ok": True, "origin": "request", "requested": "good2.onnx"}
    hup = {"event": "model", "ok": True, "origin": "SIGHUP", "requested": None}
    # the refusal a churning client caused arrives first on a fast machine: not ours
    assert not ours(churn) and not ours(hup) and ours(good)
    sighup = soak._model_event(origin="SIGHUP")
    assert sighup(hup) and not sighup(good) and not sighup(churn)


def test_the_rss_trace_keeps_the_last_sample_of_each_minute() -> None:
    soak = _load()
    rss = [(0.5, 1024), (59.0, 2048), (61.0, 3072), (130.0, 4096)]
    assert soak._per_minute(rss) == [[0, 2.0], [1, 3.0], [2, 4.0]]


def test_rss_growth_is_judged_on_peaks_so_a_sawtooth_is_not_a_leak() -> None:
    soak = _load()
    mb = 1024
    # memory taken and handed back over and over: 81 <-> 85 MB, sampled at either phase
    saw = [(float(t), (85 if (t // 30) % 2 else 81) * mb) for t in range(0, 1800, 10)]
    assert abs(soak.rss_growth(saw, 300.0, 1800.0)) < 0.01
    # the same with a leak of 6 MB from minute 5 to the end: every peak rises
    leak = [(t, kb + int(6 * mb * max(0.0, t - 300) / 1500)) for t, kb in saw]
    assert 5.0 < soak.rss_growth(leak, 300.0, 1800.0) <= 6.0
