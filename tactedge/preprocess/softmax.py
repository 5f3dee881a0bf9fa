"""The numpy twin's row-wise softmax and argmax over a model's logits."""

from __future__ import annotations

import numpy as np

from tactedge.preprocess.inputs import F32

__all__ = ["softmax_argmax"]


def softmax_argmax(logits: object, *, inplace: bool = False) -> tuple[F32, list[int]]:
    """Row-wise softmax of float32 ``logits [m, K]`` and each row's argmax (the first
    maximum of its probabilities). ``inplace``: write them into ``logits`` when it is
    a writeable C-contiguous float32 array (else a new array either way)."""
    z = np.asarray(logits)
    if not (inplace and z.dtype == np.float32 and z.ndim == 2 and z.flags.c_contiguous
            and z.flags.writeable):
        z = np.array(logits, dtype=np.float32, ndmin=2)
    if z.shape[0] == 0:
        return z, []
    with np.errstate(invalid="ignore"):
        z -= z.max(axis=-1, keepdims=True)
        np.exp(z, out=z)
        z /= z.sum(axis=-1, keepdims=True)
    best: list[int] = z.argmax(axis=-1).tolist()
    return z, best
