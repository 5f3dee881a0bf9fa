"""Rewrite an ONNX file's ``metadata_props`` without the ``onnx`` package.

A bundle is one serialized ``ModelProto``. Its metadata entries are field 14
(``repeated StringStringEntryProto``: ``key`` = 1, ``value`` = 2), and protobuf
readers accept top-level fields in any order, so replacing an entry only needs
a walk over the top-level fields: every other byte of the file (graph, weights,
opsets) is copied unchanged. This is what lets the robot write a new bundle
(:mod:`tactedge.recalibrate`) with numpy and the standard library only;
``docs/recalibration.md`` has the measured cost of the alternative (the ``onnx``
package on the robot).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Mapping

import numpy as np
import numpy.typing as npt

from tactedge.errors import BundleCorruptError

__all__ = ["dense_layer", "graph_outputs", "last_layer_input", "producer", "read_props",
           "with_output", "with_props"]

_METADATA_PROPS = 14  # ModelProto.metadata_props
_IR_VERSION, _PRODUCER_NAME = 1, 2  # ModelProto.ir_version, .producer_name
_WIRE_VARINT, _WIRE_I64, _WIRE_LEN, _WIRE_I32 = 0, 1, 2, 5


def _varint(data: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(data) or shift > 63:
            raise BundleCorruptError("not an ONNX model: truncated protobuf varint")
        b = data[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while True:
        b = value & 0x7F
        value >>= 7
        if value:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _fields(data: bytes) -> Iterator[tuple[int, int, int, int, int]]:
    """``(field, wire, start, payload_start, end)`` of each top-level field."""
    i = 0
    while i < len(data):
        start = i
        tag, i = _varint(data, i)
        field, wire = tag >> 3, tag & 7
        if field == 0:
            raise BundleCorruptError("not an ONNX model: protobuf field number 0")
        if wire == _WIRE_VARINT:
            _, i = _varint(data, i)
            payload = i
        elif wire == _WIRE_I64:
            payload, i = i, i + 8
        elif wire == _WIRE_I32:
            payload, i = i, i + 4
        elif wire == _WIRE_LEN:
            n, payload = _varint(data, i)
            i = payload + n
        else:
            raise BundleCorruptError(f"not an ONNX model: protobuf wire type {wire}")
        if i > len(data):
            raise BundleCorruptError("not an ONNX model: truncated protobuf field")
        yield field, wire, start, payload, i


def _entry(data: bytes) -> tuple[str, str]:
    key = value = b""
    for field, wire, _, payload, end in _fields(data):
        if wire == _WIRE_LEN and field == 1:
            key = data[payload:end]
        elif wire == _WIRE_LEN and field == 2:
            value = data[payload:end]
    try:
        return key.decode("utf-8"), value.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BundleCorruptError("metadata entry is not UTF-8") from exc


def read_props(data: bytes) -> dict[str, str]:
    """The file's ``metadata_props`` as a dict (the last entry wins, as in onnxruntime)."""
    out: dict[str, str] = {}
    for field, wire, _, payload, end in _fields(data):
        if field == _METADATA_PROPS and wire == _WIRE_LEN:
            key, value = _entry(data[payload:end])
            out[key] = value
    return out


def _len_field(field: int, payload: bytes) -> bytes:
    return _encode_varint((field << 3) | _WIRE_LEN) + _encode_varint(len(payload)) + payload


def with_props(data: bytes, props: Mapping[str, str], producer: str | None = None) -> bytes:
    """``data`` with each ``props[key]`` set (earlier entries of those keys removed) and,
    given ``producer``, ``producer_name`` set to it where the ``onnx`` package's own
    serializer puts it (in place, else after ``ir_version``)."""
    name = None if producer is None else _len_field(_PRODUCER_NAME, producer.encode("utf-8"))
    fields = list(_fields(data))
    numbers = {f for f, *_ in fields}
    insert = name if name is not None and _PRODUCER_NAME not in numbers else None
    parts: list[bytes] = []
    if insert is not None and _IR_VERSION not in numbers:
        parts.append(insert)
    for field, wire, start, payload, end in fields:
        if field == _METADATA_PROPS and wire == _WIRE_LEN:
            key, _ = _entry(data[payload:end])
            if key in props:
                continue
        if field == _PRODUCER_NAME and name is not None:
            parts.append(name)
            continue
        parts.append(data[start:end])
        if field == _IR_VERSION and insert is not None:
            parts.append(insert)
    for key, value in props.items():
        entry = _len_field(1, key.encode("utf-8")) + _len_field(2, value.encode("utf-8"))
        parts.append(_len_field(_METADATA_PROPS, entry))
    return b"".join(parts)


_GRAPH = 7  # ModelProto.graph
_NODE, _GRAPH_OUTPUT = 1, 12  # GraphProto.node, GraphProto.output
_NODE_INPUT, _NODE_OUTPUT, _NODE_OP_TYPE = 1, 2, 4  # NodeProto.input, .output, .op_type


def _strings(data: bytes, field: int) -> list[str]:
    return [data[p:e].decode("utf-8", "replace") for f, w, _, p, e in _fields(data)
            if f == field and w == _WIRE_LEN]


def _graph(data: bytes) -> tuple[int, int, int]:
    for field, wire, start, payload, end in _fields(data):
        if field == _GRAPH and wire == _WIRE_LEN:
            return start, payload, end
    raise BundleCorruptError("not an ONNX model: no graph")


def graph_outputs(data: bytes) -> list[str]:
    """Names of the graph's outputs, in order."""
    _, p, e = _graph(data)
    g = data[p:e]
    return [_strings(g[gp:ge], 1)[0] for f, w, _, gp, ge in _fields(g)
            if f == _GRAPH_OUTPUT and w == _WIRE_LEN]


def producer(data: bytes, tensor: str) -> tuple[str, list[str]]:
    """``(op_type, inputs)`` of the node that produces ``tensor``."""
    _, p, e = _graph(data)
    g = data[p:e]
    for f, w, _, np_, ne in _fields(g):
        if f == _NODE and w == _WIRE_LEN:
            node = g[np_:ne]
            if tensor in _strings(node, _NODE_OUTPUT):
                op = _strings(node, _NODE_OP_TYPE)
                return (op[0] if op else ""), _strings(node, _NODE_INPUT)
    raise BundleCorruptError(f"no node of the graph produces {tensor!r}")


def last_layer_input(data: bytes, tensor: str = "logits") -> str:
    """The tensor the graph's last dense layer (Gemm / MatMul, then any Add or Identity)
    reads to produce ``tensor``: for TacNet-II, the hidden layer of the head."""
    t = tensor
    for _ in range(8):
        op, inputs = producer(data, t)
        if op in ("Gemm", "MatMul") and inputs:
            return inputs[0]
        if op in ("Add", "Identity") and inputs:
            t = inputs[0]
            continue
        break
    raise BundleCorruptError(f"cannot find the dense layer that produces {tensor!r}")


def _dim(d: int | str) -> bytes:
    if isinstance(d, str):
        return _len_field(1, _len_field(2, d.encode()))  # dim_param
    return _len_field(1, b"\x08" + _encode_varint(d))  # dim_value


def _value_info(name: str, batch: str, dim: int | str) -> bytes:
    dims = _dim(batch) + _dim(dim)
    tensor = b"\x08\x01" + _len_field(2, dims)  # elem_type FLOAT, shape
    return _len_field(1, name.encode()) + _len_field(2, _len_field(1, tensor))


def with_output(data: bytes, tensor: str, dim: int | str, batch: str = "N") -> bytes:
    """``data`` with the float tensor ``tensor [batch, dim]`` added to the graph's outputs
    (an intermediate the graph computes anyway; the weights are not touched)."""
    if tensor in graph_outputs(data):
        return data
    start, p, e = _graph(data)
    graph = data[p:e] + _len_field(_GRAPH_OUTPUT, _value_info(tensor, batch, dim))
    return data[:start] + _len_field(_GRAPH, graph) + data[e:]



_GRAPH_INITIALIZER = 5  # GraphProto.initializer
_NODE_ATTRIBUTE = 5  # NodeProto.attribute
_TENSOR_DIMS, _TENSOR_TYPE, _TENSOR_FLOATS, _TENSOR_NAME, _TENSOR_RAW = 1, 2, 4, 8, 9
_ATTR_NAME, _ATTR_F, _ATTR_I = 1, 2, 3
_DTYPES = {1: "<f4", 10: "<f2"}  # TensorProto.FLOAT, FLOAT16


def _values(data: bytes) -> Iterator[tuple[int, int, int | bytes]]:
    """``(field, wire, value)``: a varint's integer, else the field's payload bytes."""
    for field, wire, start, payload, end in _fields(data):
        if wire == _WIRE_VARINT:
            i = start
            while data[i] >= 0x80:  # skip the tag
                i += 1
            yield field, wire, _varint(data, i + 1)[0]
        else:
            yield field, wire, data[payload:end]


def _float_initializer(g: bytes, name: str) -> npt.NDArray[np.float32] | None:
    for f, _, t in _values(g):
        if f != _GRAPH_INITIALIZER or not isinstance(t, bytes):
            continue
        if _strings(t, _TENSOR_NAME) != [name]:
            continue
        dims: list[int] = []
        dtype, raw = 0, b""
        for tf, tw, v in _values(t):
            if tf == _TENSOR_DIMS and isinstance(v, int):
                dims.append(v)
            elif tf == _TENSOR_DIMS and isinstance(v, bytes):  # packed
                i = 0
                while i < len(v):
                    d, i = _varint(v, i)
                    dims.append(d)
            elif tf == _TENSOR_TYPE and isinstance(v, int):
                dtype = v
            elif tf in (_TENSOR_RAW, _TENSOR_FLOATS) and isinstance(v, bytes) and tw == _WIRE_LEN:
                raw = v
        if dtype not in _DTYPES:
            raise BundleCorruptError(f"initializer {name!r} is not float (type {dtype})")
        arr = np.frombuffer(raw, _DTYPES[dtype])
        if arr.size != int(np.prod(dims)):
            raise BundleCorruptError(f"initializer {name!r} holds {arr.size} values, not {dims}")
        return arr.reshape(dims).astype(np.float32)
    return None


def _float_weight(g: bytes, name: str) -> npt.NDArray[np.float32] | None:
    """An initializer, or a Cast of one (a float16-stored weight the graph widens)."""
    direct = _float_initializer(g, name)
    if direct is not None:
        return direct
    for f, _, node in _values(g):
        if f == _NODE and isinstance(node, bytes) and name in _strings(node, _NODE_OUTPUT):
            inputs = _strings(node, _NODE_INPUT)
            if _strings(node, _NODE_OP_TYPE) == ["Cast"] and len(inputs) == 1:
                return _float_initializer(g, inputs[0])
            return None
    return None


def _attributes(node: bytes) -> dict[str, float]:
    out: dict[str, float] = {}
    for f, _, a in _values(node):
        if f != _NODE_ATTRIBUTE or not isinstance(a, bytes):
            continue
        names = _strings(a, _ATTR_NAME)
        for af, _, v in _values(a):
            if names and af == _ATTR_I and isinstance(v, int):
                out[names[0]] = float(v)
            elif names and af == _ATTR_F and isinstance(v, bytes):
                out[names[0]] = float(struct.unpack("<f", v)[0])
    return out


def _node_of(g: bytes, tensor: str) -> bytes | None:
    for f, _, node in _values(g):
        if f == _NODE and isinstance(node, bytes) and tensor in _strings(node, _NODE_OUTPUT):
            return node
    return None


def dense_layer(data: bytes, tensor: str = "logits"
                ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """``(weight [K, D], bias [K])`` of the float dense layer that produces
    ``tensor = input · weightᵀ + bias`` — a Gemm, or a MatMul followed by an Add of the
    bias: what a recalibration anchors a new head to (``tactedge.recalibrate``). Any
    other form (quantized weights, no bias, a scaled Gemm) is refused with the reason."""
    _, p, e = _graph(data)
    g = data[p:e]
    node = _node_of(g, tensor)
    if node is None:
        raise BundleCorruptError(f"no node of the graph produces {tensor!r}")
    op, inputs = _strings(node, _NODE_OP_TYPE), _strings(node, _NODE_INPUT)
    if op == ["Add"] and len(inputs) == 2:
        for z_name, b_name in (inputs, inputs[::-1]):
            inner = _node_of(g, z_name)
            bias = _float_weight(g, b_name)
            if (inner is not None and bias is not None
                    and _strings(inner, _NODE_OP_TYPE) == ["MatMul"]):
                mm = _strings(inner, _NODE_INPUT)
                weight = _float_weight(g, mm[1]) if len(mm) == 2 else None
                if weight is not None and weight.ndim == 2 and bias.shape == weight.shape[1:]:
                    return np.ascontiguousarray(weight.T), bias
        raise BundleCorruptError(f"{tensor!r} is an Add, not of a float MatMul and a bias")
    if op != ["Gemm"] or len(inputs) != 3:
        raise BundleCorruptError(f"{tensor!r} is not produced by a Gemm with a bias")
    at = _attributes(node)
    if at.get("transA", 0.0) or at.get("alpha", 1.0) != 1.0 or at.get("beta", 1.0) != 1.0:
        raise BundleCorruptError(f"the Gemm producing {tensor!r} is not a plain x·Wᵀ + b")
    weight, bias = _float_weight(g, inputs[1]), _float_weight(g, inputs[2])
    if weight is None or bias is None or weight.ndim != 2:
        raise BundleCorruptError(f"the Gemm producing {tensor!r} has no float weights")
    if not at.get("transB", 0.0):
        weight = np.ascontiguousarray(weight.T)
    if bias.shape != (weight.shape[0],):
        raise BundleCorruptError(f"the Gemm producing {tensor!r}: bias does not fit")
    return weight, bias
