"""The bundle's metadata: one JSON document in the ONNX file's ``metadata_props``.

The export side writes it under :data:`METADATA_KEY`; the robot reads it back
through onnxruntime (``InferenceSession.get_modelmeta().custom_metadata_map``),
so the robot never needs the ``onnx`` package. Parsing is strict: a bundle
whose metadata is incomplete or inconsistent is refused rather than guessed at,
because a wrong normalization or class order gives confident, wrong answers.

The document (``FORMAT_VERSION`` 2; version 1 bundles are still read)::

    {"format": "tactedge-bundle", "format_version": 2,
     "class_names": [...K names...],
     "geometry": {"rows", "cols", "rate_hz", "adc_bits"},
     "window": {"length", "stride"},
     "normalization": {"mode", "offset", "scale", "clip", "adc_max"},   # Normalizer.to_dict()
     "precision": "fp32" | "int8",
     "inputs": {"window": ["N", 1, L, T]},
     "outputs": {"logits": ["N", K], "embedding": ["N", D]},
     "provenance": {"dataset", "method", "split", "seed", "code_version", ...},
     "report": {...measured accuracy / latency...},
     "contact": {"frame_threshold", "min_fraction", "statistic", "fit"},   # OPTIONAL
     "baseline": {"mode": "track", "reference", "rate_digits_per_s", ...}, # OPTIONAL
     "head": {...},      # OPTIONAL, version 2: runtime.head.Head.to_dict()
     "memory": {...}}    # OPTIONAL, version 2: runtime.head.ClassMemory.to_dict()

``contact`` (:class:`~tactedge.runtime.contact.ContactGate`) is optional: a bundle
without it is served ungated, exactly as before the gate existed, and its JSON
is unchanged (the key is written only when there is a gate).

``baseline`` (:class:`~tactedge.runtime.baseline.BaselineTracking`) is optional too,
in either version: a bundle that carries it expects its frames tracked (the runtime
removes each taxel's drift from the recorded no-contact ``reference`` before
windowing); it needs a contact gate. A runtime older than the key refuses such a
bundle (an unknown field) rather than serve it untracked.

Version 2 adds what a bundle written on the robot needs (``docs/recalibration.md``):
``head``, a classification head applied in numpy to the graph's ``embedding``
in place of the graph's own logits (``outputs.logits`` then declares the
graph's size, ``head.graph_classes``, and ``class_names`` name the head's
outputs); ``memory``, per-class statistics of the embedding that a later
recalibration can learn against; and ``provenance["lineage"]``, how the bundle
came from its parent (:data:`LINEAGE_KEYS`). A version 1 document is read as
before and written back as version 1; it may carry none of the three.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal, cast

import numpy as np

from tactedge.errors import BundleCorruptError, BundleVersionError, ConfigError
from tactedge.geometry import SensorGeometry, WindowSpec
from tactedge.runtime.baseline import BaselineTracking
from tactedge.runtime.contact import ContactGate
from tactedge.runtime.head import ClassMemory, Head

__all__ = [
    "BATCH_DIM",
    "FORMAT",
    "FORMAT_VERSION",
    "INPUT_NAME",
    "LINEAGE_KEYS",
    "METADATA_KEY",
    "OUTPUT_NAMES",
    "PROVENANCE_KEYS",
    "READ_VERSIONS",
    "BundleMetadata",
    "plain_json",
]

def plain_json(obj: Any) -> Any:
    """numpy scalars → Python, floats to 6 significant digits (non-finite → None), so a
    report written into a bundle is compact plain JSON."""
    if isinstance(obj, dict):
        return {str(k): plain_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain_json(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return float(f"{v:.6g}") if math.isfinite(v) else None
    return obj


METADATA_KEY = "tactedge"
FORMAT = "tactedge-bundle"
FORMAT_VERSION = 2
# Every version this runtime reads; a bundle keeps its own version when re-written.
READ_VERSIONS = (1, 2)
INPUT_NAME = "window"
OUTPUT_NAMES = ("logits", "embedding")
# The symbolic batch dimension, as the ONNX graph names it.
BATCH_DIM = "N"
PROVENANCE_KEYS = ("dataset", "method", "split", "seed", "code_version")
PRECISIONS = ("fp32", "int8")
NORMALIZATION_KEYS = ("mode", "offset", "scale", "clip", "adc_max")
_TOP_KEYS = frozenset(
    {
        "format", "format_version", "class_names", "geometry", "window", "normalization",
        "precision", "inputs", "outputs", "provenance", "report",
    }
)
_OPTIONAL_KEYS = frozenset({"contact", "baseline", "head", "memory"})
_V2_KEYS = frozenset({"head", "memory"})
# provenance["lineage"] of a recalibrated bundle (version 2).
LINEAGE_KEYS = ("parent", "shots", "mode", "k", "method", "regularisation")

Precision = Literal["fp32", "int8"]


def _bad(msg: str) -> BundleCorruptError:
    return BundleCorruptError(f"bundle metadata: {msg}")


@dataclass(frozen=True)
class BundleMetadata:
    """What the runtime must know to honour a bundle.

    ``class_names[k]`` names logit ``k``. ``normalization`` is
    ``Normalizer.to_dict()`` of the normalizer the model was trained with; the
    runtime applies exactly it. ``embedding_dim`` is ``D`` of the ``embedding``
    output (recalibration fits a new head on it).
    """

    class_names: tuple[str, ...]
    geometry: SensorGeometry
    window: WindowSpec
    normalization: dict[str, Any]
    precision: Precision
    embedding_dim: int
    provenance: dict[str, Any]
    report: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    contact: dict[str, Any] | None = None  # ContactGate.to_dict(); None: no gate
    head: dict[str, Any] | None = None  # Head.to_dict() (version 2); None: the graph's logits
    memory: dict[str, Any] | None = None  # ClassMemory.to_dict() (version 2)
    baseline: dict[str, Any] | None = None  # BaselineTracking.to_dict(); None: untracked

    def __post_init__(self) -> None:
        # Validate on construction so that the writer cannot produce what the reader refuses.
        _check_fields(self)
        _check_normalization(self.normalization, self.geometry.taxels)
        _check_documents(self)
        if self.contact is not None:
            _ = self.contact_gate  # parses, so a bad gate is refused here
        if self.baseline is not None:
            _ = self.baseline_tracking  # parses and checks against geometry and gate
        if self.head is not None:
            _check_head(self)
        if self.memory is not None:
            _check_memory(self)
        _check_lineage(self.provenance, self.format_version)
        for what, value in (("provenance", self.provenance), ("report", self.report)):
            try:
                json.dumps(value, allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise _bad(f"{what} is not plain JSON: {exc}") from exc

    # -- derived ---------------------------------------------------------------------------

    @property
    def contact_gate(self) -> ContactGate | None:
        """The contact gate, or None for a bundle served ungated."""
        if self.contact is None:
            return None
        if self.normalization.get("mode") != "fixed":
            # Per-window z-scoring removes the signal level the gate reads.
            raise _bad("a contact gate needs fixed-mode normalization")
        try:
            return ContactGate.from_dict(self.contact)
        except ConfigError as exc:
            raise _bad(str(exc)) from exc

    @cached_property
    def baseline_tracking(self) -> BaselineTracking | None:
        """The baseline tracking the model expects, or None: frames are served untracked."""
        if self.baseline is None:
            return None
        try:
            tracking = BaselineTracking.from_dict(self.baseline)
            g = self.geometry
            tracking.check(g.taxels, g.rate_hz, g.adc_max)
        except ConfigError as exc:
            raise _bad(str(exc)) from exc
        if self.contact is None:
            raise _bad("baseline tracking needs a contact gate (it moves only while the gate "
                       "says no contact)")
        return tracking

    @cached_property
    def head_model(self) -> Head | None:
        """The head applied to the embedding, or None: the graph's logits are served."""
        if self.head is None:
            return None
        try:
            return Head.from_dict(self.head)
        except ConfigError as exc:
            raise _bad(str(exc)) from exc

    @cached_property
    def class_memory(self) -> ClassMemory | None:
        if self.memory is None:
            return None
        try:
            return ClassMemory.from_dict(self.memory)
        except ConfigError as exc:
            raise _bad(str(exc)) from exc

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def graph_classes(self) -> int:
        """Size of the graph's own ``logits`` output (the head's input is the embedding)."""
        head = self.head_model
        return head.graph_classes if head is not None else self.num_classes

    @property
    def input_shape(self) -> tuple[str | int, ...]:
        """``[N, 1, L, T]``: a batch of single-channel windows, taxels row-major."""
        return (BATCH_DIM, 1, self.window.length, self.geometry.taxels)

    @property
    def output_shapes(self) -> dict[str, tuple[str | int, ...]]:
        return {
            "logits": (BATCH_DIM, self.graph_classes),
            "embedding": (BATCH_DIM, self.embedding_dim),
        }

    # -- JSON ------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        doc = {
            "format": FORMAT,
            "format_version": self.format_version,
            "class_names": list(self.class_names),
            "geometry": self.geometry.to_dict(),
            "window": self.window.to_dict(),
            "normalization": self.normalization,
            "precision": self.precision,
            "inputs": {INPUT_NAME: list(self.input_shape)},
            "outputs": {k: list(v) for k, v in self.output_shapes.items()},
            "provenance": self.provenance,
            "report": self.report,
        }
        if self.contact is not None:
            doc["contact"] = self.contact
        if self.baseline is not None:
            doc["baseline"] = self.baseline
        if self.head is not None:
            doc["head"] = self.head
        if self.memory is not None:
            doc["memory"] = self.memory
        return doc

    def to_json(self) -> str:
        # Compact: the document rides inside a bundle whose 2 MB cap it shares with the graph.
        return json.dumps(self.to_dict(), sort_keys=True, allow_nan=False, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str | bytes) -> BundleMetadata:
        """Parse and validate; :class:`BundleCorruptError` or :class:`BundleVersionError`."""
        try:
            doc = json.loads(text, parse_constant=_reject_constant)
        except (ValueError, UnicodeDecodeError) as exc:
            raise _bad(f"not valid JSON ({exc})") from exc
        return cls.from_dict(doc)

    @classmethod
    def from_dict(cls, doc: Any) -> BundleMetadata:
        if not isinstance(doc, dict):
            raise _bad("the document must be a JSON object")
        if doc.get("format") != FORMAT:
            raise _bad(f"format must be {FORMAT!r}, got {doc.get('format')!r}")
        version = doc.get("format_version")
        if not _is_int(version):
            raise _bad(f"format_version must be an integer, got {version!r}")
        if version not in READ_VERSIONS:
            # Checked before the other fields: a newer format may legitimately differ.
            raise BundleVersionError(
                f"bundle format version {version} is not supported "
                f"(this runtime reads versions {list(READ_VERSIONS)}); upgrade tactedge"
            )
        missing = sorted(_TOP_KEYS - doc.keys())
        if missing:
            raise _bad(f"missing fields {missing}")
        allowed = _OPTIONAL_KEYS if version >= 2 else _OPTIONAL_KEYS - _V2_KEYS
        unknown = sorted(doc.keys() - _TOP_KEYS - allowed)
        if unknown:
            raise _bad(f"unknown fields {unknown} (format version {version})")
        names = doc["class_names"]
        if not isinstance(names, list):
            raise _bad("class_names must be a list")
        geometry = _sub(doc, "geometry", SensorGeometry.from_dict)
        window = _sub(doc, "window", WindowSpec.from_dict)
        outputs = doc["outputs"]
        if not isinstance(outputs, dict) or sorted(outputs) != sorted(OUTPUT_NAMES):
            raise _bad(f"outputs must be exactly {list(OUTPUT_NAMES)}, got {outputs!r}")
        emb = outputs["embedding"]
        if not (isinstance(emb, list) and len(emb) == 2 and _is_int(emb[1])):
            raise _bad(f"embedding shape must be [N, D], got {emb!r}")
        meta = cls(
            class_names=tuple(names),
            geometry=geometry,
            window=window,
            normalization=doc["normalization"],
            precision=doc["precision"],
            embedding_dim=int(emb[1]),
            provenance=doc["provenance"],
            report=doc["report"],
            contact=doc.get("contact"),
            baseline=doc.get("baseline"),
            head=doc.get("head"),
            memory=doc.get("memory"),
            format_version=version,
        )
        # The declared shapes must agree with what geometry, window and classes imply.
        if doc["inputs"] != {INPUT_NAME: list(meta.input_shape)}:
            raise _bad(
                f"inputs must be {{{INPUT_NAME!r}: {list(meta.input_shape)}}}, "
                f"got {doc['inputs']!r}"
            )
        expected = {k: list(v) for k, v in meta.output_shapes.items()}
        if outputs != expected:
            raise _bad(f"outputs must be {expected}, got {outputs!r}")
        return meta


def _check_fields(meta: BundleMetadata) -> None:
    """The scalar fields: class names, geometry, window, precision, width, version."""
    names = meta.class_names
    if not isinstance(names, tuple) or not names:
        raise _bad("class_names must be a non-empty list of strings")
    if not all(isinstance(n, str) and n for n in names):
        raise _bad(f"class_names must be non-empty strings, got {list(names)!r}")
    if len(set(names)) != len(names):
        raise _bad(f"class_names must be unique, got {list(names)!r}")
    if not isinstance(meta.geometry, SensorGeometry):
        raise _bad("geometry must be a SensorGeometry")
    if not isinstance(meta.window, WindowSpec):
        raise _bad("window must be a WindowSpec")
    if meta.precision not in PRECISIONS:
        raise _bad(f"precision must be one of {PRECISIONS}, got {meta.precision!r}")
    if not _is_int(meta.embedding_dim) or meta.embedding_dim < 1:
        raise _bad(f"embedding_dim must be a positive integer, got {meta.embedding_dim!r}")
    if meta.format_version not in READ_VERSIONS:
        raise BundleVersionError(
            f"bundle format version {meta.format_version!r} is not supported "
            f"(this runtime reads versions {list(READ_VERSIONS)})"
        )
    if meta.format_version < 2 and (meta.head is not None or meta.memory is not None):
        raise _bad("head and memory need format version 2")


def _check_documents(meta: BundleMetadata) -> None:
    if not isinstance(meta.provenance, dict):
        raise _bad("provenance must be an object")
    missing = [k for k in PROVENANCE_KEYS if k not in meta.provenance]
    if missing:
        raise _bad(f"provenance lacks {missing}")
    if not isinstance(meta.report, dict):
        raise _bad("report must be an object")


def _check_head(meta: BundleMetadata) -> None:
    head = meta.head_model
    assert head is not None
    dim_ok = head.input != "embedding" or head.dim == meta.embedding_dim
    if head.num_classes != meta.num_classes or not dim_ok:
        raise _bad(
            f"head maps {head.dim} → {head.num_classes}; the bundle needs "
            f"{meta.embedding_dim} → {meta.num_classes} (embedding → class_names)"
        )


def _check_memory(meta: BundleMetadata) -> None:
    memory = meta.class_memory
    assert memory is not None
    head = meta.head_model
    # Which features the memory is of: its own ``tensor``, else the head's input,
    # else the embedding. A hidden tensor without a head (an exported bundle's
    # memory of the trained head's hidden layer) has no width declared here: the
    # recalibration checks it against the graph.
    if memory.tensor is None or memory.tensor == "embedding":
        want: int | None = (meta.embedding_dim if memory.tensor == "embedding"
                            or head is None else head.dim)
    elif head is not None:
        if memory.tensor != head.tensor:
            raise _bad(f"memory is of {memory.tensor!r}, the head reads {head.tensor!r}")
        want = head.dim
    else:
        want = None
    if want is not None and memory.dim != want:
        raise _bad(f"memory has dimension {memory.dim}, the head's input has {want}")


def _check_lineage(provenance: dict[str, Any], version: int) -> None:
    lineage = provenance.get("lineage")
    if lineage is None:
        return
    if version < 2:
        raise _bad("provenance lineage needs format version 2")
    if not isinstance(lineage, dict):
        raise _bad("provenance lineage must be an object")
    missing = [k for k in LINEAGE_KEYS if k not in lineage]
    if missing:
        raise _bad(f"provenance lineage lacks {missing}")
    parent = lineage["parent"]
    if not (isinstance(parent, dict) and isinstance(parent.get("sha256"), str)
            and len(parent["sha256"]) == 64):
        raise _bad("provenance lineage parent must name the parent's sha256")


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed")


def _sub(doc: dict[str, Any], key: str, parse: Any) -> Any:
    value = doc[key]
    if not isinstance(value, dict):
        raise _bad(f"{key} must be an object, got {value!r}")
    try:
        return parse(value)
    except ConfigError as exc:
        raise _bad(f"{key}: {exc}") from exc


def _check_normalization(norm: object, taxels: int) -> None:
    if not isinstance(norm, dict):
        raise _bad("normalization must be an object (Normalizer.to_dict())")
    d = cast(dict[str, Any], norm)
    missing = [k for k in NORMALIZATION_KEYS if k not in d]
    if missing:
        raise _bad(f"normalization lacks {missing}")
    if d["mode"] not in ("fixed", "zscore"):
        raise _bad(f"normalization mode must be 'fixed' or 'zscore', got {d['mode']!r}")
    for key in ("offset", "scale"):
        v = d[key]
        if not (isinstance(v, list) and len(v) == taxels):
            raise _bad(f"normalization {key} must be a list of {taxels} numbers (one per taxel)")
        if not all(_is_finite_number(x) for x in v):
            raise _bad(f"normalization {key} must hold finite numbers")
    if not all(float(x) > 0 for x in d["scale"]):
        raise _bad("normalization scale must be positive")
    if not (_is_finite_number(d["clip"]) and float(d["clip"]) > 0):
        raise _bad(f"normalization clip must be a positive number, got {d['clip']!r}")
    adc = d["adc_max"]
    if adc is not None and not (_is_int(adc) and adc > 0):
        raise _bad(f"normalization adc_max must be a positive integer or null, got {adc!r}")


def _is_finite_number(x: object) -> bool:
    return (_is_int(x) or isinstance(x, float)) and math.isfinite(cast(float, x))
