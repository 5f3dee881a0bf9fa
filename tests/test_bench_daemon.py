from __future__ import annotations

import contextlib
import io
import json

import pytest

from tactedge.cli import main


@pytest.mark.slow
def test_bench_daemon_short_run_json() -> None:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["bench", "daemon", "--json", "--seconds", "3"])
    assert rc == 0
    doc = json.loads(out.getvalue())
    rt, alone, flat = doc["real_time"], doc["sim_alone"], doc["flat_out"]
    # the daemon really ran, served a client and stopped cleanly
    assert rt["events"] > 0 and rt["exit_code"] == 0 and flat["exit_code"] == 0
    assert "READY=1" in "\n".join(rt["notify"]) and rt["ready_s"] > 0
    assert rt["forbidden_mapped"] == [] and doc["met"]["no_torch_onnx"]
    assert rt["peak_rss_mb"] >= rt["rss_mb"] > 0
    assert rt["cpu_s"] >= 0 and alone["frames"] > 0 and alone["cpu_share"] >= 0
    # flat out produces windows far faster than one every 100 ms
    assert flat["events_per_s"] > rt["events_per_s"]
    if rt["classified"]:
        assert rt["e2e_ms"]["p99"] >= rt["e2e_ms"]["p50"] > 0
        assert rt["inference_ms"]["p50"] > 0
        own = rt["overhead_per_window_ms"]
        assert own["max"] >= own["p99"] >= own["p50"]


def _cpu_doc(total: float, skin: float) -> dict[str, object]:
    return {"real_time": {"cpu_share": total}, "sim_alone": {"cpu_share": skin},
            "daemon_minus_sim_cpu_share": round(total - skin, 4),
            "goals": {"cpu_share": 0.08}}


def test_the_cpu_line_never_prints_a_negative_share() -> None:
    from tactedge.bench.daemon import _cpu_line

    # measured on a Zen 5 EPYC: the skin alone (its own process) above the whole daemon
    line = _cpu_line(_cpu_doc(0.0389, 0.0477), "ok")
    assert "-0.88" not in line and "not resolved" in line and "3.89 %" in line
    line = _cpu_line(_cpu_doc(0.0690, 0.0460), "ok")
    assert "the daemon without it 2.30 %" in line and "not resolved" not in line


@pytest.mark.slow
def test_bench_daemon_beside_busy_competitors_under_the_units_scheduling() -> None:
    """--load N runs N busy processes for the real-time phase and stops them after;
    --realtime-priority runs the daemon's serving loop under SCHED_FIFO (where this
    process may grant it), and the report says what it ran under."""
    import os

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["bench", "daemon", "--json", "--seconds", "3", "--load", "2",
                   "--realtime-priority", "5"])
    assert rc == 0
    doc = json.loads(out.getvalue())
    rt = doc["real_time"]
    assert doc["load"] == 2 and rt["competitors"]["n"] == 2
    # each competitor ran through the whole phase and used CPU (how much depends on the
    # machine's other load: not asserted)
    assert len(rt["competitors"]["cpu_share"]) == 2
    assert all(share > 0 for share in rt["competitors"]["cpu_share"])
    assert rt["events"] > 0 and rt["exit_code"] == 0
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        allowed = True
    except OSError:
        allowed = False
    want = {"policy": "fifo", "priority": 5} if allowed else {"policy": "other", "priority": 0}
    assert rt["scheduling"] == want and rt["client_policy"] == want["policy"]
