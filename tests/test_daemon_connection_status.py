"""A status event the moment the skin is unplugged and when it is back, not a period later:
what /diagnostics (``tactedge ros``) and watchers act on."""

from __future__ import annotations

from pathlib import Path

import pytest
from daemon_harness import Daemon
from runtime_bundles import write_bundle


@pytest.mark.slow
def test_unplug_and_return_each_send_a_status_at_once(tmp_path: Path) -> None:
    tiny = write_bundle(tmp_path / "m.onnx")
    # a period far beyond the hang guard: every status seen here is a connection change
    sim = "sim://?material=1&seed=3&faults=unplug@600&downtime=0.5"
    d = Daemon(tmp_path, "--source", sim, "--model", str(tiny), "--status-period", "3600")
    try:
        c = d.client()
        c.send('{"request":"subscribe","events":["status"]}')
        down = c.until(lambda e: e["event"] == "status")
        assert down["source"]["connected"] is False
        assert down["source"]["counters"]["disconnects"] == 1
        back = c.until(lambda e: e["event"] == "status")
        assert back["source"]["connected"] is True
        assert back["source"]["counters"]["reconnects"] == 1
        assert back["period_s"] < 3600
    finally:
        d.stop()
