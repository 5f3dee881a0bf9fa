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
