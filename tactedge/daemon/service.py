"""The serving loop: read the skin, classify every window, publish, stay answerable.

One thread (the main one: it also receives the signals) reads and classifies
with :meth:`PredictionStream.poll`, so it gets control back at least every
:data:`POLL_S` seconds even when the skin is silent or unplugged: that is where
the watchdog ticks, status is published and requests are answered. The socket
I/O runs in its own thread (:mod:`tactedge.daemon.server`), and each reload's
preparation in a short-lived one (:mod:`tactedge.daemon.reloader`): the loop only
swaps the prepared model in.
"""

from __future__ import annotations

import gc
import logging
import os
import queue
import signal
import stat
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

import numpy as np

# Everything the serving path uses is imported here, before the first client: an import
# opens files, and a lazy one under descriptor exhaustion (EMFILE) once stopped the daemon.
import tactedge.preprocess  # noqa: F401 - the classifier's per-window imports, done now
import tactedge.runtime.saturation  # noqa: F401 - imported by every bundle load
from tactedge._heap import trim
from tactedge._version import __version__
from tactedge.daemon import protocol
from tactedge.daemon.config import DaemonConfig, default_socket_path
from tactedge.daemon.limits import LogBudget
from tactedge.daemon.metrics import MetricsFile
from tactedge.daemon.notify import Notifier
from tactedge.daemon.reloader import Reloader, ReloadJob
from tactedge.daemon.scheduling import pin, serve_realtime
from tactedge.daemon.server import SocketServer, bind_socket, check_descriptors
from tactedge.errors import BundleError, DaemonError, TactedgeError
from tactedge.runtime.bundle import Bundle, default_model_path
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
_LATENCY_SAMPLES = 20_000  # per status period, at most (memory bound at any frame rate)
# After a reload that read a file, the heap is trimmed at once and again this long after,
# once serving has settled on the new session: the trim at once misses what the first
# seconds of serving free (glibc's mmap threshold has risen with the old session's blocks,
# so the new one's fall into the heap). Without the second trim the first few reloads each
# left heap resident in a process that serves for days (docs/results/daemon.md).
TRIM_AFTER_RELOAD_S = 5.0
_NAME_MAX = 255  # bytes in one file name (Linux NAME_MAX)


def resolve_model_name(models_dir: str | None, name: str) -> Path:
    """``name`` as a plain file inside ``models_dir``; DaemonError for anything else.

    A socket client must not make the daemon parse an arbitrary file: no path
    separators, no ``..``, nothing hidden, and no symlink that leads outside.
    """
    if models_dir is None:
        raise DaemonError("reload by name needs --models-dir (none is configured)")
    shown = repr(name) if len(name) <= 80 else repr(name[:60]) + f"... ({len(name)} characters)"
    if (not name or "/" in name or "\\" in name or "\0" in name or name in (".", "..")
            or name.startswith(".")):
        raise DaemonError(f"model name {shown} must be a plain file name inside --models-dir")
    try:
        size = len(name.encode("utf-8"))
    except UnicodeEncodeError:  # a lone surrogate ("\ud800"): no file can have that name
        raise DaemonError(f"model name {shown} is not valid Unicode text") from None
    if size > _NAME_MAX:
        raise DaemonError(f"model name {shown} is longer than a file name can be "
                          f"({_NAME_MAX} bytes)")
    try:
        root = Path(models_dir).resolve()
        path = (root / name).resolve()
        if path.parent != root:
            raise DaemonError(f"model {shown} leads outside --models-dir; refused")
        if not path.is_file():
            raise DaemonError(f"no model {shown} in {root}")
    except OSError as exc:  # an unsearchable folder (EACCES), a symlink loop, ...
        raise DaemonError(f"cannot look for model {shown} in {models_dir}: "
                          f"{exc.strerror or exc}") from exc
    return path


def read_bundle_file(path: Path) -> bytes:
    """The bytes of the bundle at ``path``, which must be a regular file.

    Opened without blocking and checked before reading: a FIFO (or a device) at the
    model path once made a reload wait for a writer for ever, and every later reload
    with it."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise BundleError(f"no bundle at {path}") from None
    except OSError as exc:
        raise BundleError(f"cannot open bundle {path}: {exc.strerror or exc}") from None
    with open(fd, "rb", closefd=True) as f:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise BundleError(f"{path} is not a regular file (a FIFO, device, socket or "
                              "folder); refused")
        try:
            return f.read()
        except OSError as exc:
            raise BundleError(f"cannot read bundle {path}: {exc.strerror or exc}") from None


def _pct(values: deque[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None}
    a = np.fromiter(values, np.float64, len(values))
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": round(float(p50), 4), "p99": round(float(p99), 4)}


def release_memory() -> None:
    """Hand freed heap back to the system (glibc's ``malloc_trim``; elsewhere a no-op).

    A reload builds a second onnxruntime session beside the serving one and frees one
    of the two (the old, or a refused new one); glibc keeps the freed tens of MB in
    the process, so every reload raised the high-water RSS: 10-15 MB over the first
    reloads of the shipped model, measured. Trimming after each reload keeps RSS
    where it was (``bench/soak_daemon.py`` reloads four times in a soak)."""
    gc.collect()
    trim()


class Service:
    """``tactedge daemon``: built from a :class:`DaemonConfig`, run with :meth:`run`."""

    def __init__(self, cfg: DaemonConfig, notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        self.notifier = notifier or Notifier.from_env()
        # Unbounded by its type, bounded by the server: MAX_IN_FLIGHT per client at most
        self._requests: queue.Queue[tuple[int, protocol.Request | bytes]] = queue.Queue()
        self._stop = False
        self._hup = False
        self._pred_seq = 0
        self._inf: deque[float] = deque(maxlen=_LATENCY_SAMPLES)
        self._e2e: deque[float] = deque(maxlen=_LATENCY_SAMPLES)
        self._last_period: dict[str, Any] = {}
        self._reloads = {"ok": 0, "failed": 0, "superseded": 0}
        self._reloader = Reloader(self._prepare_model, lambda job: self.notifier.reloading())
        # clients awaiting a reload's reply: their later requests, with arrival numbers
        self._held: dict[int, list[tuple[int, protocol.Request | bytes]]] = {}
        self._asked = 0  # arrival number of the last request (and SIGHUP) taken
        self._release_at: float | None = None  # the collection and trim after a reload
        self._hello = b""
        self._connected = True
        self._down_since: float | None = None
        self._trim_at: float | None = None  # the settled trim after a reload is due then
        self._logs = LogBudget()  # what one client's requests may write to the log
        self.started = time.monotonic()
        self.metrics = MetricsFile(cfg.metrics_file, time.time(), background=True)

    # -- setup -------------------------------------------------------------------------

    def _model_path(self) -> Path:
        if self.cfg.model is not None:
            return Path(self.cfg.model)
        return default_model_path()

    def _open(self) -> tuple[Classifier, FrameSource, PredictionStream]:
        path = self._model_path()
        clf = Classifier(Bundle.from_bytes(read_bundle_file(path), threads=self.cfg.threads,
                                           path=path))
        source = open_sensor(self.cfg.source, reconnect=True)
        try:
            stream = clf.stream(source, self.cfg.stride, emit_no_contact=True)
        except BaseException:
            source.close()
            raise
        return clf, source, stream

    def _stride(self) -> int:
        return self.cfg.stride or self.clf.metadata.window.stride

    def _fusion(self) -> DecisionFusion | None:
        if self.cfg.fuse <= 1:
            return None
        return DecisionFusion(self.cfg.fuse, self._stride(), self.clf.class_names)

    def _make_hello(self) -> bytes:
        g = self.source.geometry
        return protocol.encode({
            "event": "hello",
            "protocol": protocol.PROTOCOL_VERSION,
            "daemon": __version__,
            "pid": os.getpid(),
            # the classifier's: a reload is geometry-checked, so the stream takes it too
            "model": protocol.model_info(self.clf.bundle),
            "source": {"url": self.cfg.source, "geometry": {
                "rows": g.rows, "cols": g.cols, "rate_hz": g.rate_hz, "adc_bits": g.adc_bits}},
            "stride": self._stride(),
            "fuse": self.cfg.fuse,
            "status_period_s": self.cfg.status_period,
            "events": list(protocol.DEFAULT_EVENTS),
            "probabilities": False,
        })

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
        self.scheduling = serve_realtime(self.cfg.realtime_priority, cpus)
        self.fusion = self._fusion()
        self._hello = self._make_hello()
        path = Path(self.cfg.socket) if self.cfg.socket else default_socket_path()
        folder = "existing"
        if self.cfg.socket is None:
            under_manager = os.environ.get("RUNTIME_DIRECTORY") or os.environ.get(
                "XDG_RUNTIME_DIR")
            folder = "create" if under_manager else "private"
        try:
            sock = bind_socket(path, self.cfg.group, folder=folder,
                               backlog=self.cfg.max_clients)
        except BaseException:
            self.source.close()
            raise
        self.server = SocketServer(
            sock, path, lambda: self._hello, self._enqueue, queue_max=self.cfg.client_queue,
            stall_timeout=self.cfg.stall_timeout, max_clients=self.cfg.max_clients,
        )
        self.server.start()
        self.ready_after_s = time.monotonic() - self.started
        log.info("serving %s on %s (model %s, ready after %.3f s)", self.cfg.source, path,
                 self.clf.bundle.digest[:12], self.ready_after_s)
        self.notifier.ready(self._status_text())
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
        self._period_start = now
        self._period_frames = 0
        self._period_preds = 0
        while not self._stop:
            preds = self.stream.poll(POLL_S)
            if self.server.any_frames and len(self.stream.last_batch):
                self.server.publish("frames", protocol.frames_line(self.stream.last_batch))
            if preds:
                self._publish(preds, time.monotonic())
            if self._release_at is not None or self._trim_at is not None:
                self._trims_due(bool(preds))
            self._answer_requests()
            if self._hup:
                self._hup = False
                self._asked += 1
                self._reload(None, "SIGHUP", asked=self._asked)
            if self._reloader.active:
                self._step_reloads()
            now = time.monotonic()
            if wd is not None and now >= next_wd:
                self.notifier.watchdog()  # only from here: proof that this loop runs
                next_wd = now + wd
            self._watch_connection(now)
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
                self._inf.append(p.inference_ms)
                self._e2e.append((time.monotonic() - t_host) * 1e3)
        self._period_preds += len(preds)

    # -- requests, reload --------------------------------------------------------------

    def _enqueue(self, cid: int, req: protocol.Request | bytes) -> None:
        """From the I/O thread: hand a request to this loop."""
        self._requests.put_nowait((cid, req))

    def _answer_requests(self) -> None:
        # Nearly always nothing: a look at the queue's deque (atomic under the GIL) spares
        # the lock and the Empty exception on the path right after a publish
        if not self._requests.queue:
            return
        while True:
            try:
                cid, req = self._requests.get_nowait()
            except queue.Empty:
                return
            self._asked += 1
            held = self._held.get(cid)
            if held is None:
                self._answer(cid, req, self._asked)
            else:  # answered after its reload's reply (at most MAX_IN_FLIGHT wait)
                held.append((self._asked, req))

    def _answer(self, cid: int, req: protocol.Request | bytes, asked: int) -> None:
        """One reply to ``req``, whatever happens: a handler's unexpected exception is
        this request's failure (answered, logged), never the daemon's."""
        try:
            self._answer_one(cid, req, asked)
        except Exception as exc:  # noqa: BLE001 - a request must never stop the daemon
            if isinstance(req, bytes):  # passing a refusal on failed: nothing to answer with
                log.exception("cannot send a refusal to client %d", cid)
            else:
                self._request_failed(cid, req, exc)

    def _request_failed(self, cid: int, req: protocol.Request, exc: Exception) -> None:
        ok, held_back = self._logs.take(("failed", cid))
        if ok:
            log.error("request %r of client %d failed%s", req.kind, cid,
                      f" ({held_back} more not logged)" if held_back else "",
                      exc_info=(type(exc), exc, exc.__traceback__))
        if req.kind == "reload" and self._awaits_reload(cid, req.id):
            return  # its reply comes with its preparation's end
        self.server.send_to(cid, protocol.reply(
            req.kind, req.id, False, f"the daemon could not answer this request "
            f"({type(exc).__name__}: {str(exc)[:200]})"))
        if req.kind == "reload" and cid in self._held:
            self._release(cid)

    def _awaits_reload(self, cid: int, rid: Any) -> bool:
        jobs = (self._reloader.running, self._reloader.pending)
        return any((cid, rid) in job.waiters for job in jobs if job is not None)

    def _answer_one(self, cid: int, req: protocol.Request | bytes, asked: int) -> None:
        if isinstance(req, bytes):  # a refusal, kept in order with the other replies
            self.server.send_to(cid, req)
        elif req.kind == "subscribe":
            sub = self.server.subscribe(cid, req.args.get("events"),
                                        req.args.get("probabilities"))
            if sub is not None:
                self.server.send_to(cid, protocol.reply("subscribe", req.id, True,
                                                        subscription=sub))
        elif req.kind == "status":
            body = self._status_body(time.monotonic())
            self.server.send_to(cid, protocol.reply("status", req.id, True, status=body))
        elif req.kind == "reload":
            self._held[cid] = []  # its later requests wait for this reply
            self._reload(req.args.get("model"), "request", [(cid, req.id)], asked)

    def _reply_reloads(self, waiters: Sequence[tuple[int, Any]], ok: bool,
                       why: str | None) -> None:
        """Answer reload requests, then the requests their clients sent meanwhile."""
        model = protocol.model_info(self.clf.bundle)
        for cid, rid in waiters:
            self.server.send_to(cid, protocol.reply("reload", rid, ok, None if ok else why,
                                                    model=model))
        for cid in dict.fromkeys(cid for cid, _ in waiters):  # each client once, in order
            self._release(cid)

    def _release(self, cid: int) -> None:
        """Answer what ``cid`` sent while its reload was prepared, up to its next reload."""
        held = self._held.pop(cid, None) or []
        i = 0
        while i < len(held):
            if cid in self._held:  # one of them was a reload: the rest wait for it
                self._held[cid].extend(held[i:])
                return
            asked, req = held[i]
            i += 1
            if isinstance(req, bytes) or req.kind != "reload":
                self._answer(cid, req, asked)
                continue
            # A run of reloads of one model: one preparation answers them all (it starts
            # after every one of them was sent), so a client's burst costs one, not N.
            name, run = req.args.get("model"), [(cid, req.id)]
            while i < len(held):
                asked_next, nxt = held[i]
                if (isinstance(nxt, bytes) or nxt.kind != "reload"
                        or nxt.args.get("model") != name):
                    break
                run.append((cid, nxt.id))
                asked = asked_next
                i += 1
            self._held[cid] = []
            self._reload(name, "request", run, asked)

    def _prepare_model(self, path: Path) -> Any:
        """In the reload thread: load, check against the skin, run once; no swap."""
        return self.clf.prepare(path, geometry=self.source.geometry,
                                data=read_bundle_file(path))

    def _reload(self, name: str | None, origin: str,
                waiters: Sequence[tuple[int, Any]] = (), asked: int = 0) -> None:
        """Ask for a reload (SIGHUP: ``name`` None, the configured model; a request: a
        name in --models-dir or None). A name refused before any file is read is
        answered at once; otherwise the bundle is prepared off this loop
        (:mod:`tactedge.daemon.reloader`) and :meth:`_reload_done` swaps it in."""
        try:
            path = self._model_path() if name is None else resolve_model_name(
                self.cfg.models_dir, name)
        except TactedgeError as exc:
            self._refuse_name(name, waiters, str(exc))
            return
        lost, winner = self._reloader.request(name, origin, path, waiters, asked)
        if lost is not None:
            self._reloads["superseded"] += 1

            def what(job: ReloadJob) -> str:
                return "the configured model" if job.name is None else repr(job.name)

            log.info("reload of %s (%s) superseded by a later one of %s", what(lost),
                     lost.origin, what(winner))
            self._reply_reloads(lost.waiters, False,
                                f"superseded by a later reload request of {what(winner)}")

    def _refuse_name(self, name: str | None, waiters: Sequence[tuple[int, Any]],
                     why: str) -> None:
        """A name refused before any file is read: its reply alone. Nothing is announced
        (no RELOADING=1 / READY=1, no model event: nothing changed for anyone else), and
        what it logs is bounded per client: a loop of refused names costs its sender
        only its replies."""
        self._reloads["failed"] += 1
        cid = waiters[0][0] if waiters else None
        ok, held_back = self._logs.take(("refused", cid))
        if ok:
            log.warning("reload of %s refused%s: %s",
                        "the configured model" if name is None else "a name",
                        f" ({held_back} more from this client not logged)" if held_back
                        else "", why)
        self._reply_reloads(waiters, False, why)

    def _step_reloads(self) -> None:
        """Collect a finished preparation (and start a waiting one when it is due)."""
        done = self._reloader.step(time.monotonic())
        if done is not None:
            self._reload_done(done)

    def _reload_done(self, job: ReloadJob) -> None:
        """On the loop: swap in what the reload thread prepared, or keep the old model."""
        if job.prepared is not None:
            self.clf.swap(job.prepared)
            job.prepared = None
            if self.fusion is not None:
                self.fusion.stride = self._stride()
                self.fusion.set_classes(self.clf.class_names)
        self._finish_reload(job, job.error)

    def _finish_reload(self, job: ReloadJob, why: str | None) -> None:
        """Count, log and tell everyone: the model event, then each requester's reply."""
        ok = why is None
        self._reloads["ok" if ok else "failed"] += 1
        digest = self.clf.bundle.digest[:12]
        key = ("prepared", job.waiters[0][0] if job.waiters else None)
        logged, held_back = (True, 0) if job.origin != "request" else self._logs.take(key)
        more = f" ({held_back} more reloads of this client not logged)" if held_back else ""
        if logged and ok:
            log.info("reloaded (%s): model now %s%s", job.origin, digest, more)
        elif logged:
            log.warning("reload (%s) refused, model %s keeps serving%s: %s", job.origin,
                        digest, more, why)
        doc: dict[str, Any] = {"event": "model", "ok": ok, "origin": job.origin,
                               "requested": job.name,
                               "model": protocol.model_info(self.clf.bundle)}
        if why is not None:
            doc["reason"] = why
        # A file was read (served or refused): hand its memory back, right after
        # the next publish. Never for a name refused before any file is opened: the
        # collection and trim take 6 ms of this loop (p50) and return heap the loop
        # re-touches at once (a client asking four times a second kept RSS sawing by
        # 3.5 MB in the soak).
        now = time.monotonic()
        self._release_at = now
        self._trim_at = now + TRIM_AFTER_RELOAD_S
        self._hello = self._make_hello()
        self.server.publish("model", protocol.encode(doc))
        self.notifier.ready(self._status_text())
        self._reply_reloads(job.waiters, ok, why)

    # -- status ------------------------------------------------------------------------

    def _watch_connection(self, now: float) -> None:
        connected = self.source.connected
        if connected == self._connected:
            return
        self._connected = connected
        self._down_since = None if connected else now
        if connected:
            log.warning("the skin is back")
        else:
            log.warning("the skin is unplugged; waiting for it (the service keeps running)")
        self._publish_status(now)  # at once, not at the period's end: watchers act on it

    def _status_text(self) -> str:
        clients = self.server.clients if hasattr(self, "server") else 0
        model = self.clf.bundle.digest[:12]
        if not self.source.connected:
            since = 0.0 if self._down_since is None else time.monotonic() - self._down_since
            return (f"skin UNPLUGGED for {since:.0f} s, waiting for it; model {model}; "
                    f"{clients} clients")
        rate = self._last_period.get("prediction_rate_hz")
        rate_text = "" if rate is None else f"{rate:.1f} windows/s; "
        return f"serving; skin connected; {rate_text}model {model}; {clients} clients"

    def _publish_status(self, now: float) -> None:
        dt = max(now - self._period_start, 1e-9)
        frames = self.stream.stats.frames
        self._last_period = {
            "period_s": round(dt, 4),
            "frame_rate_hz": round((frames - self._period_frames) / dt, 2),
            "prediction_rate_hz": round(self._period_preds / dt, 2),
            "latency_ms": {"inference": _pct(self._inf), "end_to_end": _pct(self._e2e),
                           "windows": len(self._inf)},
        }
        self.metrics.observe_ms(self._inf, self._e2e)
        self._inf.clear()
        self._e2e.clear()
        self._period_start, self._period_frames, self._period_preds = now, frames, 0
        body = self._status_body(now)
        self.server.publish("status", protocol.encode({"event": "status", **body}))
        self.metrics.write(body)
        self.notifier.status(self._status_text())

    def _status_body(self, now: float) -> dict[str, Any]:
        stats = asdict(self.stream.stats)
        stats.pop("extra", None)
        c = self.server.counters
        source: dict[str, Any] = {"url": self.cfg.source, "connected": self.source.connected,
                                  "counters": self.source.counters.as_dict()}
        injected = getattr(self.source, "injected", None)
        if injected is not None:  # sim://: what the emulator did, the ground truth of a soak
            source["injected"] = injected.as_dict()
        return {
            "uptime_s": round(now - self.started, 3),
            "source": source,
            "stream": stats,
            **self._last_period,
            "clients": {"connected": self.server.clients, **asdict(c)},
            "model": self.clf.bundle.digest,
            "stream_model": self.stream.model.digest,
            "reloads": dict(self._reloads),
            "fuse": self.cfg.fuse,
            "predictions": self._pred_seq,
            "baseline": _baseline_status(self.stream.tracker),
            "scheduling": self.scheduling.to_dict(),
        }


def _baseline_status(tracker: Any) -> dict[str, Any] | None:
    """The stream's baseline tracker as the status shows it (None: the model asks for none):
    each taxel's drift from the bundle's reference in raw digits, its state and counters."""
    if tracker is None:
        return None
    return {"drift": [round(float(v), 3) for v in tracker.drift], "state": tracker.state,
            **tracker.counters()}
