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

import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError
from tactedge.geometry import SensorGeometry
from tactedge.preprocess import Normalizer
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.contact import ContactGate
from tactedge.runtime.metadata import BundleMetadata
from tactedge.runtime.prediction import Prediction, StreamStats, make_prediction, softmax
from tactedge.runtime.serving import PreparedModel, Serving, infer, serve
from tactedge.runtime.stream import PredictionStream

__all__ = ["Classifier", "Prediction", "PredictionStream", "StreamStats", "softmax"]

F32 = npt.NDArray[np.float32]


class Classifier:
    """A bundle ready to classify raw windows or a live stream; hot-reloadable."""

    def __init__(self, bundle: Bundle) -> None:
        self._serving = serve(bundle)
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
        return serve(bundle)

    def swap(self, prepared: PreparedModel) -> BundleMetadata:
        """Serve ``prepared`` (from :meth:`prepare`) from now on; streams take it at
        their next batch, as after :meth:`reload`."""
        if not isinstance(prepared, Serving):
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
        return infer(serving, x)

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
        return [make_prediction(names, p, -1, -1, ms, ms, digest) for p in softmax(logits)]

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

    def _prepare(self, serving: Serving, raw: npt.ArrayLike) -> F32:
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
