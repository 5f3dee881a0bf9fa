"""Loading a model bundle: one ``.onnx`` file whose metadata says how to honour it.

Everything onnxruntime raises is translated here into :mod:`tactedge.errors`
(the original kept as ``__cause__``), and a bundle is refused — with the reason —
unless the file parses, its metadata validates, and the graph's inputs and
outputs are exactly the ones the metadata declares.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from tactedge._cli_types import not_regular
from tactedge.errors import (
    BundleCorruptError,
    BundleError,
    BundleGeometryError,
)
from tactedge.geometry import SensorGeometry
from tactedge.runtime import integrity, saturation, sessions
from tactedge.runtime.metadata import (
    BATCH_DIM,
    INPUT_NAME,
    METADATA_KEY,
    OUTPUT_NAMES,
    BundleMetadata,
)

if TYPE_CHECKING:
    import onnxruntime

__all__ = ["Bundle", "check_geometry", "default_model_path", "open_session", "session_options"]

_MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
DEFAULT_MODEL_NAME = "default.onnx"
# Two clocks count as the same rate within this relative tolerance (float noise in JSON).
_RATE_RTOL = 1e-3
log = logging.getLogger(__name__)
# Digests whose warnings were logged: a reload of the same bundle does not repeat them.
_WARNED: set[str] = set()


def default_model_path() -> Path:
    """The bundle shipped with tactedge (trained on the synthetic skin; see ``tactedge info``)."""
    path = _MODELS_DIR / DEFAULT_MODEL_NAME
    if not path.is_file():
        raise BundleError(
            f"the default model is missing at {path}; "
            "rebuild it with: python scripts/build_default_model.py"
        )
    return path


# The most windows one session call takes (callers split larger batches). onnxruntime
# keeps the working memory of the largest batch a session has run for the rest of its
# life, and that memory grows with the batch while the time per window hardly falls
# past a few windows (measured: docs/results/daemon.md, the soaks). So a small ceiling
# costs no throughput and bounds the robot's memory whatever backlog a stream meets;
# the Classifier runs one batch of this size at load, so its ceiling is reached before
# it serves.
MAX_BATCH = 8


def session_options(threads: int = 1, exact_int8: bool = False) -> onnxruntime.SessionOptions:
    """Options for a robot-side session: the one place they are made.

    One intra-op thread by default and no spinning: the robot's CPU is shared with
    control loops, and an idle spinning pool would steal their cycles between windows
    (:func:`tactedge.runtime.sessions.base_options`). The export's and the bench's
    latency figures are measured on sessions built from these same options
    (``tactedge.export.report.make_session``), so that they are the figures of what
    the robot runs.

    ``exact_int8=True`` is for a bundle whose int8 kernels would saturate on this CPU
    (``tactedge.runtime.saturation``): onnxruntime's uint8×uint8 kernels
    (``session.x64quantprecision``) where the probe shows them exact here, else no
    QDQ fusion at all (basic graph optimizations only), so that every quantized layer
    runs as written, dequantize → float op → quantize. Either gives the int8 model's
    result; the first is the faster.
    """
    so = sessions.base_options(threads)
    precise = exact_int8 and saturation.precise_kernels_exact()
    if exact_int8 and not precise:
        so.graph_optimization_level = (
            sessions.onnxruntime_module().GraphOptimizationLevel.ORT_ENABLE_BASIC)
    if precise:
        so.add_session_config_entry(saturation.PRECISE_KEY, "1")
    return so


def open_session(model: bytes | str | Path, threads: int = 1, exact_int8: bool = False,
                 where: str = "<bytes>", refusal: str = "not a readable ONNX model"
                 ) -> onnxruntime.InferenceSession:
    """A session of ``model`` with the robot's options (:func:`session_options`);
    :class:`BundleCorruptError` when onnxruntime cannot build it
    (:func:`tactedge.runtime.sessions.build`)."""
    return sessions.build(model, session_options(threads, exact_int8), where, refusal)


def check_geometry(meta: BundleMetadata, geometry: SensorGeometry) -> None:
    """Raise :class:`BundleGeometryError` unless ``geometry`` supplies what the bundle needs.

    Grid, sample rate and ADC resolution must all match: a different rate changes
    what a window of L steps means in time, and a different ADC range changes what
    the bundle's normalization does to the values.
    """
    need = meta.geometry
    diffs = []
    if (geometry.rows, geometry.cols) != (need.rows, need.cols):
        diffs.append(f"{geometry.rows}×{geometry.cols} taxels (needs {need.rows}×{need.cols})")
    if abs(geometry.rate_hz - need.rate_hz) > _RATE_RTOL * need.rate_hz:
        diffs.append(f"{geometry.rate_hz:g} Hz (needs {need.rate_hz:g} Hz)")
    if geometry.adc_bits != need.adc_bits:
        diffs.append(f"{geometry.adc_bits}-bit values (needs {need.adc_bits}-bit)")
    if diffs:
        raise BundleGeometryError("the source delivers " + ", ".join(diffs))


@dataclass(frozen=True, eq=False)
class Bundle:
    """A loaded, validated bundle: its metadata and a ready onnxruntime session.

    ``digest``: the bundle's identity, a SHA-256 hex digest — the sealed integrity
    digest when the export wrote one, else the SHA-256 of the file's bytes. Every
    :class:`~tactedge.runtime.classifier.Prediction` names the model that made it by it.
    """

    path: Path | None
    metadata: BundleMetadata
    session: onnxruntime.InferenceSession
    threads: int
    digest: str = ""
    # What a user must know before trusting the outputs on this machine
    # (tactedge.runtime.saturation); logged once per bundle and process.
    warnings: tuple[str, ...] = ()

    @classmethod
    def load(cls, path: str | os.PathLike[str], threads: int = 1) -> Bundle:
        """Read, parse and validate ``path``; :class:`BundleError` subclasses on refusal."""
        p = Path(path)
        kind = not_regular(p)
        if kind is not None:  # reading a FIFO would wait for a writer for ever
            raise BundleError(f"{p} is {kind}, not a bundle file")
        try:
            # One read: the session is built from exactly the bytes validated here, even
            # if someone replaces the file meanwhile.
            data = p.read_bytes()
        except FileNotFoundError as exc:
            raise BundleError(f"no bundle at {p}") from exc
        except OSError as exc:
            raise BundleError(f"cannot read bundle {p}: {exc}") from exc
        return cls.from_bytes(data, threads=threads, path=p)

    @classmethod
    def from_bytes(cls, data: bytes, threads: int = 1, path: Path | None = None) -> Bundle:
        where = str(path) if path is not None else "<bytes>"
        if not data:
            raise BundleCorruptError(f"{where}: empty file")
        session = open_session(data, threads, where=where)
        try:
            props = session.get_modelmeta().custom_metadata_map
        except Exception as exc:
            raise BundleCorruptError(f"{where}: cannot read model metadata") from exc
        text = props.get(METADATA_KEY)
        if text is None:
            raise BundleCorruptError(
                f"{where}: no {METADATA_KEY!r} metadata; not a tactedge bundle "
                "(export one with 'tactedge export')"
            )
        try:
            meta = BundleMetadata.from_json(text)
        except BundleError as exc:
            raise type(exc)(f"{where}: {exc}") from exc
        sealed = _check_integrity(data, meta, where)
        _check_graph(session, meta, where)
        digest = sealed or hashlib.sha256(data).hexdigest()
        warnings = saturation.bundle_warnings(meta.precision, meta.report)
        if warnings:
            # This CPU's uint8×int8 kernels would change the logits: kernels that cannot
            # saturate instead: the int8 model's result (slower; the warning says so).
            session = open_session(data, threads, exact_int8=True, where=where,
                                   refusal="not loadable without saturating int8 kernels")
            if digest not in _WARNED:
                _WARNED.add(digest)
                for text in warnings:
                    log.warning("%s: %s", where, text)
        return cls(path=path, metadata=meta, session=session, threads=threads, digest=digest,
                   warnings=warnings)

    def check_geometry(self, geometry: SensorGeometry) -> None:
        check_geometry(self.metadata, geometry)

    def call_outputs(self) -> list[str]:
        """The graph outputs a call reads: logits, embedding, and a hidden head's tensor."""
        head = self.metadata.head_model
        names = list(OUTPUT_NAMES)
        if head is not None and head.input == "hidden":
            names.append(head.tensor)
        return names

    def run(
        self, x: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Session call. ``x: [N, 1, L, T]`` float32, already normalized.

        A bundle with a ``head`` (format version 2, :mod:`tactedge.runtime.head`)
        serves that head's logits on the graph's embedding instead of the graph's own.
        """
        head = self.metadata.head_model
        try:
            outs = self.session.run(self.call_outputs(), {INPUT_NAME: x})
        except Exception as exc:
            raise BundleError(f"inference failed: {sessions.first_line(exc)}") from exc
        logits, embedding = outs[0], outs[1]
        if head is not None:
            logits = head.logits(outs[-1])
        return logits, embedding


INTEGRITY_ALGORITHM = integrity.ALGORITHM


def _check_integrity(data: bytes, meta: BundleMetadata, where: str) -> str | None:
    """Verify ``report["integrity"]`` when the bundle was sealed (:mod:`.integrity`);
    the sealed digest, or None for an unsealed bundle."""
    record = meta.report.get("integrity")
    if record is None:
        return None  # unsealed (hand-built) bundles are accepted; `tactedge export` always seals
    if not isinstance(record, dict) or record.get("algorithm") != INTEGRITY_ALGORITHM:
        raise BundleCorruptError(f"{where}: unknown integrity record {record!r}")
    if not integrity.is_record(record):
        raise BundleCorruptError(f"{where}: malformed integrity digest {record.get('sha256')!r}")
    if not integrity.check(data, record):
        raise BundleCorruptError(
            f"{where}: integrity check failed: the file is not the one that was exported "
            "(damaged or edited after sealing)"
        )
    return str(record["sha256"])


def _dims_match(actual: list[Any], declared: tuple[str | int, ...]) -> bool:
    if len(actual) != len(declared):
        return False
    # The batch dimension may be symbolic (any name) or fixed; the rest must be exact.
    for i, (a, d) in enumerate(zip(actual, declared, strict=True)):
        if i == 0:
            continue
        if a != d:
            return False
    return True


def _check_graph(session: Any, meta: BundleMetadata, where: str) -> None:
    inputs = session.get_inputs()
    if [i.name for i in inputs] != [INPUT_NAME]:
        raise BundleCorruptError(
            f"{where}: graph inputs {[i.name for i in inputs]} (needs [{INPUT_NAME!r}])"
        )
    if inputs[0].type != "tensor(float)":
        raise BundleCorruptError(f"{where}: input {INPUT_NAME!r} is {inputs[0].type}, not float32")
    if not _dims_match(list(inputs[0].shape), meta.input_shape):
        raise BundleCorruptError(
            f"{where}: input shape {inputs[0].shape} disagrees with metadata "
            f"{list(meta.input_shape)}"
        )
    outputs = {o.name: o for o in session.get_outputs()}
    for name, shape in meta.output_shapes.items():
        o = outputs.get(name)
        if o is None:
            raise BundleCorruptError(f"{where}: graph lacks output {name!r}")
        if not _dims_match(list(o.shape), shape):
            raise BundleCorruptError(
                f"{where}: output {name!r} shape {o.shape} disagrees with metadata {list(shape)}"
            )
    head = meta.head_model
    if head is not None and head.input == "hidden":
        o = outputs.get(head.tensor)
        if o is None or not _dims_match(list(o.shape), (BATCH_DIM, head.dim)):
            raise BundleCorruptError(
                f"{where}: the head reads graph output {head.tensor!r} [N, {head.dim}], "
                "which the graph does not provide"
            )
