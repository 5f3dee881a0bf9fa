"""Reloads must not raise the daemon's resident memory (the soak's RSS goal)."""

from __future__ import annotations

import ctypes
import json
import time
from pathlib import Path

import numpy as np
import pytest
from daemon_harness import TINY_SIM, ServiceThread, until
from runtime_bundles import write_bundle

from tactedge.daemon import service as service_mod
from tactedge.daemon.config import DaemonConfig
from tactedge.daemon.service import release_memory
from tactedge.runtime.bundle import MAX_BATCH, default_model_path, session_options
from tactedge.runtime.classifier import Classifier
from tactedge.runtime.serving import infer as _infer


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(ctypes.CDLL(None), "malloc_trim"), reason="glibc only")
def test_reloads_with_release_keep_rss_flat() -> None:
    clf = Classifier.load(default_model_path())
    release_memory()
    before = _rss_mb()
    for _ in range(6):
        clf.reload(default_model_path())
        release_memory()
    # without release_memory() the first six reloads of the shipped model add 10-15 MB
    assert _rss_mb() - before < 4.0


def test_a_backlog_of_windows_does_not_raise_rss_after_load() -> None:
    """The classifier's memory is at its ceiling when it is loaded: a read that
    completes several windows at once (after a stall) must not add to it for good.
    Before the cap and the warm-up, these batches raised RSS by 42 MB (measured on
    the shipped model: a new block for each larger batch, and another each time a
    batch size came round again)."""
    assert session_options().enable_mem_pattern is False
    clf = Classifier.load(default_model_path())
    serving = clf._serving
    meta = serving.bundle.metadata
    x = np.zeros((2 * MAX_BATCH, meta.window.length, meta.geometry.taxels), np.float32)
    before = _rss_mb()
    for m in (1, 2, 3, 5, 8, 1, 8, 12, 16, 3, 16, 8):
        logits, _ = _infer(serving, x[:m])
        assert logits.shape == (m, len(meta.class_names))
    assert _rss_mb() - before < 2.0


def test_only_a_reload_that_read_a_file_trims_the_heap(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A name refused before any file is opened must not run the collection and trim
    (about 6 ms of the serving loop each; a client asking four times a second kept the
    soak's RSS sawing by 3.5 MB). A file that was read, served or refused, still does,
    right after the next publish."""
    models = tmp_path / "models"
    models.mkdir()
    live = write_bundle(models / "live.onnx")
    write_bundle(models / "other.onnx", seed=7)
    (models / "torn.onnx").write_bytes(live.read_bytes()[:200])
    trims: list[int] = []
    monkeypatch.setattr(service_mod, "release_memory", lambda: trims.append(1))
    svc = service_mod.Service(DaemonConfig(source=TINY_SIM, model=str(live),
                                           models_dir=str(models)))
    svc._reloader.min_interval = 0.0
    svc.clf, svc.source, svc.stream = svc._open()
    svc.fusion = None

    class _Server:
        events: list[bytes] = []
        replies: list[bytes] = []
        clients = 0

        def publish(self, event: str, line: bytes, with_probs: bytes | None = None) -> None:
            self.events.append(line)

        def send_to(self, cid: int, line: bytes) -> None:
            self.replies.append(line)

    def reload(name: str) -> dict:  # type: ignore[type-arg]
        svc._reload(name, "request", [(1, name)])
        deadline = time.monotonic() + 30
        while svc._reloader.active and time.monotonic() < deadline:
            svc._step_reloads()  # what the loop does each turn
            time.sleep(0.005)
        reply: dict = json.loads(_Server.replies[-1])  # type: ignore[type-arg]
        assert reply["id"] == name
        svc._trims_due(published=True)  # what the loop does right after a publish
        return reply

    svc.server = _Server()  # type: ignore[assignment]
    try:
        for name in ("../../etc/passwd", ".hidden", "missing.onnx"):
            r = reload(name)
            assert not r["ok"] and r["error"]
        assert trims == [] and svc._release_at is None
        r = reload("torn.onnx")
        assert not r["ok"] and "ONNX" in r["error"]
        assert len(trims) == 1
        assert reload("other.onnx")["ok"] and len(trims) == 2
        # every file read is told to the clients; names refused unread only to their sender
        assert len(_Server.events) == 2
    finally:
        svc.source.close()


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(ctypes.CDLL(None), "malloc_trim"), reason="glibc only")
def test_reloads_while_serving_leave_no_resident_heap_behind(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The service itself, serving a real-time skin in a thread, reloaded eight times.
    Freeing the old session raises glibc's mmap threshold, so the first seconds of
    serving on the new one leave freed heap resident: without the settled trim three
    reloads of the shipped model added 14.4 MB on one machine (measured), with it -2.5 MB.
    On another, the heap left resident after a trimmed reload is bimodal (about 5 or 18
    MB, reload after reload, never growing): so the test asks for no trend, what a leak
    or a missing trim shows, rather than a bound on one reading."""
    monkeypatch.setattr(service_mod, "TRIM_AFTER_RELOAD_S", 0.5)
    svc = service_mod.Service(DaemonConfig(
        source="sim://?material=3&seed=7", model=str(default_model_path()),
        socket=str(tmp_path / "d.sock"), stride=75))
    runner = ServiceThread(svc, tmp_path)  # returns once READY=1 came
    grown = []
    try:
        # settled: serving for a while (a count of windows, whatever the machine's speed)
        until(lambda: svc._pred_seq >= 40)
        before = _rss_mb()
        for n in range(1, 9):
            svc._hup = True
            until(lambda: svc._reloads["ok"] >= n)  # noqa: B023 - called at once
            # past the settled trim: both trims of this reload done, then a few windows
            until(lambda: svc._release_at is None and svc._trim_at is None)
            at = svc._pred_seq
            until(lambda: svc._pred_seq >= at + 10)  # noqa: B023
            grown.append(_rss_mb() - before)
        assert svc._reloads == {"ok": 8, "failed": 0, "superseded": 0}
    finally:
        runner.stop()
    slope = float(np.polyfit(np.arange(1, 9), grown, 1)[0])
    trace = ", ".join(f"{g:.1f}" for g in grown)
    assert slope < 3.0, f"RSS grows {slope:.1f} MB a reload (MB after each: {trace})"
    assert max(grown) < 40.0, f"RSS grew {max(grown):.1f} MB (after each reload: {trace})"
