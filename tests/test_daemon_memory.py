"""Reloads must not raise the daemon's resident memory (the soak's RSS goal)."""

from __future__ import annotations

import ctypes

import pytest

from tactedge.daemon.service import release_memory
from tactedge.runtime.bundle import default_model_path
from tactedge.runtime.classifier import Classifier


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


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
    import numpy as np

    from tactedge.runtime.bundle import MAX_BATCH, session_options
    from tactedge.runtime.classifier import _infer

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
