"""What a head is fitted on: the graph's embedding or the hidden layer of its head.

``"hidden"`` is the input of the graph's last layer (the node producing
``logits``): for TacNet-II the 512-wide FC + ReLU of the trained head. It is
exposed as an extra graph output (:func:`tactedge.runtime.onnx_props.with_output`,
weights untouched) so that the new bundle can serve a head on it. The export
(the class memory of the training split) and recalibration (the shots) both read
their features through :class:`FeatureGraph`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from tactedge.errors import BundleError, RecalibrationError
from tactedge.runtime import onnx_props
from tactedge.runtime.bundle import MAX_BATCH, open_session
from tactedge.runtime.metadata import INPUT_NAME, BundleMetadata
from tactedge.runtime.saturation import bundle_warnings

__all__ = ["FEATURES", "FeatureGraph", "Features"]

Features = Literal["hidden", "embedding"]
FEATURES: tuple[Features, ...] = ("hidden", "embedding")
_CHUNK = MAX_BATCH  # windows per session call: bounds memory (tactedge/runtime/bundle.py)


@dataclass(frozen=True, eq=False)
class FeatureGraph:
    """The parent's graph, able to give the chosen features; ``data`` is what the new
    bundle carries (the parent's bytes, plus one graph output for ``"hidden"``)."""

    data: bytes
    features: Features
    tensor: str
    dim: int
    session: Any

    @classmethod
    def of(cls, parent: bytes, meta: BundleMetadata, features: Features) -> FeatureGraph:
        if features not in FEATURES:
            raise RecalibrationError(f"features must be one of {FEATURES}, got {features!r}")
        parent_head = meta.head_model
        if features == "embedding":
            tensor, data = "embedding", parent
        elif parent_head is not None and parent_head.input == "hidden":
            tensor, data = parent_head.tensor, parent  # already exposed by an earlier recalibration
        else:
            try:
                tensor = onnx_props.last_layer_input(parent, "logits")
            except BundleError as exc:
                raise RecalibrationError(f"cannot find the graph's last layer: {exc}") from exc
            if tensor in ("embedding", INPUT_NAME):
                tensor, data = "embedding", parent  # the head is one layer: nothing hidden
            else:
                data = onnx_props.with_output(parent, tensor, "H")
        x = np.zeros((1, 1, meta.window.length, meta.geometry.taxels), np.float32)
        # The features the head is fitted on are those the robot's Bundle will compute:
        # with kernels that cannot saturate where the fast ones would on this bundle.
        exact = bool(bundle_warnings(meta.precision, meta.report))
        try:
            session = open_session(data, 1, exact)
            out = session.run([tensor], {INPUT_NAME: x})[0]
        except Exception as exc:
            raise RecalibrationError(f"the graph cannot give {tensor!r}: {exc}") from exc
        if out.ndim != 2:
            raise RecalibrationError(f"{tensor!r} is not [N, D] (shape {list(out.shape)})")
        dim = int(out.shape[1])
        if data is not parent:  # declare the real width, so the loader can check it
            data = onnx_props.with_output(parent, tensor, dim)
        return cls(data, "embedding" if tensor == "embedding" else "hidden", tensor, dim, session)

    def __call__(self, x: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        """``x: [N, L, T]`` normalized → ``[N, D]`` float64."""
        outs = []
        for i in range(0, len(x), _CHUNK):
            part = np.ascontiguousarray(x[i : i + _CHUNK])[:, None]
            outs.append(self.session.run([self.tensor], {INPUT_NAME: part})[0])
        return np.concatenate(outs).astype(np.float64)
