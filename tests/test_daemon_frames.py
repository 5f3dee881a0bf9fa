"""The ``frames`` event: raw taxel frames for the clients that ask, and only for them."""

from __future__ import annotations

from pathlib import Path

import pytest
from daemon_harness import TINY_SIM, Daemon
from runtime_bundles import write_bundle


@pytest.mark.slow
def test_frames_come_only_when_subscribed_and_in_order(tmp_path: Path) -> None:
    tiny = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM + "&faults=drop@40", "--model", str(tiny))
    try:
        plain = d.client()
        assert plain.hello["events"] == ["prediction", "status", "model"]  # frames: on request
        c = d.client()
        r = c.reply('{"request":"subscribe","events":["frames"],"id":1}')
        assert r["ok"] and r["subscription"]["events"] == ["frames"]
        batches = [c.until(lambda e: e["event"] == "frames") for _ in range(60)]
        seqs = [s for b in batches for s in b["seq"]]
        for b in batches:
            n = len(b["seq"])
            assert n == len(b["t_device"]) == len(b["t_host"]) == len(b["lost_before"]) > 0
            assert all(len(row) == 16 and all(0 <= v <= 255 for v in row) for row in b["taxels"])
        # consecutive batches, nothing between them but what the skin lost (the drop)
        lost = sum(sum(b["lost_before"]) for b in batches[1:])
        assert seqs[-1] - seqs[0] + 1 == len(seqs) + lost and lost > 0
        # the plain client got none of it: everything up to its second status
        statuses = 0
        for ev in plain.events():
            assert ev["event"] != "frames"
            statuses += ev["event"] == "status"
            if statuses == 2:
                break
    finally:
        d.stop()
