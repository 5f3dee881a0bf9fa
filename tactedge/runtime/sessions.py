"""onnxruntime sessions: the one place they are built and their errors translated.

Every session tactedge runs — a bundle's (:mod:`.bundle`), the saturation probe's
(:mod:`.saturation`), recalibration's feature graph, the export's and the bench's
measured ones — is built by :func:`build` from options that start at
:func:`base_options`. onnxruntime raises its own untyped errors; :func:`build` turns
them into :class:`~tactedge.errors.BundleCorruptError` with the first line of the
original, which it keeps as ``__cause__``.

The int8 remedy for CPUs whose kernels saturate sits one floor up, in
:func:`tactedge.runtime.bundle.session_options`: it reads the probe of
:mod:`.saturation`, which itself runs on a session built here.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tactedge.errors import BundleCorruptError, ConfigError

if TYPE_CHECKING:
    import onnxruntime

__all__ = ["SESSION_CONFIG", "base_options", "build", "first_line", "onnxruntime_module"]

# Session config entries every robot-side session carries (see base_options).
SESSION_CONFIG = {
    "session.intra_op.allow_spinning": "0",
    "session.inter_op.allow_spinning": "0",
}
_PROVIDERS = ["CPUExecutionProvider"]


def onnxruntime_module() -> Any:
    """The ``onnxruntime`` module, imported on first use so that `import tactedge` stays light."""
    # No telemetry from a robot. onnxruntime's starts when the module is imported (so no
    # session option can stop it) and stores a device ID under $HOME: every start of a
    # service whose home is hidden or read-only (systemd's ProtectHome=yes) warned
    # "Failed to persist telemetry device ID". Its own switch, read at import; a value
    # the user set is kept.
    os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
    import onnxruntime

    return onnxruntime


def base_options(threads: int = 1) -> onnxruntime.SessionOptions:
    """A robot-side session's options before any int8 remedy: ``threads`` intra-op
    threads, one inter-op, sequential, no spinning pools, no per-shape memory plans,
    all graph optimizations."""
    if threads < 1:
        raise ConfigError(f"threads must be >= 1, got {threads}")
    ort = onnxruntime_module()
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    # No per-shape memory plans: with them, each batch size met a second time gets its
    # own block for the session's life, so RSS would grow with every new backlog size a
    # stream reads; without them it is bounded by the largest batch (bundle.MAX_BATCH).
    # The plans buy nothing here: batch-1 latency measured side by side is the same with
    # and without them (docs/results/daemon.md, the soaks).
    so.enable_mem_pattern = False
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    for key, value in SESSION_CONFIG.items():
        so.add_session_config_entry(key, value)
    so.log_severity_level = 3
    return so


def build(model: bytes | str | Path, options: onnxruntime.SessionOptions,
          where: str = "<bytes>", refusal: str = "not a readable ONNX model"
          ) -> onnxruntime.InferenceSession:
    """A CPU session of ``model`` (serialized bytes or a path) with ``options``;
    :class:`BundleCorruptError` ``"{where}: {refusal} ({first line})"`` when
    onnxruntime cannot build it."""
    ort = onnxruntime_module()
    src = str(model) if isinstance(model, Path) else model
    try:
        return ort.InferenceSession(src, sess_options=options, providers=_PROVIDERS)
    except Exception as exc:  # onnxruntime raises its own untyped errors
        raise BundleCorruptError(f"{where}: {refusal} ({first_line(exc)})") from exc


def first_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message (onnxruntime's run to many), or its type."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
