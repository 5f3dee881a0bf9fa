"""The robot-side classifier: windows in, :class:`Prediction` out.

``Classifier.stream(source)`` is the whole robot road in one loop: frames from a
:class:`~tactedge.sources.FrameSource` go into the C :class:`~tactedge.Windower`,
which is split at every gap the source reports (``FrameBatch.lost_before``);
windows that span a gap are dropped and counted, never classified, because a
window stitched across lost frames is not a sweep the model was trained on. The
rest come out of the C windower already normalized exactly as in training (the
bundle's ``Normalizer``, fused into the same pass) in a numpy-owned float32
buffer that goes to onnxruntime as a ``[m, 1, L, T]`` view, without another copy.

When the bundle carries a contact gate (:mod:`tactedge.runtime.contact`), windows
not in steady contact are counted (``stats.no_contact``) and never reach the
model: the model only knows materials, so "nothing touched" must be decided
before it is asked. ``stream(..., emit_no_contact=True)`` also yields them, as a
:class:`Prediction` with ``label None`` and ``index -1``.

When the bundle asks for baseline tracking (:mod:`tactedge.runtime.baseline`), the
stream's frames go through the per-taxel no-contact tracker on their way into the
windower (fused into the C ring write): the model sees every frame minus its taxels'
drift from the bundle's reference. ``PredictionStream.tracker`` is that tracker; a
device reset or reconnect of the source puts it back at the reference.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import BundleCorruptError, BundleGeometryError, ConfigError, PreprocessError
from tactedge.frame import FrameBatch
from tactedge.geometry import SensorGeometry
from tactedge.preprocess.gate import frames_above
from tactedge.runtime.baseline import make_tracker
from tactedge.runtime.bundle import MAX_BATCH, Bundle
from tactedge.runtime.contact import ContactGate
from tactedge.runtime.metadata import BundleMetadata

if TYPE_CHECKING:
    from tactedge.preprocess import BaselineTracker, Normalizer

__all__ = ["Classifier", "Prediction", "PredictionStream", "StreamStats", "softmax"]

log = logging.getLogger(__name__)

# Largest batch handed to onnxruntime at once: bounds memory on the robot (bundle.py).
_CHUNK = MAX_BATCH

F32 = npt.NDArray[np.float32]
# The probabilities of a window not in contact: none (shared, read-only).
_NO_PROBS: F32 = np.zeros(0, np.float32)
_NO_PROBS.flags.writeable = False


def softmax(logits: npt.ArrayLike) -> F32:
    """Row-wise softmax, stable for any finite logits (the max is subtracted first)."""
    z = np.asarray(logits, dtype=np.float32)
    z = z - z.max(axis=-1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=-1, keepdims=True)
    out: F32 = z
    return out


@dataclass(frozen=True, slots=True)
class Prediction:
    """One classified window (or, with ``emit_no_contact``, one window not in contact).

    A window the contact gate turned away has ``label None``, ``index -1``,
    ``confidence 0.0``, empty ``probabilities`` and ``inference_ms 0.0``.

    ``t_end``: device time (µs) of the window's last frame. ``latency_ms``: host time
    from that frame's arrival (``FrameBatch.t_host``) to this prediction being ready;
    ``inference_ms``: the part of it spent in the onnxruntime call. ``seq_end``: the
    device sequence number of the last frame. ``model``: the :attr:`Bundle.digest` of
    the model that made it (across a hot reload, which model said what).
    """

    label: str | None
    index: int
    confidence: float
    probabilities: F32
    t_end: int
    latency_ms: float
    inference_ms: float = 0.0
    seq_end: int = -1
    model: str = ""


@dataclass
class StreamStats:
    """Counters of one :meth:`Classifier.stream` (mutable: it grows as the stream runs)."""

    frames: int = 0
    batches: int = 0
    nonfinite: int = 0  # values the normalizer replaced (NaN / ±Inf from the source)
    saturated: int = 0  # values at the ADC maximum (a hard press), counted per window
    gaps: int = 0
    lost_frames: int = 0
    windows: int = 0
    dropped_gap: int = 0
    no_contact: int = 0  # windows the contact gate kept from the model (not in predictions)
    predictions: int = 0
    reloads_seen: int = 0
    reloads_refused: int = 0  # reloaded models this stream's source cannot feed (kept the old)
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class _Serving:
    """What one model version needs; swapped whole on reload, so a reader never mixes two."""

    bundle: Bundle
    normalizer: Normalizer  # predict()'s; guarded by ``lock`` (instances are not thread-safe)
    fixed_batch: int | None
    gate: ContactGate | None
    lock: threading.Lock = field(default_factory=threading.Lock)


PreparedModel = _Serving
"""A bundle loaded, checked and run once, not yet served (:meth:`Classifier.prepare`)."""


def _serving(bundle: Bundle) -> _Serving:
    from tactedge.preprocess import Normalizer

    meta = bundle.metadata
    try:
        normalizer = Normalizer.from_dict(meta.normalization)
    except (ConfigError, PreprocessError) as exc:
        raise BundleCorruptError(f"the bundle's normalization is refused: {exc}") from exc
    dim0 = bundle.session.get_inputs()[0].shape[0]
    fixed = dim0 if isinstance(dim0, int) and dim0 > 0 else None
    serving = _Serving(bundle, normalizer, fixed, meta.contact_gate)
    # Run once on a neutral window: a bundle that loads but cannot run is refused here,
    # before it replaces anything (and the first live window does not pay the warm-up).
    # Then once on the largest batch a call takes, so that the session's memory is at
    # its ceiling before it serves: a backlog of windows later (a read after a stall)
    # does not raise the process's RSS for good.
    zeros = np.zeros((fixed or _CHUNK, meta.window.length, meta.geometry.taxels), np.float32)
    _infer(serving, zeros[:1] if fixed is None else zeros)
    if fixed is None:
        _infer(serving, zeros)
    return serving


def _infer(serving: _Serving, x: F32) -> tuple[F32, F32]:
    """``x: [m, L, T]`` normalized float32 → ``(logits [m, K], embedding [m, D])``."""
    m, length, taxels = x.shape
    x4 = x.reshape(m, 1, length, taxels)  # a view: no copy
    step = serving.fixed_batch or _CHUNK
    if m <= step and (serving.fixed_batch is None or m == step):
        return serving.bundle.run(x4)
    outs = [serving.bundle.run(x4[i : i + step]) for i in range(0, m, step)]
    return (
        np.concatenate([o[0] for o in outs]),
        np.concatenate([o[1] for o in outs]),
    )


class Classifier:
    """A bundle ready to classify raw windows or a live stream; hot-reloadable."""

    def __init__(self, bundle: Bundle) -> None:
        self._serving = _serving(bundle)
        self._lock = threading.Lock()
        self._version = 0

    @classmethod
    def load(cls, path: str | os.PathLike[str], threads: int = 1) -> Classifier:
        return cls(Bundle.load(path, threads=threads))

    # -- the model being served ------------------------------------------------------------

    @property
    def bundle(self) -> Bundle:
        return self._serving.bundle

    @property
    def metadata(self) -> BundleMetadata:
        return self._serving.bundle.metadata

    @property
    def class_names(self) -> tuple[str, ...]:
        return self.metadata.class_names

    @property
    def normalizer(self) -> Normalizer:
        return self._serving.normalizer

    def reload(
        self, path: str | os.PathLike[str], *, geometry: SensorGeometry | None = None
    ) -> BundleMetadata:
        """Serve the bundle at ``path`` instead, or raise and keep serving the old one.

        The new bundle is loaded, validated, checked against ``geometry`` (the source
        it must serve; :class:`~tactedge.errors.BundleGeometryError` if it cannot feed
        it) and run once, all before the swap; any
        :class:`~tactedge.errors.BundleError` leaves the current model untouched.
        Streams pick the new model up at their next batch; a stream whose source
        cannot feed it keeps the model it had (``stats.reloads_refused``).
        """
        return self.swap(self.prepare(path, geometry=geometry))

    def prepare(
        self, path: str | os.PathLike[str], *, geometry: SensorGeometry | None = None,
        data: bytes | None = None,
    ) -> PreparedModel:
        """The first half of :meth:`reload`, which changes nothing: load, validate,
        check against ``geometry`` and run once the bundle at ``path``, for
        :meth:`swap`. Raises like :meth:`reload`. Safe to call from another thread
        while this classifier serves (the daemon prepares off its serving loop, which
        then only swaps). ``data``: the file's bytes, when the caller has read them."""
        threads = self.bundle.threads
        bundle = (Bundle.load(path, threads=threads) if data is None
                  else Bundle.from_bytes(data, threads=threads, path=Path(path)))
        if geometry is not None:
            bundle.check_geometry(geometry)
        return _serving(bundle)

    def swap(self, prepared: PreparedModel) -> BundleMetadata:
        """Serve ``prepared`` (from :meth:`prepare`) from now on; streams take it at
        their next batch, as after :meth:`reload`."""
        if not isinstance(prepared, _Serving):
            raise ConfigError(f"swap() takes what prepare() returns, not {type(prepared).__name__}")
        with self._lock:
            self._serving = prepared
            self._version += 1
        return prepared.bundle.metadata

    def check_geometry(self, geometry: SensorGeometry) -> None:
        """:class:`BundleGeometryError` unless a source of ``geometry`` can feed this model."""
        self.bundle.check_geometry(geometry)

    # -- classification -------------------------------------------------------------------

    def predict(self, raw: npt.ArrayLike) -> tuple[F32, F32]:
        """``raw: [N, L, T]`` (or ``[L, T]``) raw sensor units → ``(logits, embedding)``.

        Applies the bundle's normalization first; ``logits: [N, K]``, ``embedding: [N, D]``.
        """
        serving = self._serving
        x = self._prepare(serving, raw)
        return _infer(serving, x)

    @property
    def contact_gate(self) -> ContactGate | None:
        """The served bundle's contact gate; None when it has none (nothing is gated)."""
        return self._serving.gate

    def in_contact(self, raw: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """``raw: [N, L, T]`` (or ``[L, T]``) → ``bool [N]``: the contact gate's verdict.

        All True for a bundle without a gate. :meth:`predict` itself stays ungated.
        """
        serving = self._serving
        x = self._prepare(serving, raw)
        if serving.gate is None:
            return np.ones(x.shape[0], dtype=bool)
        return serving.gate.in_contact(x)

    def classify(self, raw: npt.ArrayLike) -> list[Prediction]:
        """Like :meth:`predict`, as :class:`Prediction` objects (no device times: ``t_end`` -1)."""
        t0 = time.perf_counter()
        logits, _ = self.predict(raw)
        ms = (time.perf_counter() - t0) * 1e3
        names = self.class_names
        digest = self.bundle.digest
        return [_prediction(names, p, -1, -1, ms, ms, digest) for p in softmax(logits)]

    def stream(
        self, source: Any, stride: int | None = None, *, emit_no_contact: bool = False
    ) -> PredictionStream:
        """Classify a :class:`~tactedge.sources.FrameSource` (any iterable of FrameBatch)
        with a sliding window of the bundle's length every ``stride`` frames (default:
        the bundle's stride). The caller keeps ownership of ``source``.

        Windows the contact gate refuses are counted in ``stats.no_contact``; with
        ``emit_no_contact`` they are also yielded (``label None``, ``index -1``), in
        time order with the classified ones, so a controller sees "nothing touched"."""
        return PredictionStream(self, source, stride, emit_no_contact)

    def _prepare(self, serving: _Serving, raw: npt.ArrayLike) -> F32:
        meta = serving.bundle.metadata
        a = np.asarray(raw)
        if a.ndim == 2:
            a = a[None]
        want = (meta.window.length, meta.geometry.taxels)
        if a.ndim != 3 or a.shape[1:] != want:
            raise ConfigError(
                f"expected raw windows [N, {want[0]}, {want[1]}], got shape {list(a.shape)}"
            )
        # The normalizer reads uint8/uint16/float32 directly: one pass, one new buffer.
        with serving.lock:
            out: F32 = serving.normalizer(a)
        return out


def _prediction(
    names: tuple[str, ...],
    probs: F32,
    t_end: int,
    seq_end: int,
    latency: float,
    infer: float,
    model: str,
) -> Prediction:
    k = int(np.argmax(probs))
    return Prediction(
        label=names[k],
        index=k,
        confidence=float(probs[k]),
        probabilities=probs,
        t_end=t_end,
        latency_ms=latency,
        inference_ms=infer,
        seq_end=seq_end,
        model=model,
    )


class PredictionStream(Iterator[Prediction]):
    """The iterator :meth:`Classifier.stream` returns; ``.stats`` counts as it goes.

    Two ways to drive it, one at a time: iterate (blocks until the next prediction),
    or :meth:`poll` (reads at most one batch and gives control back, so a service
    loop can tick a watchdog while the skin is silent or unplugged). Both run the
    same per-batch code.
    """

    def __init__(
        self, clf: Classifier, source: Any, stride: int | None, emit_no_contact: bool = False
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
        self._refused: _Serving | None = None  # a reloaded model this source cannot feed
        self._tracker = self._make_tracker(self._serving.bundle.metadata)
        self._resets_seen = self._source_resets() if self._tracker is not None else 0
        self._reset_pending = False
        from tactedge.preprocess import softmax_argmax

        self._softmax = softmax_argmax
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
        from tactedge.preprocess import Normalizer, Windower

        # This stream's own normalizer, fused into the C windower: windows come out
        # normalized in their own numpy buffer, with no extra pass or copy.
        self._norm = Normalizer.from_dict(meta.normalization)
        stride = self._stride or meta.window.stride
        return Windower(meta.window.length, stride, meta.geometry.taxels, normalizer=self._norm,
                        frame_threshold=_gate_threshold(self._serving), tracker=self._tracker)

    def _source_resets(self) -> int:
        """Device resets and reconnects the source has counted (a new boot of the skin,
        or maybe another skin: the tracked baseline no longer holds): ``FrameSource.
        restarts``, read every batch; 0 for a source that counts neither."""
        restarts = getattr(self._source, "restarts", None)
        return restarts if isinstance(restarts, int) else 0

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
            self._resets_seen = self._source_resets()
            self._windower.tracker = self._tracker
        # A new window shape needs a new Windower; the same shape keeps the history.
        if (new.window, new.geometry, new.normalization) != (
            old.window,
            old.geometry,
            old.normalization,
        ):
            self._windower = self._make_windower(new)
        else:
            self._windower.frame_threshold = _gate_threshold(new_serving)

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
            resets = self._source_resets()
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
            cuts = np.flatnonzero(lost > 0)
            stats.lost_frames += int(lost[cuts].sum())
            starts = [0, *[int(c) for c in cuts if c > 0], n]
            classified = 0
            for a, b in zip(starts[:-1], starts[1:], strict=True):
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
        spans: list[bool] = win.spans_gap.tolist()
        gate = serving.gate
        above: list[int] | None = None
        if gate is not None:
            counts = win.frames_above
            if counts is None or windower.frame_threshold != gate.frame_threshold:
                counts = frames_above(win.data, gate.frame_threshold)
            above = counts.tolist()
        length = windower.length
        verdict = None if gate is None else gate.in_contact_count
        take: list[int] = []  # windows to classify
        timeline: list[int] = []  # with emit_no_contact: window indices in time order
        for i in range(m):
            if spans[i]:
                stats.dropped_gap += 1
                continue
            if verdict is not None and above is not None and not verdict(above[i], length):
                stats.no_contact += 1
                if self._emit_no_contact:
                    timeline.append(i)
                continue
            take.append(i)
            timeline.append(i)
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
            out.append(Prediction(None, -1, 0.0, _NO_PROBS, t_device.item(j),
                                  (now - t_host.item(j)) * 1e3, 0.0, seqs.item(j), digest))
        return len(take)

    def _classify(
        self, serving: _Serving, data: F32, last: list[int], batch: FrameBatch
    ) -> list[Prediction]:
        """Windows ``data`` whose last frames are ``batch[last]``: one inference, then
        one softmax pass (C) and a Prediction each."""
        t_device, seqs, t_host = batch.t_device, batch.seq, batch.t_host
        times = [(t_device.item(j), seqs.item(j), t_host.item(j)) for j in last]
        t0 = time.perf_counter()
        logits, _ = _infer(serving, data)  # already normalized by the fused Windower
        infer_ms = (time.perf_counter() - t0) * 1e3  # the model's own time, nothing else
        probs, best = self._softmax(logits, inplace=True)
        now = time.monotonic()
        names = serving.bundle.metadata.class_names
        digest = serving.bundle.digest
        out = [
            Prediction(names[k], k, probs.item(i, k), probs[i], te, (now - th) * 1e3, infer_ms,
                       sq, digest)
            for i, (k, (te, sq, th)) in enumerate(zip(best, times, strict=True))
        ]
        return out


def _gate_threshold(serving: _Serving) -> float | None:
    return None if serving.gate is None else serving.gate.frame_threshold
