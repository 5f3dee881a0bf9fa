"""tactedge._signals.stops_deferred: a stop that comes inside the block acts after it, as
it would have acted, so the block's steps happen both or neither."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator

import pytest

from tactedge._signals import Terminated, sigterm_interrupts, stops_deferred


@pytest.fixture(autouse=True)
def _ctrl_c_interrupts() -> Iterator[None]:
    """SIGINT raises KeyboardInterrupt here, whatever the test runner's worker set."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def test_a_ctrl_c_inside_waits_for_the_block_then_interrupts() -> None:
    steps: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        with stops_deferred():
            steps.append("printed")
            os.kill(os.getpid(), signal.SIGINT)  # delivered at once to this thread
            steps.append("counted")
        steps.append("after")  # never reached: the deferred interrupt comes first
    assert steps == ["printed", "counted"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_sigterm_inside_stops_as_terminated_with_its_status() -> None:
    steps: list[str] = []
    with sigterm_interrupts():
        with pytest.raises(Terminated) as exc:
            with stops_deferred():
                os.kill(os.getpid(), signal.SIGTERM)
                steps.append("both steps")
    assert steps == ["both steps"] and exc.value.signum == signal.SIGTERM


def test_no_stop_inside_changes_nothing() -> None:
    with stops_deferred():
        pass
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
