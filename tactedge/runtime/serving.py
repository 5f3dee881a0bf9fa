"""One model version as a classifier serves it: the bundle, its normalizer, its gate.

A :class:`Serving` is built, checked and run once before it serves (:func:`serve`), and
swapped whole on reload, so a reader never mixes two versions.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from tactedge.errors import BundleCorruptError, BundleError, ConfigError, PreprocessError
from tactedge.preprocess import Normalizer
from tactedge.runtime.bundle import MAX_BATCH, Bundle
from tactedge.runtime.contact import ContactGate
from tactedge.runtime.metadata import INPUT_NAME
from tactedge.runtime.sessions import first_line

__all__ = ["CHUNK", "BoundCall", "PreparedModel", "Serving", "gate_threshold", "infer", "serve"]

# Largest batch handed to onnxruntime at once: bounds memory on the robot (bundle.py).
CHUNK = MAX_BATCH

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class Serving:
    """What one model version needs; swapped whole on reload, so a reader never mixes two."""

    bundle: Bundle
    normalizer: Normalizer  # predict()'s; guarded by ``lock`` (instances are not thread-safe)
    fixed_batch: int | None
    gate: ContactGate | None
    lock: threading.Lock = field(default_factory=threading.Lock)


PreparedModel = Serving
"""A bundle loaded, checked and run once, not yet served (:meth:`Classifier.prepare`)."""


def serve(bundle: Bundle) -> Serving:
    meta = bundle.metadata
    try:
        normalizer = Normalizer.from_dict(meta.normalization)
    except (ConfigError, PreprocessError) as exc:
        raise BundleCorruptError(f"the bundle's normalization is refused: {exc}") from exc
    dim0 = bundle.session.get_inputs()[0].shape[0]
    fixed = dim0 if isinstance(dim0, int) and dim0 > 0 else None
    serving = Serving(bundle, normalizer, fixed, meta.contact_gate)
    # Run once on a neutral window: a bundle that loads but cannot run is refused here,
    # before it replaces anything (and the first live window does not pay the warm-up).
    # Then once on the largest batch a call takes, so that the session's memory is at
    # its ceiling before it serves: a backlog of windows later (a read after a stall)
    # does not raise the process's RSS for good.
    zeros = np.zeros((fixed or CHUNK, meta.window.length, meta.geometry.taxels), np.float32)
    infer(serving, zeros[:1] if fixed is None else zeros)
    if fixed is None:
        infer(serving, zeros)
    return serving


def infer(serving: Serving, x: F32) -> tuple[F32, F32]:
    """``x: [m, L, T]`` normalized float32 → ``(logits [m, K], embedding [m, D])``."""
    m, length, taxels = x.shape
    x4 = x.reshape(m, 1, length, taxels)  # a view: no copy
    step = serving.fixed_batch or CHUNK
    if m <= step and (serving.fixed_batch is None or m == step):
        return serving.bundle.run(x4)
    outs = [serving.bundle.run(x4[i : i + step]) for i in range(0, m, step)]
    return (
        np.concatenate([o[0] for o in outs]),
        np.concatenate([o[1] for o in outs]),
    )


def gate_threshold(serving: Serving) -> float | None:
    return None if serving.gate is None else serving.gate.frame_threshold


class BoundCall:
    """One stream's call of one model on one window at a time, into buffers it owns: the
    session's input and outputs are bound once (onnxruntime's I/O binding) and a head's
    logits computed in place, so that a window classified allocates no buffer. Results
    are overwritten by the next call: the caller takes what it keeps before then. Not
    shared between threads (one per stream)."""

    @classmethod
    def of(cls, serving: Serving) -> BoundCall | None:
        """The bound call of ``serving``; None where its graph's batch is fixed above one
        or an output's other sizes are not fixed (the plain call serves those)."""
        if serving.fixed_batch not in (None, 1):
            return None
        shapes = {o.name: o.shape[1:] for o in serving.bundle.session.get_outputs()}
        sizes = {n: tuple(d for d in dims if isinstance(d, int) and d > 0)
                 for n, dims in shapes.items()}
        if any(len(sizes[n]) != len(shapes[n]) for n in serving.bundle.call_outputs()):
            return None
        return cls(serving, sizes)

    def __init__(self, serving: Serving, sizes: dict[str, tuple[int, ...]]) -> None:
        meta = serving.bundle.metadata
        session = serving.bundle.session
        head = meta.head_model
        names = serving.bundle.call_outputs()
        self.window = np.zeros((1, 1, meta.window.length, meta.geometry.taxels), np.float32)
        self._outs = [np.empty((1, *sizes[n]), np.float32) for n in names]
        self._io = session.io_binding()
        self._io.bind_cpu_input(INPUT_NAME, self.window)
        for name, buf in zip(names, self._outs, strict=True):
            self._io.bind_output(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)
        self._head = head
        if head is not None:
            self._scratch = np.empty_like(self._outs[-1])
            self._logits = np.empty((1, head.weight.shape[0]), np.float32)
        self._run = session.run_with_iobinding

    def __call__(self, x: F32) -> F32:
        """``x [1, L, T]`` normalized → logits ``[1, K]`` (this call's own buffer)."""
        np.copyto(self.window[0, 0], x[0])
        try:
            self._run(self._io)
        except Exception as exc:
            raise BundleError(f"inference failed: {first_line(exc)}") from exc
        if self._head is None:
            return self._outs[0]
        return self._head.logits_into(self._outs[-1], self._scratch, self._logits)
