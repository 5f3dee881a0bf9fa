"""The parent bundle, parsed once: its metadata, its runtime session, the features
the new head is fitted on, and what a new bundle keeps of it (report, lineage).

Every step of a recalibration (:mod:`.core`) reads the parent through one
:class:`Parent`; nothing here writes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import BundleError, ConfigError, PreprocessError, RecalibrationError, ShotError
from tactedge.preprocess import Normalizer
from tactedge.recalibrate.heads import Anchor
from tactedge.recalibrate.shots import Shots
from tactedge.runtime import integrity, onnx_props
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.features import FeatureGraph, Features
from tactedge.runtime.head import ClassMemory
from tactedge.runtime.memory import class_memory
from tactedge.runtime.metadata import BundleMetadata

__all__ = ["Parent"]

F64 = npt.NDArray[np.float64]
_LOGIT_CHUNK = 64  # windows per parent session call for its own logits


@dataclass(frozen=True, eq=False)
class Parent:
    """``data``: the parent's bytes; ``bundle``: them loaded by the runtime; ``graph``:
    the parent's graph able to give the chosen features."""

    data: bytes
    bundle: Bundle
    graph: FeatureGraph

    @classmethod
    def load(cls, data: bytes, features: Features, shots: Shots | None = None) -> Parent:
        """Parse ``data`` once; ``shots`` are refused if not finite before the graph is
        built (a bad recording is named before a graph problem)."""
        bundle = Bundle.from_bytes(data)
        if shots is not None:
            shots.refuse_nonfinite()
        return cls(data, bundle, FeatureGraph.of(data, bundle.metadata, features))

    @property
    def meta(self) -> BundleMetadata:
        return self.bundle.metadata

    def normalized(self, shots: Shots, normalization: dict[str, Any] | None = None
                   ) -> npt.NDArray[np.float32]:
        """``shots`` normalized as the parent does (or by ``normalization``): ``[N, L, T]``."""
        meta = self.meta
        want = (meta.window.length, meta.geometry.taxels)
        if shots.raw.shape[1:] != want:
            raise ShotError(
                f"shots are windows {list(shots.raw.shape[1:])}; the bundle needs {list(want)} "
                "(window length × taxels)"
            )
        try:
            norm = Normalizer.from_dict(normalization or meta.normalization)
            out: npt.NDArray[np.float32] = norm(shots.raw)
        except (ConfigError, PreprocessError) as exc:
            raise RecalibrationError(f"cannot normalize the shots: {exc}") from exc
        return out

    def memory_of(self, shots: Shots, days: npt.ArrayLike | None = None) -> ClassMemory:
        """The class memory of labelled windows ``shots`` under the parent's graph and
        normalizer; ``days``: each window's recording day, for its ``day_spread``."""
        shots.refuse_nonfinite()
        x = self.normalized(shots)
        names = tuple(dict.fromkeys(shots.labels))
        labels = np.array([names.index(s) for s in shots.labels], np.int64)
        return class_memory(self.graph(x), labels, names, x, self.graph.tensor, days)

    def logits(self, x: npt.NDArray[np.float32]) -> F64:
        """The parent bundle's own logits of the normalized shots ``x`` (its classes)."""
        out = [self.bundle.run(x[i:i + _LOGIT_CHUNK][:, None])[0]
               for i in range(0, len(x), _LOGIT_CHUNK)]
        return np.concatenate(out).astype(np.float64)

    def linear_head(self) -> tuple[F64, F64] | None:
        """The parent's head as a linear map ``(weight [K_parent, D], bias)`` of the
        features fitted on; None where it is none (a prototype head, or features below a
        non-linear layer)."""
        pmeta, graph = self.meta, self.graph
        head = pmeta.head_model
        if head is not None:
            if head.kind != "linear" or head.tensor != graph.tensor:
                return None
            w = head.weight.astype(np.float64) / head.scale.astype(np.float64)
            b = head.bias.astype(np.float64) - w @ head.mean.astype(np.float64)
        else:
            try:
                if onnx_props.last_layer_input(self.data, "logits") != graph.tensor:
                    return None
                w32, b32 = onnx_props.dense_layer(self.data, "logits")
            except BundleError:
                return None
            w, b = w32.astype(np.float64), b32.astype(np.float64)
        if w.shape != (len(pmeta.class_names), graph.dim):
            return None
        return w, b

    def anchor(self, head: tuple[F64, F64] | None, names: tuple[str, ...]) -> Anchor | None:
        """The parent's linear ``head`` with rows in ``names``' order (zero for classes it
        does not know); None without a linear parent head or a class in common."""
        known_names = self.meta.class_names
        if head is None or not any(c in known_names for c in names):
            return None
        w, b = head
        weight = np.zeros((len(names), w.shape[1]))
        bias = np.zeros(len(names))
        known = np.array([c in known_names for c in names])
        for i, c in enumerate(names):
            if known[i]:
                j = known_names.index(c)
                weight[i], bias[i] = w[j], b[j]
        return Anchor(weight, bias, known)

    def carried(self, memory: ClassMemory | None) -> ClassMemory | None:
        """``memory`` (of the graph's feature tensor) with its tensor named, if a bundle
        with the parent's head can carry it; else None."""
        if memory is None:
            return None
        named = replace(memory, tensor=memory.tensor or self.graph.tensor)
        head = self.meta.head_model
        if head is not None and named.tensor != head.tensor:
            return None
        return named

    def kept_report(self) -> dict[str, Any]:
        """What a recalibrated bundle keeps of its parent's report. The quantization stays
        because the parent's graph still runs: the runtime reads it to tell whether this
        CPU's int8 kernels saturate on it (``tactedge.runtime.saturation``)."""
        report = self.meta.report
        return {k: report[k] for k in ("accuracy", "latency_ms", "size_bytes", "quantization")
                if k in report}

    def kept_provenance(self) -> dict[str, Any]:
        """The parent's provenance without its own lineage (a new one replaces it)."""
        return {k: v for k, v in self.meta.provenance.items() if k != "lineage"}

    def lineage(self, shots: Shots, mode: str, k: dict[str, Any], method: str,
                regularisation: dict[str, Any] | None) -> dict[str, Any]:
        """``provenance["lineage"]`` of a bundle made from this parent and ``shots``
        (``tactedge.runtime.metadata.LINEAGE_KEYS``, in that order)."""
        return {
            "parent": {"sha256": integrity.file_digest(self.data),
                       "format_version": self.meta.format_version,
                       "classes": len(self.meta.class_names)},
            "shots": {"sha256": shots.digest(), "source": shots.source, "windows": len(shots)},
            "mode": mode,
            "k": k,
            "method": method,
            "regularisation": regularisation,
        }
