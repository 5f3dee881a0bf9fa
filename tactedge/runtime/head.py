"""A classification head carried in the bundle's metadata and applied in numpy.

A recalibrated bundle (:mod:`tactedge.recalibrate`) keeps its parent's graph
byte for byte and carries the new head beside it, under ``"head"`` in the
metadata (format version 2). The runtime runs the graph, takes its
``embedding [N, D]`` and computes the served logits here; the graph's own
``logits`` are ignored. ``docs/recalibration.md`` has the measurements behind
this choice (against rewriting the graph's head initializers with ``onnx``).

The head's input is the graph's ``embedding`` (the encoder output) or, with
``input "hidden"``, the input of the graph's last layer (the hidden layer of the
trained head, exposed as an extra graph output named by ``tensor``; the
measurements in ``docs/recalibration.md`` show it generalises better to new
materials). Two kinds, both one matrix product on the standardised input
``u = (e − mean) / scale``:

* ``"linear"``: ``logits = u · Wᵀ + b`` (multinomial logistic regression);
* ``"cosine"``: ``logits = τ · (u / ‖u‖) · Wᵀ + b``, the rows of ``W`` unit
  vectors (nearest prototype by cosine similarity, ``τ`` its temperature).

Arrays travel as base64 of little-endian float32, so the document stays plain
JSON and reading it back gives exactly the numbers that were fitted.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError

__all__ = ["HEAD_INPUTS", "HEAD_KINDS", "ClassMemory", "Head", "decode_array", "encode_array"]

F32 = npt.NDArray[np.float32]
HeadKind = Literal["linear", "cosine"]
HEAD_KINDS: tuple[HeadKind, ...] = ("linear", "cosine")
HEAD_INPUTS = ("embedding", "hidden")
_KEYS = frozenset({"kind", "input", "tensor", "graph_classes", "mean", "scale", "weight", "bias",
                   "temperature", "fit"})
_EPS = 1e-12


def encode_array(a: npt.ArrayLike) -> dict[str, Any]:
    """``{"shape", "f32le"}``: exact float32 values as base64."""
    arr = np.ascontiguousarray(np.asarray(a, dtype="<f4"))
    return {"shape": list(arr.shape), "f32le": base64.b64encode(arr.tobytes()).decode("ascii")}


def decode_array(d: Any, what: str) -> F32:
    if not isinstance(d, dict) or set(d) != {"shape", "f32le"}:
        raise ConfigError(f"head {what} must be {{'shape', 'f32le'}}")
    shape = d["shape"]
    if not (isinstance(shape, list) and all(isinstance(n, int) and n >= 0 for n in shape)):
        raise ConfigError(f"head {what} shape must be a list of sizes, got {shape!r}")
    try:
        raw = base64.b64decode(str(d["f32le"]), validate=True)
    except ValueError as exc:
        raise ConfigError(f"head {what} is not valid base64") from exc
    n = math.prod(shape)
    if len(raw) != 4 * n:
        raise ConfigError(f"head {what}: {len(raw)} bytes for shape {shape}")
    out: F32 = np.frombuffer(raw, dtype="<f4").astype(np.float32).reshape(shape)
    if not np.isfinite(out).all():
        raise ConfigError(f"head {what} holds non-finite values")
    return out


@dataclass(frozen=True, eq=False)
class Head:
    """``weight: [K, D]``, ``bias: [K]``, ``mean``/``scale: [D]``; ``graph_classes``: the
    size of the graph's own logits (which this head replaces)."""

    kind: HeadKind
    mean: F32
    scale: F32
    weight: F32
    bias: F32
    graph_classes: int
    temperature: float = 1.0
    input: str = "embedding"
    tensor: str = "embedding"  # the graph output the head reads
    fit: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in HEAD_KINDS:
            raise ConfigError(f"head kind must be one of {HEAD_KINDS}, got {self.kind!r}")
        if self.input not in HEAD_INPUTS:
            raise ConfigError(f"head input must be one of {HEAD_INPUTS}, got {self.input!r}")
        if not (isinstance(self.tensor, str) and self.tensor):
            raise ConfigError("head tensor must name a graph output")
        if self.input == "embedding" and self.tensor != "embedding":
            raise ConfigError("a head on the embedding reads the 'embedding' output")
        if self.input == "hidden" and self.tensor in ("logits", "embedding", "window"):
            raise ConfigError(f"a head on the hidden layer cannot read {self.tensor!r}")
        w = self.weight
        if w.ndim != 2 or w.shape[0] < 1 or w.shape[1] < 1:
            raise ConfigError(f"head weight must be [K, D], got shape {list(w.shape)}")
        k, d = w.shape
        sizes = (("bias", self.bias, k), ("mean", self.mean, d), ("scale", self.scale, d))
        for name, a, n in sizes:
            if a.shape != (n,):
                raise ConfigError(f"head {name} must have shape [{n}], got {list(a.shape)}")
        for name, a in (("weight", w), ("bias", self.bias), ("mean", self.mean),
                        ("scale", self.scale)):
            if not np.isfinite(a).all():
                raise ConfigError(f"head {name} holds non-finite values")
        if not (self.scale > 0).all():
            raise ConfigError("head scale must be positive")
        if not (isinstance(self.graph_classes, int) and self.graph_classes >= 1):
            raise ConfigError(f"head graph_classes must be >= 1, got {self.graph_classes!r}")
        t = self.temperature
        if not (isinstance(t, (int, float)) and math.isfinite(t) and t > 0):
            raise ConfigError(f"head temperature must be a positive number, got {t!r}")

    @property
    def num_classes(self) -> int:
        return int(self.weight.shape[0])

    @property
    def dim(self) -> int:
        return int(self.weight.shape[1])

    def logits(self, embedding: npt.ArrayLike) -> F32:
        """``embedding: [N, D]`` → ``logits [N, K]`` (float32)."""
        e = np.asarray(embedding, dtype=np.float32)
        u = (e - self.mean) / self.scale
        if self.kind == "cosine":
            norm = np.sqrt(np.einsum("nd,nd->n", u, u))[:, None]
            u = u * (np.float32(self.temperature) / np.maximum(norm, np.float32(_EPS)))
        out: F32 = (u @ self.weight.T + self.bias).astype(np.float32, copy=False)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "input": self.input,
            "tensor": self.tensor,
            "graph_classes": self.graph_classes,
            "mean": encode_array(self.mean),
            "scale": encode_array(self.scale),
            "weight": encode_array(self.weight),
            "bias": encode_array(self.bias),
            "temperature": float(self.temperature),
            "fit": self.fit,
        }

    @classmethod
    def from_dict(cls, d: Any) -> Head:
        """Strict: :class:`ConfigError` on a missing, unknown or bad field."""
        if not isinstance(d, dict):
            raise ConfigError(f"head must be an object, got {type(d).__name__}")
        missing = sorted(_KEYS - {"fit", "tensor"} - d.keys())
        if missing:
            raise ConfigError(f"head lacks {missing}")
        unknown = sorted(d.keys() - _KEYS)
        if unknown:
            raise ConfigError(f"head has unknown fields {unknown}")
        fit = d.get("fit", {})
        if not isinstance(fit, dict):
            raise ConfigError("head fit must be an object")
        return cls(
            kind=d["kind"],
            input=d["input"],
            tensor=d.get("tensor", "embedding"),
            graph_classes=d["graph_classes"],
            mean=decode_array(d["mean"], "mean"),
            scale=decode_array(d["scale"], "scale"),
            weight=decode_array(d["weight"], "weight"),
            bias=decode_array(d["bias"], "bias"),
            temperature=d["temperature"],
            fit=fit,
        )


@dataclass(frozen=True, eq=False)
class ClassMemory:
    """Per-class statistics of the embedding: ``mean [K, D]``, pooled within-class
    ``std [D]``, ``count [K]`` windows behind each mean; optionally ``level [K, T]``,
    each class's mean normalized value per taxel (what a drift refit of the
    normalizer matches a new skin's recording against), and ``day_spread [T]``, how
    far a recording day moves those levels (what a refit's change must exceed to be
    more than that day's own).

    What a later recalibration learns the known classes against when the
    technician records only new ones (``--add``): pseudo-embeddings drawn from
    ``N(mean_k, diag std²)`` stand in for the training windows the robot does not have.

    ``tensor`` names the graph tensor the means are of: ``None`` is the bundle's head
    input (or, without a head, the ``embedding``). The export writes it explicitly — the
    hidden layer of the trained head, which the graph does not output — so that a
    recalibration can tell whether the memory fits the features it fits on.
    """

    class_names: tuple[str, ...]
    mean: F32
    std: F32
    count: tuple[int, ...]
    level: F32 | None = None
    spread: F32 | None = None  # [K, T]: mean over windows of the std over time per taxel
    tensor: str | None = None
    # [T]: how far one recording day moves each taxel's mean normalized level (the pooled
    # std of the (class, day) means about their class's); None without two days
    day_spread: F32 | None = None

    def __post_init__(self) -> None:
        k = len(self.class_names)
        if self.level is not None and (self.level.ndim != 2 or self.level.shape[0] != k):
            raise ConfigError(f"memory level must be [{k}, T], got {list(self.level.shape)}")
        if self.spread is not None and (self.level is None
                                        or self.spread.shape != self.level.shape):
            raise ConfigError("memory spread must be [K, T], like level")
        if k < 1 or len(set(self.class_names)) != k:
            raise ConfigError("memory class_names must be unique and non-empty")
        if self.mean.ndim != 2 or self.mean.shape[0] != k:
            raise ConfigError(f"memory mean must be [{k}, D], got {list(self.mean.shape)}")
        if self.std.shape != (self.mean.shape[1],) or not (self.std >= 0).all():
            raise ConfigError("memory std must be [D], non-negative")
        if len(self.count) != k or not all(isinstance(c, int) and c >= 1 for c in self.count):
            raise ConfigError("memory count must hold one positive integer per class")
        if not (np.isfinite(self.mean).all() and np.isfinite(self.std).all()):
            raise ConfigError("memory holds non-finite values")
        if self.tensor is not None and not (isinstance(self.tensor, str) and self.tensor):
            raise ConfigError("memory tensor must be a non-empty name")
        if self.day_spread is not None and (
                self.level is None or self.day_spread.shape != self.level.shape[1:]
                or not (np.isfinite(self.day_spread).all() and (self.day_spread >= 0).all())):
            raise ConfigError("memory day_spread must be [T], finite, non-negative, with level")

    @property
    def dim(self) -> int:
        return int(self.mean.shape[1])

    def to_dict(self) -> dict[str, Any]:
        d = {"class_names": list(self.class_names), "mean": encode_array(self.mean),
             "std": encode_array(self.std), "count": list(self.count)}
        if self.level is not None:
            d["level"] = encode_array(self.level)
        if self.spread is not None:
            d["spread"] = encode_array(self.spread)
        if self.tensor is not None:
            d["tensor"] = self.tensor
        if self.day_spread is not None:
            d["day_spread"] = encode_array(self.day_spread)
        return d

    @classmethod
    def from_dict(cls, d: Any) -> ClassMemory:
        need = {"class_names", "mean", "std", "count"}
        optional = {"level", "spread", "tensor", "day_spread"}
        if not isinstance(d, dict) or not need <= set(d) <= need | optional:
            raise ConfigError("memory must be {'class_names', 'mean', 'std', 'count'"
                              "[, 'level', 'spread', 'tensor', 'day_spread']}")
        names, count = d["class_names"], d["count"]
        if not (isinstance(names, list) and all(isinstance(n, str) and n for n in names)):
            raise ConfigError("memory class_names must be a list of names")
        if not isinstance(count, list):
            raise ConfigError("memory count must be a list")
        level = decode_array(d["level"], "memory level") if "level" in d else None
        spread = decode_array(d["spread"], "memory spread") if "spread" in d else None
        day = decode_array(d["day_spread"], "memory day_spread") if "day_spread" in d else None
        return cls(tuple(names), decode_array(d["mean"], "memory mean"),
                   decode_array(d["std"], "memory std"), tuple(count), level, spread,
                   d.get("tensor"), day)
