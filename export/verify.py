"""Checks an exported graph must pass before it may become a bundle.

Each check returns a plain-JSON dict (stored in the bundle report) or raises
:class:`~tactedge.errors.VerificationError` saying what failed and by how much;
the export writes nothing when any check fails.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import VerificationError
from tactedge.runtime.metadata import BATCH_DIM, INPUT_NAME, OUTPUT_NAMES

from .report import stable_softmax

__all__ = [
    "MIN_OPSET",
    "PARITY_TOL",
    "agreement",
    "check_finite",
    "check_graph",
    "extreme_inputs",
    "reference_parity",
    "run_session",
    "torch_parity",
]

MIN_OPSET = 17
PARITY_TOL = 1e-4
_BATCH = 32

Array = npt.NDArray[np.float32]


def run_session(session: Any, windows: Array, batch: int = _BATCH) -> tuple[Array, Array]:
    """``(logits, embedding)`` of ``windows [n, 1, L, T]`` through an onnxruntime session."""
    logits, emb = [], []
    for i in range(0, len(windows), batch):
        lg, em = session.run(list(OUTPUT_NAMES), {INPUT_NAME: windows[i : i + batch]})
        logits.append(lg)
        emb.append(em)
    return np.concatenate(logits), np.concatenate(emb)


def check_graph(model: bytes, expect_bn_free: bool = True) -> dict[str, Any]:
    """onnx checker (full), strict shape inference, opset, one file, the I/O contract."""
    import onnx
    from onnx import shape_inference

    try:
        proto = onnx.load_from_string(model)
        onnx.checker.check_model(proto, full_check=True)
        shape_inference.infer_shapes(proto, check_type=True, strict_mode=True)
    except Exception as exc:  # onnx raises ValidationError, InferenceError, DecodeError...
        raise VerificationError(f"the ONNX graph is invalid: {exc}") from exc
    opset = max((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), default=0)
    if opset < MIN_OPSET:
        raise VerificationError(f"opset {opset} < {MIN_OPSET}")
    external = [t.name for t in proto.graph.initializer
                if t.data_location == onnx.TensorProto.EXTERNAL]
    if external:
        raise VerificationError(f"weights stored outside the file: {external[:3]}")
    ops = [n.op_type for n in proto.graph.node]
    if expect_bn_free and "BatchNormalization" in ops:
        raise VerificationError("BatchNormalization left in the graph (not folded)")
    inputs = [i.name for i in proto.graph.input]
    outputs = [o.name for o in proto.graph.output]
    if inputs != [INPUT_NAME] or outputs != list(OUTPUT_NAMES):
        raise VerificationError(f"graph I/O {inputs} -> {outputs}, want "
                                f"[{INPUT_NAME}] -> {list(OUTPUT_NAMES)}")
    for vi in list(proto.graph.input) + list(proto.graph.output):
        dim0 = vi.type.tensor_type.shape.dim[0]
        if dim0.dim_param != BATCH_DIM:
            raise VerificationError(f"{vi.name}: batch dimension is not symbolic {BATCH_DIM!r}")
    counts: dict[str, int] = {}
    for op in ops:
        counts[op] = counts.get(op, 0) + 1
    return {"checker": True, "shape_inference": True, "opset": opset, "ops": counts,
            "bytes": len(model)}


def torch_parity(session: Any, torch_model: Any, windows: Array,
                 tol: float = PARITY_TOL) -> dict[str, Any]:
    """ORT against torch eager on the same windows: max |Δ| of logits and embedding."""
    import torch

    with torch.no_grad():
        ref = [torch_model(torch.from_numpy(windows[i : i + _BATCH]))
               for i in range(0, len(windows), _BATCH)]
    ref_logits = np.concatenate([r[0].numpy() for r in ref])
    ref_emb = np.concatenate([r[1].numpy() for r in ref])
    logits, emb = run_session(session, windows)
    d_logits = float(np.abs(logits - ref_logits).max())
    d_emb = float(np.abs(emb - ref_emb).max())
    if not d_logits <= tol:
        raise VerificationError(
            f"ORT fp32 disagrees with torch: max |logit diff| {d_logits:.3g} > {tol:g} "
            f"on {len(windows)} windows"
        )
    top1 = float((logits.argmax(1) == ref_logits.argmax(1)).mean())
    return {"windows": len(windows), "max_abs_logit_diff": d_logits,
            "max_abs_embedding_diff": d_emb, "top1_agreement": top1, "tol": tol}


def reference_parity(model: bytes, session: Any, windows: Array,
                     tol: float = PARITY_TOL) -> dict[str, Any]:
    """``onnx.reference.ReferenceEvaluator`` (the spec, in numpy) against onnxruntime.

    It is slow, so it sees only a couple of windows.
    """
    from onnx.reference import ReferenceEvaluator

    ref = ReferenceEvaluator(model)
    worst = 0.0
    for i in range(len(windows)):
        x = windows[i : i + 1]
        r_logits, r_emb = ref.run(list(OUTPUT_NAMES), {INPUT_NAME: x})
        o_logits, o_emb = session.run(list(OUTPUT_NAMES), {INPUT_NAME: x})
        scale = max(1.0, float(np.abs(r_logits).max()))
        worst = max(worst, float(np.abs(np.asarray(r_logits) - o_logits).max()) / scale)
    if not worst <= tol:
        raise VerificationError(
            f"onnxruntime disagrees with the ONNX reference evaluator: "
            f"relative max |logit diff| {worst:.3g} > {tol:g}"
        )
    return {"windows": len(windows), "max_rel_logit_diff": worst, "tol": tol}


def extreme_inputs(normalizer: Any, length: int, taxels: int, adc_max: int,
                   clip: float, seed: int = 0) -> dict[str, Array]:
    """Windows at the edges of what the robot can feed, normalized as the robot does.

    all zero, all saturated, full-scale uniform noise (raw ADC units through the
    normalizer), and the clip limits themselves alternating ±clip (normalized units).
    """
    rng = np.random.default_rng(seed)
    raw = {
        "all_zero": np.zeros((1, length, taxels), np.float32),
        "all_saturated": np.full((1, length, taxels), adc_max, np.float32),
        "full_scale_noise": rng.integers(0, adc_max + 1, (1, length, taxels)).astype(np.float32),
    }
    out = {k: np.asarray(normalizer(v), np.float32)[:, None] for k, v in raw.items()}
    sign = np.where(rng.random((1, 1, length, taxels)) < 0.5, -1.0, 1.0).astype(np.float32)
    out["clipped_extremes"] = (sign * np.float32(clip)).astype(np.float32)
    return out


def check_finite(session: Any, extremes: dict[str, Array], what: str) -> dict[str, Any]:
    """Every extreme input gives finite logits, embedding and softmax probabilities."""
    result: dict[str, Any] = {}
    for name, x in extremes.items():
        logits, emb = session.run(list(OUTPUT_NAMES), {INPUT_NAME: x})
        probs = stable_softmax(logits)
        ok = bool(np.isfinite(logits).all() and np.isfinite(emb).all()
                  and np.isfinite(probs).all() and abs(float(probs.sum()) - len(x)) < 1e-6)
        if not ok:
            raise VerificationError(f"{what}: non-finite output on the {name!r} input")
        result[name] = {"max_abs_logit": float(np.abs(logits).max())}
    return result


def agreement(fp32_logits: Array, int8_logits: Array,
              labels: npt.NDArray[np.int64] | None) -> dict[str, Any]:
    """Top-1 agreement of int8 with fp32, and both accuracies when labels are known."""
    a, b = fp32_logits.argmax(1), int8_logits.argmax(1)
    out: dict[str, Any] = {"windows": len(a), "top1_agreement": float((a == b).mean())}
    if labels is not None and len(labels):
        out["accuracy_fp32"] = float((a == labels).mean())
        out["accuracy_int8"] = float((b == labels).mean())
        out["accuracy_diff_pp"] = round(100.0 * (out["accuracy_int8"] - out["accuracy_fp32"]), 3)
    p32, p8 = stable_softmax(fp32_logits), stable_softmax(int8_logits)
    out["max_abs_prob_diff"] = float(np.abs(p32 - p8).max())
    return out
