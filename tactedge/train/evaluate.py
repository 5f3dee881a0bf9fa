"""Scoring a torch model: logits of normalized windows, loss and accuracy of a classifier."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

__all__ = ["loss_and_accuracy", "predict_logits"]


def predict_logits(
    model: torch.nn.Module, x: npt.NDArray[np.float32], device: str = "cpu", batch: int = 128
) -> npt.NDArray[np.float32]:
    """Logits ``[N, K]`` of normalized windows ``x: [N, L, T]`` (eval mode, no autograd)."""
    model.eval()
    outs: list[npt.NDArray[np.float32]] = []
    with torch.inference_mode():
        for i in range(0, x.shape[0], batch):
            xb = torch.from_numpy(np.ascontiguousarray(x[i : i + batch]))[:, None].to(device)
            logits, _ = model(xb)
            outs.append(logits.float().cpu().numpy())
    if not outs:
        return np.zeros((0, 0), dtype=np.float32)
    return np.concatenate(outs)


def loss_and_accuracy(
    model: torch.nn.Module, x: torch.Tensor, y: torch.Tensor, batch: int
) -> tuple[float, float]:
    """``(mean cross-entropy, accuracy)`` on ``x: [N, L, T]`` (already on the model's device)."""
    model.eval()
    loss, correct = 0.0, 0
    with torch.inference_mode():
        for i in range(0, x.shape[0], batch):
            logits, _ = model(x[i : i + batch, None])
            loss += float(F.cross_entropy(logits, y[i : i + batch], reduction="sum"))
            correct += int((logits.argmax(1) == y[i : i + batch]).sum())
    n = max(1, x.shape[0])
    return loss / n, correct / n
