"""Reloads off the serving loop.

A reload reads, validates and test-runs a bundle: 25-30 ms for the shipped model on
a 2-core Zen 5, more on a robot's smaller CPU. Done on the serving loop, that time
stalled every client's predictions and the reading of the skin, and a burst of 20
valid ``reload`` requests from one client stopped predictions for 1.8 s and lost
214 frames to the skin's overflow (``docs/results/daemon.md``, "Reloads off the serving
loop"). Here the loop only decides and swaps; a short-lived thread prepares
(:meth:`tactedge.runtime.classifier.Classifier.prepare`).

The rules, which bound what any number of requests can cost:

- at most one reload is prepared at a time;
- a reload asked for meanwhile waits in the one pending slot: a request of the same
  model joins it (one preparation answers both); of two requests of different
  models, the one asked later (by arrival at the daemon, not by when the loop gets
  to it) takes the slot, and the other's requesters are told it was superseded;
- a request of the model being prepared waits for the next preparation too (the
  file may have changed after the running one began to read it);
- a pending reload starts no sooner than ``min_interval`` seconds after the last one
  finished: a flood of requests costs at most one preparation per interval;
- a preparation that takes longer than ``timeout`` seconds (a file on a hung mount,
  a bundle that makes onnxruntime spin) is refused and left behind: its thread's
  result is dropped, and at most :data:`MAX_ABANDONED` such threads may still run
  before further reloads are refused at once.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tactedge.daemon.scheduling import background
from tactedge.errors import TactedgeError

__all__ = ["MAX_ABANDONED", "MIN_INTERVAL_S", "PREPARE_TIMEOUT_S", "ReloadJob", "Reloader"]

MIN_INTERVAL_S = 0.5  # from the end of one preparation to the start of the next
PREPARE_TIMEOUT_S = 30.0  # a preparation still running then is refused (the shipped model: ms)
MAX_ABANDONED = 2  # preparations given up on whose threads still run


@dataclass
class ReloadJob:
    """One preparation, and everyone it answers."""

    name: str | None  # the name asked for; None: the configured model
    origin: str  # "SIGHUP" or "request"
    path: Path
    waiters: list[tuple[int, Any]] = field(default_factory=list)  # (client id, request id)
    asked: int = 0  # arrival number of the latest request it answers
    prepared: Any = None  # what the preparation returned (a PreparedModel), when it worked
    error: str | None = None  # why it failed
    done: bool = False  # set last, by the preparing thread


class Reloader:
    """Runs ``prepare(path)`` in a thread per job; driven by the serving loop alone.

    ``prepare`` raises :class:`~tactedge.errors.TactedgeError` to refuse a bundle; any
    other exception is a refusal too (a reload must never take the daemon down).
    ``on_start(job)`` is called on the loop when a preparation starts."""

    def __init__(self, prepare: Callable[[Path], Any], on_start: Callable[[ReloadJob], None],
                 min_interval: float = MIN_INTERVAL_S,
                 timeout: float = PREPARE_TIMEOUT_S) -> None:
        self._prepare = prepare
        self._on_start = on_start
        self.min_interval = min_interval
        self.timeout = timeout
        self._started_at = 0.0
        self._abandoned: list[threading.Thread] = []
        self.running: ReloadJob | None = None
        self.pending: ReloadJob | None = None
        self._thread: threading.Thread | None = None
        self._next_start = 0.0  # monotonic time before which a pending job waits

    @property
    def active(self) -> bool:
        """Anything being prepared or waiting (the loop calls :meth:`step` only then)."""
        return self.running is not None or self.pending is not None

    def request(self, name: str | None, origin: str, path: Path,
                waiters: Sequence[tuple[int, Any]] = (), asked: int = 0
                ) -> tuple[ReloadJob | None, ReloadJob]:
        """Ask for a reload of ``path`` (``asked``: the request's arrival number).
        Returns ``(superseded, winner)``: a job that will not run (its waiters must be
        told; None if there is none) and the job that will run in its place. Starts
        the pending job at once when nothing runs and the interval has passed."""
        superseded = None
        pending = self.pending
        if pending is not None and pending.path == path:
            pending.waiters.extend(waiters)
            pending.asked = max(pending.asked, asked)
        elif pending is not None and pending.asked > asked:
            # asked for after this one, already waiting: the later request wins
            superseded = ReloadJob(name, origin, path, list(waiters), asked)
        else:
            superseded = pending
            self.pending = ReloadJob(name, origin, path, list(waiters), asked)
        winner = self.pending
        assert winner is not None
        self._start_due(time.monotonic())
        return superseded, winner

    def step(self, now: float) -> ReloadJob | None:
        """The finished job, if one finished (the loop swaps or refuses, then answers);
        starts the pending one when it is due."""
        finished = None
        job = self.running
        if job is not None and job.done:
            if self._thread is not None:
                self._thread.join()
                self._thread = None
            finished = job
        elif job is not None and now - self._started_at > self.timeout:
            if self._thread is not None:
                self._abandoned.append(self._thread)  # it writes to `job`, nobody reads it
                self._thread = None
            finished = dataclasses.replace(
                job, prepared=None, done=True,
                error=f"preparing the bundle took longer than {self.timeout:g} s; refused "
                      "(the file may sit on a hung mount)")
        if finished is not None:
            self.running = None
            self._next_start = now + self.min_interval
        self._start_due(now)
        return finished

    def _start_due(self, now: float) -> None:
        if self.running is None and self.pending is not None and now >= self._next_start:
            job, self.pending = self.pending, None
            self.running = job
            self._on_start(job)
            self._started_at = now
            self._abandoned = [t for t in self._abandoned if t.is_alive()]
            if len(self._abandoned) >= MAX_ABANDONED:
                job.error = (f"{len(self._abandoned)} earlier preparations still hang; "
                             "refused without reading (restart the daemon)")
                job.done = True  # collected by the next step, like any finished job
                return
            self._thread = threading.Thread(target=self._run, args=(job,), daemon=True,
                                            name="tactedge-reload")
            self._thread.start()

    def _run(self, job: ReloadJob) -> None:
        # a preparation's seconds of CPU never run ahead of the robot's own work
        background("tactedge-reload")
        try:
            job.prepared = self._prepare(job.path)
        except TactedgeError as exc:
            job.error = str(exc)
        except Exception as exc:  # noqa: BLE001 - a bundle must never take the daemon down
            job.error = f"{type(exc).__name__}: {exc}"
        job.done = True

    def close(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for a preparation in progress (on shutdown)."""
        if self._thread is not None:
            self._thread.join(timeout)
