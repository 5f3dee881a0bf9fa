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
JSON and reading it back gives exactly the numbers that were fitted. A class memory
may instead be stored compactly (:data:`MEMORY_ENCODINGS`, ``ClassMemory.encoding``):
its per-class means as integer steps of a fraction of each dimension's pooled
within-class spread, zlib-compressed, and its other arrays as float16; the shipped
bundle carries its memory so within its 2 MB budget (``docs/results/default-model.md``).
"""

from __future__ import annotations

import base64
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError

__all__ = ["HEAD_INPUTS", "HEAD_KINDS", "MEMORY_ENCODINGS", "MEMORY_STEP", "ClassMemory", "Head",
           "decode_array", "encode_array"]

F32 = npt.NDArray[np.float32]
HeadKind = Literal["linear", "cosine"]
HEAD_KINDS: tuple[HeadKind, ...] = ("linear", "cosine")
HEAD_INPUTS = ("embedding", "hidden")
_KEYS = frozenset({"kind", "input", "tensor", "graph_classes", "mean", "scale", "weight", "bias",
                   "temperature", "fit"})
_EPS = 1e-12
# How a class memory's arrays are stored: "f32" exactly (base64 of float32), or "compact":
# the means in int8 steps of MEMORY_STEP pooled within-class standard deviations (each
# mean within half a step of its value), std as float16, level, spread and day_spread in
# int8 steps of max|a| / 127; the int8 arrays zlib-compressed.
MEMORY_ENCODINGS = ("f32", "compact")
MEMORY_STEP = 1.0
# A dimension whose pooled spread is (near) zero is stepped in this fraction of the median
# dimension's spread instead: a dead unit's means then quantize to exact zeros.
_STEP_FLOOR = 1.0 / 64
_I8 = 127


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
        out = np.empty((e.shape[0], self.weight.shape[0]), np.float32)
        return self.logits_into(e, np.empty_like(e), out)

    def logits_into(self, embedding: F32, scratch: F32, out: F32) -> F32:
        """:meth:`logits` of a float32 ``embedding [N, D]`` written into ``out [N, K]``,
        with ``scratch [N, D]`` for ``u``: no buffer of its own (the live stream's bound
        call keeps them)."""
        u = np.subtract(embedding, self.mean, out=scratch)
        np.divide(u, self.scale, out=u)
        if self.kind == "cosine":
            norm = np.sqrt(np.einsum("nd,nd->n", u, u))[:, None]
            np.multiply(u, np.float32(self.temperature) / np.maximum(norm, np.float32(_EPS)),
                        out=u)
        np.matmul(u, self.weight.T, out=out)
        out += self.bias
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


def _encode_half(a: npt.ArrayLike, what: str) -> dict[str, Any]:
    """``{"shape", "f16le"}``: float16 values as base64."""
    full = np.asarray(a, dtype="<f4")
    if not (np.abs(full) <= np.finfo(np.float16).max).all():
        raise ConfigError(f"memory {what} holds values outside float16's range")
    arr = np.ascontiguousarray(full.astype("<f2"))
    return {"shape": list(arr.shape), "f16le": base64.b64encode(arr.tobytes()).decode("ascii")}


def _step_unit(std: F32, steps: float) -> F32:
    """Per dimension, the size of one step of the compact means: ``steps`` of its pooled
    std, floored for (near) dead dimensions."""
    positive = std[std > 0]
    floor = _STEP_FLOOR * (float(np.median(positive)) if positive.size else 1.0)
    unit: F32 = (steps * np.maximum(std, floor)).astype(np.float32)
    return unit


def _int8_steps(a: F32, unit: npt.ArrayLike, what: str) -> str:
    """``a / unit`` rounded to int8, in column order (a class memory's columns are its
    dimensions: alike values side by side compress better), zlib, base64."""
    q = np.rint(np.asarray(a, np.float64) / np.asarray(unit, np.float64))
    if not (np.abs(q) <= _I8).all():
        raise ConfigError(f"memory {what} does not fit int8 steps")
    raw = q.astype(np.int8).tobytes(order="F")
    return base64.b64encode(zlib.compress(raw, 9)).decode("ascii")


def _encode_stepped(a: F32, what: str) -> dict[str, Any]:
    """``{"shape", "step", "i8z"}``: ``a`` in int8 steps of ``max|a| / 127``."""
    top = float(np.abs(a).max()) if a.size else 0.0
    step = top / _I8 if top > 0 else 1.0
    return {"shape": list(a.shape), "step": step, "i8z": _int8_steps(a, step, what)}


def _encode_mean(mean: F32, std: F32) -> dict[str, Any]:
    """``{"shape", "std_steps", "i8z"}``: the means in int8 steps of :data:`MEMORY_STEP`
    times each dimension's pooled std (``std`` as it is read back)."""
    return {"shape": list(mean.shape), "std_steps": MEMORY_STEP,
            "i8z": _int8_steps(mean, _step_unit(std, MEMORY_STEP)[None, :], "mean")}


def _inflate_int8(text: Any, shape: list[int], what: str) -> npt.NDArray[np.float64]:
    want = math.prod(shape)
    inflate = zlib.decompressobj()
    try:
        raw = inflate.decompress(_b64(text, what), want + 1)  # bounded: no zlib bomb
    except zlib.error as exc:
        raise ConfigError(f"memory {what} is not valid zlib data") from exc
    if len(raw) != want or not inflate.eof or inflate.unconsumed_tail:
        raise ConfigError(f"memory {what}: {len(raw)} bytes for int8 shape {shape}")
    q: npt.NDArray[np.float64] = np.frombuffer(raw, np.int8).astype(np.float64).reshape(
        shape, order="F")
    return q


def _decode_memory_array(d: Any, what: str, std: F32 | None = None) -> tuple[F32, str]:
    """A memory array in any of its encodings, and which ("f32" or "compact"); ``std``:
    the decoded pooled std the compact means are stepped in (only for the mean)."""
    keys = set(d) if isinstance(d, dict) else set()
    if "f32le" in keys:
        return decode_array(d, f"memory {what}"), "f32"
    if keys == {"shape", "f16le"} and std is None:
        shape = _shape(d["shape"], what)
        raw = _b64(d["f16le"], what)
        if len(raw) != 2 * math.prod(shape):
            raise ConfigError(f"memory {what}: {len(raw)} bytes for float16 shape {shape}")
        half = np.frombuffer(raw, dtype="<f2").astype(np.float32).reshape(shape)
        if not np.isfinite(half).all():
            raise ConfigError(f"memory {what} holds non-finite values")
        return half, "compact"
    if keys == {"shape", "step", "i8z"} and std is None:
        shape, step = _shape(d["shape"], what), d["step"]
        if not (isinstance(step, float) and math.isfinite(step) and step > 0):
            raise ConfigError(f"memory {what} step must be a positive number, got {step!r}")
        out: F32 = (_inflate_int8(d["i8z"], shape, what) * step).astype(np.float32)
        return out, "compact"
    if keys == {"shape", "std_steps", "i8z"} and std is not None:
        shape = _shape(d["shape"], what)
        if d["std_steps"] != MEMORY_STEP:
            raise ConfigError(f"memory {what}: steps of {d['std_steps']!r} std, this runtime "
                              f"reads {MEMORY_STEP}")
        if len(shape) != 2 or shape[1] != std.shape[0]:
            raise ConfigError(f"memory {what}: shape {shape} does not fit std [{std.shape[0]}]")
        unit = _step_unit(std, MEMORY_STEP).astype(np.float64)
        mean: F32 = (_inflate_int8(d["i8z"], shape, what) * unit[None, :]).astype(np.float32)
        return mean, "compact"
    allowed = ("{'shape', 'f32le'} or {'shape', 'std_steps', 'i8z'}" if std is not None else
               "{'shape', 'f32le'}, {'shape', 'f16le'} or {'shape', 'step', 'i8z'}")
    raise ConfigError(f"memory {what} must be {allowed}")


def _shape(shape: Any, what: str) -> list[int]:
    if not (isinstance(shape, list) and all(isinstance(n, int) and not isinstance(n, bool)
                                            and n >= 0 for n in shape)):
        raise ConfigError(f"memory {what} shape must be a list of sizes, got {shape!r}")
    return shape


def _b64(text: Any, what: str) -> bytes:
    try:
        return base64.b64decode(str(text), validate=True)
    except ValueError as exc:
        raise ConfigError(f"memory {what} is not valid base64") from exc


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

    ``encoding`` (:data:`MEMORY_ENCODINGS`) is how :meth:`to_dict` stores the arrays; a
    memory read back keeps the encoding it was stored in.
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
    encoding: str = "f32"

    def __post_init__(self) -> None:
        k = len(self.class_names)
        if self.encoding not in MEMORY_ENCODINGS:
            raise ConfigError(f"memory encoding must be one of {MEMORY_ENCODINGS}, "
                              f"got {self.encoding!r}")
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
        enc: Callable[[F32, str], dict[str, Any]]
        if self.encoding == "compact":
            enc = _encode_stepped
            std = _encode_half(self.std, "std")
            # The steps are of the std as it is read back, so reading gives the same means.
            mean = _encode_mean(self.mean, _decode_memory_array(std, "std")[0])
        else:
            def enc(a: F32, what: str) -> dict[str, Any]:
                return encode_array(a)
            std, mean = encode_array(self.std), encode_array(self.mean)
        d: dict[str, Any] = {"class_names": list(self.class_names), "mean": mean, "std": std,
                             "count": list(self.count)}
        if self.level is not None:
            d["level"] = enc(self.level, "level")
        if self.spread is not None:
            d["spread"] = enc(self.spread, "spread")
        if self.tensor is not None:
            d["tensor"] = self.tensor
        if self.day_spread is not None:
            d["day_spread"] = enc(self.day_spread, "day_spread")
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
        std, std_enc = _decode_memory_array(d["std"], "std")
        if std.ndim != 1 or not (std >= 0).all():
            raise ConfigError("memory std must be [D], non-negative")
        mean, encoding = _decode_memory_array(d["mean"], "mean", std)
        arrays: dict[str, F32 | None] = {}
        for key in ("level", "spread", "day_spread"):
            arrays[key] = None
            if key in d:
                arrays[key], enc = _decode_memory_array(d[key], key)
                if enc != encoding:
                    raise ConfigError(f"memory {key} is stored {enc}, its mean {encoding}")
        if std_enc != encoding:
            raise ConfigError(f"memory std is stored {std_enc}, its mean {encoding}")
        return cls(tuple(names), mean, std, tuple(count), arrays["level"], arrays["spread"],
                   d.get("tensor"), arrays["day_spread"], encoding)
