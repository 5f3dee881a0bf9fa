"""The daemon's socket protocol, version 1: newline-delimited JSON over a Unix stream socket.

``docs/daemon-protocol.md`` is the normative text; this module is its one
implementation on the daemon side (encoding events, parsing requests). Every
line is one JSON object and ends with ``\\n``; events carry ``"event"``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tactedge.frame import FrameBatch
    from tactedge.runtime.bundle import Bundle
    from tactedge.runtime.classifier import Prediction

__all__ = [
    "DEFAULT_EVENTS",
    "EVENTS",
    "MAX_IN_FLIGHT",
    "MAX_REQUEST_BYTES",
    "PROTOCOL_VERSION",
    "REQUESTS",
    "Request",
    "RequestError",
    "encode",
    "model_info",
    "parse_request",
    "frames_line",
    "prediction_lines",
    "with_dropped",
]

PROTOCOL_VERSION = 1
# A request line longer than this (without its newline) is refused, never buffered.
MAX_REQUEST_BYTES = 4096
# A client's requests awaiting replies, at most: beyond, the daemon reads no more of them
# until it has taken its replies (flow control on the socket, never a refusal).
MAX_IN_FLIGHT = 64
DEFAULT_EVENTS = ("prediction", "status", "model")  # a new client's subscription
EVENTS = (*DEFAULT_EVENTS, "frames")  # what a client can subscribe to ("frames": on request)
REQUESTS = ("status", "reload", "subscribe")
_ARGS = {"status": frozenset(), "reload": frozenset({"model"}),
         "subscribe": frozenset({"events", "probabilities"})}


class RequestError(ValueError):
    """A request line the daemon refuses (the reason goes back in the reply)."""

    def __init__(self, message: str, request: str | None = None, rid: Any = None) -> None:
        super().__init__(message)
        self.request = request
        self.id = rid


@dataclass(frozen=True)
class Request:
    kind: str
    args: dict[str, Any] = field(default_factory=dict)
    id: str | int | None = None


def encode(doc: dict[str, Any]) -> bytes:
    """One protocol line. NaN / infinity never reach the wire (they are not JSON)."""
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode() + b"\n"


def with_dropped(line: bytes, dropped: int) -> bytes:
    """``line`` with ``"dropped": N`` added (events this client lost just before it)."""
    return line[:-2] + b',"dropped":%d}\n' % dropped


def _finite(x: float, digits: int = 4) -> float | None:
    return round(x, digits) if math.isfinite(x) else None


# The prediction event as one bytes template: the daemon sends ten a second, each on a
# cold CPU (the inference before it evicts the caches), where json.dumps of the event
# measured ~100 µs and one %-format of this template ~20 µs. "%.6f" gives the digits
# that round(x, 6) keeps (both are CPython's correctly rounded dtoa), so the parsed
# event equals the json.dumps one; non-finite values take the json.dumps path.
_PREDICTION = (b'{"event":"prediction","seq":%d,"label":%s,"index":%d,"confidence":%.6f,'
               b'"t_end":%d,"seq_end":%d,"t_host":%.6f,"latency_ms":%.4f,'
               b'"inference_ms":%.4f,"fused":%d,"model":%s}\n')
_JSON_STRINGS: dict[str | None, bytes] = {None: b"null"}  # labels and model digests
_PROBABILITIES: dict[int, bytes] = {}  # K -> b"%.6f,...,%.6f"


def _json_string(text: str | None) -> bytes:
    """``text`` as a JSON string (escaped once per distinct label or model)."""
    out = _JSON_STRINGS.get(text)
    if out is None:
        out = json.dumps(text).encode()
        if len(_JSON_STRINGS) < 4096:  # class names of the models served: a few dozen
            _JSON_STRINGS[text] = out
    return out


def _probabilities_json(pred: Prediction, plain: bytes) -> bytes | None:
    values = pred.probabilities.tolist()
    total = math.fsum(values)
    if total - total != 0.0:  # NaN or infinity among them: the json.dumps path decides
        return None
    tpl = _PROBABILITIES.get(len(values))
    if tpl is None:
        tpl = _PROBABILITIES[len(values)] = b",".join([b"%.6f"] * len(values))
    return plain[:-2] + b',"probabilities":[' + tpl % tuple(values) + b"]}\n"


def frames_line(batch: FrameBatch) -> bytes:
    """The ``frames`` event of one batch the skin delivered (§4.8): raw taxel values."""
    return encode({"event": "frames", "seq": batch.seq.tolist(),
                   "t_device": batch.t_device.tolist(),
                   "t_host": [round(t, 6) for t in batch.t_host.tolist()],
                   "lost_before": batch.lost_before.tolist(), "taxels": _values(batch.taxels)})


def _values(taxels: Any) -> list[Any]:
    if taxels.dtype.kind != "f":
        return list(taxels.tolist())
    return [[v if math.isfinite(v) else None for v in row] for row in taxels.tolist()]


def prediction_lines(
    pred: Prediction, seq: int, t_host: float, fused: int, probabilities: bool
) -> tuple[bytes, bytes | None]:
    """The event without probabilities, and (if asked) the one with them."""
    conf, lat, inf = pred.confidence, pred.latency_ms, pred.inference_ms
    total = conf + lat + inf + t_host
    if total - total == 0.0 and type(fused) is int:  # all finite (nearly always)
        strings = _JSON_STRINGS
        label = strings.get(pred.label) or _json_string(pred.label)
        model = strings.get(pred.model) or _json_string(pred.model)
        plain = _PREDICTION % (seq, label, pred.index, conf, pred.t_end, pred.seq_end, t_host,
                               lat, inf, fused, model)
        if not probabilities:
            return plain, None
        full = _probabilities_json(pred, plain)
        if full is not None:
            return plain, full
    return _prediction_lines_json(pred, seq, t_host, fused, probabilities)


def _prediction_lines_json(
    pred: Prediction, seq: int, t_host: float, fused: int, probabilities: bool
) -> tuple[bytes, bytes | None]:
    """:func:`prediction_lines` through json.dumps: the definition of the event."""
    doc: dict[str, Any] = {
        "event": "prediction",
        "seq": seq,
        "label": pred.label,
        "index": pred.index,
        "confidence": _finite(float(pred.confidence), 6),
        "t_end": pred.t_end,
        "seq_end": pred.seq_end,
        "t_host": round(t_host, 6),
        "latency_ms": _finite(pred.latency_ms),
        "inference_ms": _finite(pred.inference_ms),
        "fused": fused,
        "model": pred.model,
    }
    plain = encode(doc)
    if not probabilities:
        return plain, None
    doc["probabilities"] = [round(float(p), 6) for p in pred.probabilities]
    return plain, encode(doc)


def model_info(bundle: Bundle) -> dict[str, Any]:
    """What a client needs to know of the model being served (hello, model events)."""
    meta = bundle.metadata
    g = meta.geometry
    return {
        "digest": bundle.digest,
        "path": None if bundle.path is None else str(bundle.path),
        "class_names": list(meta.class_names),
        "geometry": {"rows": g.rows, "cols": g.cols, "rate_hz": g.rate_hz,
                     "adc_bits": g.adc_bits},
        "window": {"length": meta.window.length, "stride": meta.window.stride},
        "precision": meta.precision,
        "contact_gate": meta.contact is not None,
        "warnings": list(bundle.warnings),
    }


def _subscription(args: dict[str, Any]) -> None:
    events = args.get("events")
    if events is not None and (
        not isinstance(events, list) or not all(isinstance(e, str) and e in EVENTS
                                                for e in events)
    ):
        raise RequestError(f"subscribe: 'events' must be a list drawn from {list(EVENTS)}",
                           "subscribe")
    probs = args.get("probabilities")
    if probs is not None and not isinstance(probs, bool):
        raise RequestError("subscribe: 'probabilities' must be true or false", "subscribe")


def parse_request(line: bytes) -> Request:
    """One request line: a JSON object ``{"request": KIND, ...}``, or ``KIND`` optionally
    followed by a JSON object of arguments (``reload {"model": "b.onnx"}``), for shells."""
    try:
        text = line.decode("utf-8").strip()
    except UnicodeDecodeError as exc:
        raise RequestError("request is not UTF-8") from exc
    if not text:
        raise RequestError("empty request")
    # The reply names the kind whenever it could be read: the word, or a known "request"
    # in an object that parsed (docs/daemon-protocol.md §4.5).
    if text[0] in "{[":
        doc = _json_object(text, None)
        kind = doc.pop("request", None)
    else:
        kind, _, rest = text.partition(" ")
        if kind not in REQUESTS:
            raise RequestError(f"unknown request {kind[:40]!r} (known: {', '.join(REQUESTS)})")
        doc = _json_object(rest, kind) if rest.strip() else {}
    known = kind if isinstance(kind, str) and kind in REQUESTS else None
    rid = doc.pop("id", None)
    if rid is not None and (isinstance(rid, bool) or not isinstance(rid, (str, int))):
        raise RequestError("'id' must be a string or an integer", known)
    if text[0] not in "{[" and "request" in doc:
        raise RequestError("give the request kind once (as the word or as 'request')", known,
                           rid)
    if known is None:
        shown = kind[:40] if isinstance(kind, str) else kind
        if not isinstance(shown, (str, int, float, bool, type(None))):
            shown = type(kind).__name__  # a list or an object: not echoed whole
        raise RequestError(f"unknown request {shown!r} (known: {', '.join(REQUESTS)})",
                           None, rid)
    kind = known
    unknown = sorted(set(doc) - _ARGS[kind])
    if unknown:
        raise RequestError(f"{kind}: unknown argument(s) {', '.join(unknown)}", kind, rid)
    if kind == "subscribe":
        try:
            _subscription(doc)
        except RequestError as exc:
            exc.id = rid
            raise
    if kind == "reload" and doc.get("model") is not None and not isinstance(doc["model"], str):
        raise RequestError("reload: 'model' must be a file name (a string)", kind, rid)
    return Request(kind, doc, rid)


def _json_object(text: str, kind: str | None) -> dict[str, Any]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RequestError(f"malformed JSON: {exc.msg} at column {exc.colno}", kind) from exc
    except (ValueError, RecursionError) as exc:  # e.g. nesting deeper than the parser goes
        raise RequestError("malformed JSON", kind) from exc
    if not isinstance(doc, dict):
        what = "its arguments" if kind else "a request"
        raise RequestError(f"{what} must be a JSON object", kind)
    return doc


def reply(request: str | None, rid: Any, ok: bool, error: str | None = None,
          **result: Any) -> bytes:
    doc: dict[str, Any] = {"event": "reply", "request": request, "ok": ok}
    if rid is not None:
        doc["id"] = rid
    if error is not None:
        doc["error"] = error
    doc.update(result)
    return encode(doc)


def subscribed(events: Iterable[str]) -> list[str]:
    return [e for e in EVENTS if e in set(events)]
