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
