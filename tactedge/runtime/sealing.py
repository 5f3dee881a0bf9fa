"""Seal a bundle and prove the robot accepts it: the one road every writer takes.

The export (``tactedge.export.pipeline``), the amendment of an exported bundle
and recalibration's writer (:mod:`tactedge.recalibrate.writer`) all build a
bundle's bytes around an integrity placeholder, seal them
(:func:`tactedge.runtime.integrity.seal`), load them back through the runtime's
own :meth:`Bundle.from_bytes` — the exact check the robot makes — and run one
window, before anyone may write them to disk.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.runtime import integrity
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.metadata import METADATA_KEY
from tactedge.runtime.onnx_props import with_props

__all__ = ["PRODUCER", "seal_and_verify", "with_metadata"]

# Who wrote a bundle's metadata: ModelProto.producer_name of every bundle tactedge writes.
PRODUCER = "tactedge"


def with_metadata(model: bytes, text: str, producer: str | None = None) -> bytes:
    """``model`` with its tactedge metadata entry set to ``text`` (earlier values of the
    key removed), and ``producer_name`` set where given (the export names tactedge; a
    recalibrated bundle keeps its parent's): the one way a bundle's ``metadata_props``
    are written (:func:`tactedge.runtime.onnx_props.with_props`)."""
    return with_props(model, {METADATA_KEY: text}, producer=producer)


def seal_and_verify(
    build: Callable[[dict[str, Any]], bytes],
    refuse: Callable[[str], Exception],
    what: str,
    window: npt.NDArray[np.float32] | None = None,
) -> tuple[bytes, Bundle]:
    """The sealed bytes of ``build(integrity record)`` and the bundle the runtime loads
    from them, after running ``window [N, 1, L, T]`` once (if given).

    Every refusal raises ``refuse(message)`` naming ``what`` ("the exported bundle"),
    with the runtime's own error as its cause.
    """
    try:
        data, _ = integrity.seal(build)
    except ValueError as exc:
        raise refuse(f"cannot seal {what}: {exc}") from exc
    try:
        loaded = Bundle.from_bytes(data)
    except Exception as exc:  # whatever the loader refuses, the robot would refuse
        raise refuse(f"the runtime refuses {what}: {exc}") from exc
    if not integrity.check(data, loaded.metadata.report.get("integrity")):
        raise refuse(f"{what} fails its own integrity check")
    if window is not None:
        try:
            logits, _ = loaded.run(window)
        except Exception as exc:
            raise refuse(f"the runtime refuses {what}: {exc}") from exc
        if logits.shape != (len(window), loaded.metadata.num_classes) \
                or not np.isfinite(logits).all():
            raise refuse(f"{what} gives no finite logits of the right size")
    return data, loaded
