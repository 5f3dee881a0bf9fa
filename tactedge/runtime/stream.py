"""A live stream classified: :meth:`Classifier.stream`'s iterator.

Frames from a :class:`~tactedge.sources.FrameSource` go into the C
:class:`~tactedge.Windower`, which is split at every gap the source reports
(``FrameBatch.lost_before``); windows that span a gap are dropped and counted, never
classified. When the bundle carries a contact gate, windows not in steady contact are
counted and kept from the model; when it asks for baseline tracking, the frames go
through the tracker on their way into the windower, and a device reset or reconnect
of the source puts it back at the reference.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Generator, Iterable, Iterator
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from tactedge.errors import BundleGeometryError, ConfigError
from tactedge.frame import FrameBatch, source_restarts
from tactedge.geometry import SensorGeometry
from tactedge.preprocess import BaselineTracker, Normalizer, Windower, softmax_argmax
from tactedge.preprocess.gate import frames_above
from tactedge.preprocess.windowing import Windows
from tactedge.runtime.baseline import make_tracker
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.cutter import gap_runs
from tactedge.runtime.metadata import BundleMetadata
from tactedge.runtime.prediction import NO_PROBS, Prediction, StreamStats
from tactedge.runtime.serving import BoundCall, Serving, gate_threshold, infer

__all__ = ["PredictionStream"]

log = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]


class ServedModels(Protocol):
    """What a stream needs of its classifier: the model served now, swapped on reload."""

    _serving: Serving

    @property
    def metadata(self) -> BundleMetadata: ...

    def check_geometry(self, geometry: SensorGeometry) -> None: ...


class PredictionStream(Iterator[Prediction]):
    """The iterator :meth:`Classifier.stream` returns; ``.stats`` counts as it goes.

    Two ways to drive it, one at a time: iterate (blocks until the next prediction),
    or :meth:`poll` (reads at most one batch and gives control back, so a service
    loop can tick a watchdog while the skin is silent or unplugged). Both run the
    same per-batch code.
    """

    def __init__(
        self, clf: ServedModels, source: Any, stride: int | None, emit_no_contact: bool = False
    ) -> None:
        if stride is not None and stride < 1:
            raise ConfigError(f"stride must be >= 1, got {stride}")
        geometry = getattr(source, "geometry", None)
        if geometry is not None:
            clf.check_geometry(geometry)
        self._clf = clf
        self._source: Iterable[FrameBatch] = source
        self._geometry: SensorGeometry | None = geometry
        self._stride = stride
        self._emit_no_contact = emit_no_contact
        self.stats = StreamStats()
        self.last_batch = FrameBatch.empty(clf.metadata.geometry.taxels)  # the one poll() read
        self._serving = clf._serving
        self._refused: Serving | None = None  # a reloaded model this source cannot feed
        self._tracker = self._make_tracker(self._serving.bundle.metadata)
        self._resets_seen = source_restarts(self._source) if self._tracker is not None else 0
        self._reset_pending = False
        self._softmax = softmax_argmax
        # one window at a time, into buffers kept: (the model, its bound call or None)
        self._bound: tuple[Serving, BoundCall | None] | None = None
        self._windower = self._make_windower(self._serving.bundle.metadata)
        self._gen = self._run()

    @property
    def model(self) -> Bundle:
        """The bundle this stream classifies with now (it may lag a refused reload)."""
        return self._serving.bundle

    def __iter__(self) -> PredictionStream:
        return self

    def __next__(self) -> Prediction:
        return next(self._gen)

    def close(self) -> None:
        self._gen.close()

    def poll(self, timeout: float) -> list[Prediction]:
        """Read at most one batch (``source.read(timeout)``) and classify it.

        Returns the predictions it produced: an empty list when ``timeout`` seconds
        pass without frames (a silent or unplugged skin) or when the batch completed
        no window. Needs a source with ``read(timeout)`` (every FrameSource).
        """
        read = getattr(self._source, "read", None)
        if read is None:
            raise ConfigError("poll() needs a source with read(timeout), e.g. a FrameSource")
        batch: FrameBatch = read(timeout)
        self.last_batch = batch  # the daemon forwards it to the clients that ask for frames
        return self._process(batch)

    @property
    def tracker(self) -> BaselineTracker | None:
        """The baseline tracker this stream applies (None: the bundle asks for none)."""
        return self._tracker

    def _take_reset(self) -> None:
        self._reset_pending = False
        if self._tracker is not None:
            self._tracker.reset()

    def _make_tracker(self, meta: BundleMetadata) -> BaselineTracker | None:
        tracking, gate = meta.baseline_tracking, meta.contact_gate
        if tracking is None or gate is None:
            return None
        return make_tracker(tracking, meta.normalization, gate.frame_threshold,
                            meta.geometry.rate_hz)

    def _make_windower(self, meta: BundleMetadata) -> Any:
        # This stream's own normalizer, fused into the C windower: windows come out
        # normalized in the windower's buffer, with no extra pass or copy.
        self._norm = Normalizer.from_dict(meta.normalization)
        stride = self._stride or meta.window.stride
        # reuse: each push's windows are classified before the next push
        return Windower(meta.window.length, stride, meta.geometry.taxels, normalizer=self._norm,
                        frame_threshold=gate_threshold(self._serving), tracker=self._tracker,
                        reuse=True)

    def _run(self) -> Generator[Prediction, None, None]:
        stats = self.stats
        for batch in self._source:
            for p in self._process(batch, count=False):
                stats.predictions += p.index >= 0  # as yielded: a consumer may stop early
                yield p

    def _follow_reload(self) -> None:
        """Take the classifier's new model, unless this stream's source cannot feed it."""
        new_serving = self._clf._serving
        old, new = self._serving.bundle.metadata, new_serving.bundle.metadata
        self.stats.reloads_seen += 1
        if self._geometry is not None:
            try:
                new_serving.bundle.check_geometry(self._geometry)
            except BundleGeometryError as exc:
                if self._refused is not new_serving:
                    self._refused = new_serving
                    self.stats.reloads_refused += 1
                    log.warning("stream keeps its model: the reloaded one is refused: %s", exc)
                return
        self._serving = new_serving
        # Another tracking (or gate, or normalization, which its contact test reads)
        # starts a new tracker at the new reference; the same one keeps following.
        tracked = ("baseline", "contact", "normalization", "geometry")
        if any(getattr(new, k) != getattr(old, k) for k in tracked):
            self._tracker = self._make_tracker(new)
            self._resets_seen = source_restarts(self._source)
            self._windower.tracker = self._tracker
        # A new window shape needs a new Windower; the same shape keeps the history.
        if (new.window, new.geometry, new.normalization) != (
            old.window,
            old.geometry,
            old.normalization,
        ):
            self._windower = self._make_windower(new)
        else:
            self._windower.frame_threshold = gate_threshold(new_serving)

    def _process(self, batch: FrameBatch, count: bool = True) -> list[Prediction]:
        """Everything one batch does: split at gaps, window, gate, classify.

        Plain calls and lists, no generators: the daemon classifies ten windows a
        second, so each of these steps runs on a cold CPU (see ``docs/daemon.md``).
        ``count``: add the classified windows to ``stats.predictions`` (the iterator
        counts them as it yields them instead)."""
        out: list[Prediction] = []
        n = len(batch)
        if n == 0:
            return out  # a read timeout; nothing to do
        stats = self.stats
        if self._clf._serving is not self._serving and self._clf._serving is not self._refused:
            self._follow_reload()
        stats.batches += 1
        stats.frames += n
        lost = batch.lost_before
        if self._tracker is not None:
            resets = source_restarts(self._source)
            if resets != self._resets_seen:
                # The skin restarted within this batch, at its first discontinuity (the
                # decoder marks one at every reset and reconnect): from there on its
                # old no-contact level no longer holds.
                self._resets_seen = resets
                self._reset_pending = True
                if not lost.any():
                    self._take_reset()
        if not lost.any():  # nearly every batch: one run of frames, nothing lost before it
            classified = self._segment(batch, 0, batch.taxels, out)
        else:
            stats.lost_frames += int(lost[lost > 0].sum())
            classified = 0
            for a, b in gap_runs(lost):
                if lost[a] > 0 and self._reset_pending:
                    self._take_reset()
                if lost[a] > 0 and self._windower.frames_pushed > 0:
                    self._windower.mark_gap()
                    stats.gaps += 1
                classified += self._segment(batch, a, batch.taxels[a:b], out)
        if count:
            stats.predictions += classified
        return out

    def _segment(
        self, batch: FrameBatch, a: int, frames: npt.NDArray[Any], out: list[Prediction]
    ) -> int:
        """Frames ``a ..`` of ``batch`` (no gap among them): window, gate, classify.

        Appends the windows' predictions to ``out`` in time order, classified and
        (``emit_no_contact``) idle; returns how many were classified."""
        serving, windower, stats = self._serving, self._windower, self.stats
        base = windower.frames_pushed
        win = windower.push(frames)
        stats.nonfinite, stats.saturated = self._norm.nonfinite, self._norm.saturated
        ends: list[int] = win.end.tolist()
        m = len(ends)
        if m == 0:
            return 0
        stats.windows += m
        take, timeline = _triage(serving, win, windower, stats, self._emit_no_contact)
        if not timeline:
            return 0
        # per window: its last frame's index in the batch
        last = [a + e - 1 - base for e in ends]
        if len(take) == len(timeline):  # nothing idle to interleave
            data = win.data if len(take) == m else np.ascontiguousarray(win.data[take])
            out += self._classify(serving, data, [last[i] for i in take], batch)
            return len(take)
        now = time.monotonic()
        classified: Iterator[Prediction] = iter(())
        if take:
            data = np.ascontiguousarray(win.data[take])
            classified = iter(self._classify(serving, data, [last[i] for i in take], batch))
        kept = set(take)
        digest = serving.bundle.digest
        t_device, seqs, t_host = batch.t_device, batch.seq, batch.t_host
        for i in timeline:
            if i in kept:
                out.append(next(classified))
                continue
            j = last[i]
            out.append(Prediction(None, -1, 0.0, NO_PROBS, t_device.item(j),
                                  (now - t_host.item(j)) * 1e3, 0.0, seqs.item(j), digest))
        return len(take)

    def _classify(
        self, serving: Serving, data: F32, last: list[int], batch: FrameBatch
    ) -> list[Prediction]:
        """Windows ``data`` whose last frames are ``batch[last]``: one inference, then
        one softmax pass (C) and a Prediction each."""
        t_device, seqs, t_host = batch.t_device, batch.seq, batch.t_host
        times = [(t_device.item(j), seqs.item(j), t_host.item(j)) for j in last]
        bound = None
        if len(last) == 1:
            self._bound = _bound_for(self._bound, serving)
            bound = self._bound[1]
        t0 = time.perf_counter()
        # already normalized by the fused Windower
        logits = infer(serving, data)[0] if bound is None else bound(data)
        infer_ms = (time.perf_counter() - t0) * 1e3  # the model's own time, nothing else
        probs, best = self._softmax(logits, inplace=True)
        now = time.monotonic()
        names = serving.bundle.metadata.class_names
        digest = serving.bundle.digest
        if bound is not None:  # the bound buffer is the next window's: the prediction's own
            (k,), (te, sq, th) = best, times[0]
            return [Prediction(names[k], k, probs.item(0, k), probs[0].copy(), te,
                               (now - th) * 1e3, infer_ms, sq, digest)]
        out = [
            Prediction(names[k], k, probs.item(i, k), probs[i], te, (now - th) * 1e3, infer_ms,
                       sq, digest)
            for i, (k, (te, sq, th)) in enumerate(zip(best, times, strict=True))
        ]
        return out


def _bound_for(bound: tuple[Serving, BoundCall | None] | None, serving: Serving
               ) -> tuple[Serving, BoundCall | None]:
    """A stream's bound one-window call of ``serving``: ``bound`` while it is of that model,
    else a new one (first use, a reload); None where the graph cannot be bound."""
    if bound is not None and bound[0] is serving:
        return bound
    return serving, BoundCall.of(serving)


def _triage(serving: Serving, win: Windows, windower: Any, stats: StreamStats,
            emit_no_contact: bool) -> tuple[list[int], list[int]]:
    """Which of one push's windows to classify, and (``emit_no_contact``) every window
    to answer for, in time order; those spanning a gap or out of contact are counted."""
    length = windower.length
    spans: list[bool] = win.spans_gap.tolist()
    gate = serving.gate
    above: list[int] | None = None
    if gate is not None:
        counts = win.frames_above
        if counts is None or windower.frame_threshold != gate.frame_threshold:
            counts = frames_above(win.data, gate.frame_threshold)
        above = counts.tolist()
    verdict = None if gate is None else gate.in_contact_count
    take: list[int] = []  # windows to classify
    timeline: list[int] = []  # with emit_no_contact: window indices in time order
    for i in range(len(spans)):
        if spans[i]:
            stats.dropped_gap += 1
            continue
        if verdict is not None and above is not None and not verdict(above[i], length):
            stats.no_contact += 1
            if emit_no_contact:
                timeline.append(i)
            continue
        take.append(i)
        timeline.append(i)
    return take, timeline
