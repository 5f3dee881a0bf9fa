"""The serving loop: read the skin, classify every window, publish, stay answerable.

One thread (the main one: it also receives the signals) reads and classifies
with :meth:`PredictionStream.poll`, so it gets control back at least every
:data:`POLL_S` seconds even when the skin is silent or unplugged: that is where
the watchdog ticks, status is published and requests are answered. The socket
I/O runs in its own thread (:mod:`tactedge.daemon.server`), and each reload's
preparation in a short-lived one (:mod:`tactedge.daemon.reloader`): the loop only
swaps the prepared model in.

:class:`Service` is the loop and what it owns (the model, the skin, the socket, the
memory handed back after a reload); its named parts do the rest:

- :mod:`~tactedge.daemon.ordering`: every request answered once, in its client's order;
- :mod:`~tactedge.daemon.reloads`: which reload runs, and who is told what;
- :mod:`~tactedge.daemon.status`: hello, status periods, the status body and line;
- :mod:`~tactedge.daemon.model_files`: which bundle files may be read, and how.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import time
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

# Everything the serving path uses is imported here, before the first client: an import
# opens files, and a lazy one under descriptor exhaustion (EMFILE) once stopped the daemon.
import tactedge.preprocess  # noqa: F401 - the classifier's per-window imports, done now
import tactedge.runtime.saturation  # noqa: F401 - imported by every bundle load
from tactedge._heap import trim
from tactedge.daemon import protocol
from tactedge.daemon.clients import check_descriptors
from tactedge.daemon.config import DaemonConfig, default_socket_path
from tactedge.daemon.limits import LogBudget
from tactedge.daemon.metrics import MetricsFile
from tactedge.daemon.model_files import (
    configured_model_path,
    read_bundle_file,
    resolve_model_name,
)
from tactedge.daemon.notify import Notifier
from tactedge.daemon.ordering import RequestOrder
from tactedge.daemon.reloader import Reloader, ReloadJob
from tactedge.daemon.reloads import Reloads, Waiters
from tactedge.daemon.scheduling import Scheduling, pin, serve_realtime
from tactedge.daemon.server import SocketServer, bind_socket
from tactedge.daemon.status import StatusBoard
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.classifier import Classifier
from tactedge.runtime.fusion import DecisionFusion
from tactedge.sources import open_sensor

if TYPE_CHECKING:
    from tactedge.runtime.classifier import Prediction, PredictionStream
    from tactedge.sources.base import FrameSource

__all__ = ["POLL_S", "Service", "read_bundle_file", "release_memory", "resolve_model_name"]

log = logging.getLogger(__name__)

POLL_S = 0.1  # longest the loop waits for frames before it looks after everything else
FLUSH_S = 0.5  # on shutdown, how long clients get to take what is queued for them
# After a reload that read a file, the heap is trimmed at once and again this long after,
# once serving has settled on the new session: the trim at once misses what the first
# seconds of serving free (glibc's mmap threshold has risen with the old session's blocks,
# so the new one's fall into the heap). Without the second trim the first few reloads each
# left heap resident in a process that serves for days (docs/results/daemon.md).
TRIM_AFTER_RELOAD_S = 5.0


def release_memory() -> None:
    """Hand freed heap back to the system (glibc's ``malloc_trim``; elsewhere a no-op).

    A reload builds a second onnxruntime session beside the serving one and frees one
    of the two (the old, or a refused new one); glibc keeps the freed tens of MB in
    the process, so every reload raised the high-water RSS: 10-15 MB over the first
    reloads of the shipped model, measured. Trimming after each reload keeps RSS
    where it was (``bench/soak_daemon.py`` reloads four times in a soak)."""
    gc.collect()
    trim()


def _socket_place(cfg: DaemonConfig) -> tuple[Path, str]:
    """Where the socket goes, and what :func:`bind_socket` may do to its folder: a path
    given must be in a folder that exists; the default one under a service manager's
    runtime folder is created, and the /tmp fallback must be private."""
    path = Path(cfg.socket) if cfg.socket else default_socket_path()
    if cfg.socket is not None:
        return path, "existing"
    under_manager = os.environ.get("RUNTIME_DIRECTORY") or os.environ.get("XDG_RUNTIME_DIR")
    return path, "create" if under_manager else "private"


class Service:
    """``tactedge daemon``: built from a :class:`DaemonConfig`, run with :meth:`run`."""

    clf: Classifier
    source: FrameSource
    stream: PredictionStream
    fusion: DecisionFusion | None
    server: SocketServer
    scheduling: Scheduling

    def __init__(self, cfg: DaemonConfig, notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        self.notifier = notifier or Notifier.from_env()
        self._stop = False
        self._hup = False
        self._pred_seq = 0
        self._release_at: float | None = None  # the collection and trim after a reload
        self._trim_at: float | None = None  # the settled trim after a reload is due then
        self._hello = b""
        logs = LogBudget()  # what one client's requests may write to the log
        self.started = time.monotonic()
        self.metrics = MetricsFile(cfg.metrics_file, time.time(), background=True)
        self.status = StatusBoard(self, self.started, self.metrics)
        self.reloads = Reloads(self, logs)
        self.requests = RequestOrder(self, self.reloads, logs,
                                     lambda now: self._status_body(now))

    # the parts' state, by the names the loop has always had for it
    @property
    def _reloader(self) -> Reloader:
        return self.reloads.reloader

    @property
    def _reloads(self) -> dict[str, int]:
        return self.reloads.counts

    @property
    def _held(self) -> dict[int, list[tuple[int, protocol.Request | bytes]]]:
        return self.requests.held

    # -- setup -------------------------------------------------------------------------

    def _open(self) -> tuple[Classifier, FrameSource, PredictionStream]:
        path = configured_model_path(self.cfg)
        clf = Classifier(Bundle.from_bytes(read_bundle_file(path), threads=self.cfg.threads,
                                           path=path))
        source = open_sensor(self.cfg.source, reconnect=True)
        try:
            stream = clf.stream(source, self.cfg.stride, emit_no_contact=True)
        except BaseException:
            source.close()
            raise
        return clf, source, stream

    def stride(self) -> int:
        """Frames between windows, as served now (the flag's, else the bundle's)."""
        return self.cfg.stride or self.clf.metadata.window.stride

    def _fusion(self) -> DecisionFusion | None:
        if self.cfg.fuse <= 1:
            return None
        return DecisionFusion(self.cfg.fuse, self.stride(), self.clf.class_names)

    def _listen(self) -> tuple[Path, SocketServer]:
        """The socket, bound and served (its I/O thread started)."""
        path, folder = _socket_place(self.cfg)
        try:
            sock = bind_socket(path, self.cfg.group, folder=folder,
                               backlog=self.cfg.max_clients)
        except BaseException:
            self.source.close()
            raise
        server = SocketServer(
            sock, path, lambda: self._hello, self.requests.enqueue,
            queue_max=self.cfg.client_queue, stall_timeout=self.cfg.stall_timeout,
            max_clients=self.cfg.max_clients,
        )
        server.start()
        return path, server

    def _signal(self, signum: int, frame: FrameType | None) -> None:
        if signum == signal.SIGHUP:
            self._hup = True
        else:
            self._stop = True

    def request_stop(self) -> None:
        self._stop = True

    # -- the loop ----------------------------------------------------------------------

    def run(self) -> int:
        """Serve until SIGTERM/SIGINT (0), or until the source fails for good (error)."""
        # Ours from the start: a stop asked for while the model loads is honoured once
        # the socket exists, so nothing is left behind.
        old = {s: signal.signal(s, self._signal)
               for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
        try:
            return self._run()
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    def _run(self) -> int:
        check_descriptors(self.cfg.max_clients)
        cpus = pin(self.cfg.cpu_affinity)  # first: every thread started later inherits it
        self.clf, self.source, self.stream = self._open()
        # before the I/O thread and any reload start: they inherit it (reloads step down)
        self.scheduling = serve_realtime(self.cfg.realtime_priority, cpus, self.cfg.cpu_latency_us)
        self.fusion = self._fusion()
        self._hello = self.status.hello()
        path, self.server = self._listen()
        self.ready_after_s = time.monotonic() - self.started
        log.info("serving %s on %s (model %s, ready after %.3f s)", self.cfg.source, path,
                 self.clf.bundle.digest[:12], self.ready_after_s)
        self.notifier.ready(self.status_text())
        try:
            self._serve()
        except BaseException as exc:
            log.error("stopping: %s", exc)
            self._shutdown()
            raise
        self._shutdown()
        return 0

    def _serve(self) -> None:
        period = self.cfg.status_period
        wd = self.notifier.watchdog_interval
        now = time.monotonic()
        next_status, next_wd = now + period, now
        self.status.start_period(now)
        while not self._stop:
            preds = self.stream.poll(POLL_S)
            if self.server.any_frames and len(self.stream.last_batch):
                self.server.publish("frames", protocol.frames_line(self.stream.last_batch))
            if preds:
                self._publish(preds, time.monotonic())
            if self._release_at is not None or self._trim_at is not None:
                self._trims_due(bool(preds))
            self.requests.answer_waiting()
            if self._hup:
                self._hup = False
                self.requests.sighup()
            if self._reloader.active:
                self._step_reloads()
            now = time.monotonic()
            if wd is not None and now >= next_wd:
                self.notifier.watchdog()  # only from here: proof that this loop runs
                next_wd = now + wd
            if self.status.connection_changed(now):
                self._publish_status(now)  # at once, not at the period's end: watchers act
            if now >= next_status:
                self._publish_status(now)
                next_status = max(next_status + period, now)

    def _trims_due(self, published: bool) -> None:
        """After a reload that read a file: the collection and trim, then the settled
        trim, each right after a publish, when the next window is furthest away (or a
        second late, with a silent skin), so that neither delays a prediction."""
        now = time.monotonic()

        def due(at: float | None) -> bool:
            return at is not None and now >= at and (published or now - at >= 1.0)

        if self._release_at is not None:
            if due(self._release_at):
                self._release_at = None
                release_memory()
        elif due(self._trim_at):
            self._trim_at = None
            trim()

    def _shutdown(self) -> None:
        self.notifier.stopping()
        self.source.close()
        server = getattr(self, "server", None)
        if server is not None:
            server.stop(protocol.encode({"event": "bye", "reason": "stopping"}), FLUSH_S)
        self._reloader.close(1.0)  # a preparation in progress: ~30 ms for the shipped model
        self.notifier.close()
        self.scheduling.close()


    # -- predictions -------------------------------------------------------------------

    def _publish(self, preds: list[Prediction], t_ready: float) -> None:
        server = self.server
        probs = server.any_probabilities
        for p in preds:
            fused = 0 if p.label is None else 1
            if self.fusion is not None:
                p = self.fusion.update(p)
                fused = self.fusion.fused
            self._pred_seq += 1
            t_host = t_ready - p.latency_ms / 1e3
            line, with_probs = protocol.prediction_lines(p, self._pred_seq, t_host, fused, probs)
            server.publish("prediction", line, with_probs)
            if p.label is not None:
                self.status.latency(p.inference_ms, (time.monotonic() - t_host) * 1e3)
        self.status.windows(len(preds))

    # -- status ------------------------------------------------------------------------

    def status_text(self) -> str:
        """One line for the service manager (``STATUS=``)."""
        return self.status.text()

    def _status_body(self, now: float) -> dict[str, Any]:
        return self.status.body(now, self._pred_seq, self._reloads)

    def _publish_status(self, now: float) -> None:
        self.status.end_period(now)
        body = self._status_body(now)
        self.server.publish("status", protocol.encode({"event": "status", **body}))
        self.metrics.write(body)
        self.notifier.status(self.status_text())

    # -- reloads -----------------------------------------------------------------------

    def _reload(self, name: str | None, origin: str, waiters: Waiters = (),
                asked: int = 0) -> None:
        """Ask for a reload (:meth:`RequestOrder.reload`)."""
        self.requests.reload(name, origin, waiters, asked)

    def _step_reloads(self) -> None:
        """Collect a finished preparation (and start a waiting one when it is due)."""
        done = self._reloader.step(time.monotonic())
        if done is not None:
            self._reload_done(done)

    def _reload_done(self, job: ReloadJob) -> None:
        """On the loop: swap in what the reload thread prepared, or keep the old model;
        then tell everyone (the model event), and answer its requesters."""
        if job.prepared is not None:
            self.clf.swap(job.prepared)
            job.prepared = None
            if self.fusion is not None:
                self.fusion.stride = self.stride()
                self.fusion.set_classes(self.clf.class_names)
        # A file was read (served or refused): hand its memory back, right after
        # the next publish. Never for a name refused before any file is opened: the
        # collection and trim take 6 ms of this loop (p50) and return heap the loop
        # re-touches at once (a client asking four times a second kept RSS sawing by
        # 3.5 MB in the soak).
        now = time.monotonic()
        self._release_at = now
        self._trim_at = now + TRIM_AFTER_RELOAD_S
        self._hello = self.status.hello()
        self.reloads.finish(job)
        self.requests.reply_reloads(job.waiters, job.error is None, job.error)
