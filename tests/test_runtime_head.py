"""Metadata version 2: a head carried beside the graph, read back by the runtime; version 1
bundles (the model shipped until 2026-12-23, a hand-built fixture) still load and run as
before."""

from __future__ import annotations

import base64
import json
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from runtime_bundles import LEGACY_SHIPPED, make_metadata, model_bytes

from tactedge.errors import BundleCorruptError, ConfigError
from tactedge.runtime import onnx_props
from tactedge.runtime.bundle import Bundle, default_model_path
from tactedge.runtime.head import ClassMemory, Head
from tactedge.runtime.metadata import METADATA_KEY, BundleMetadata


def _head(k: int = 3, d: int = 4, kind: str = "linear", seed: int = 0) -> Head:
    rng = np.random.default_rng(seed)
    return Head(
        kind=kind,  # type: ignore[arg-type]
        mean=rng.normal(0, 1, d).astype(np.float32),
        scale=rng.uniform(0.5, 2, d).astype(np.float32),
        weight=rng.normal(0, 1, (k, d)).astype(np.float32),
        bias=rng.normal(0, 1, k).astype(np.float32),
        graph_classes=3,
        temperature=7.0,
    )


def _v2(meta: BundleMetadata, head: Head, names: tuple[str, ...]) -> BundleMetadata:
    return replace(meta, class_names=names, format_version=2, head=head.to_dict())


def test_head_json_round_trip_is_exact() -> None:
    h = _head(kind="cosine")
    back = Head.from_dict(json.loads(json.dumps(h.to_dict())))
    for a in ("mean", "scale", "weight", "bias"):
        assert np.array_equal(getattr(back, a), getattr(h, a))
    e = np.random.default_rng(1).normal(0, 1, (5, 4)).astype(np.float32)
    assert np.array_equal(back.logits(e), h.logits(e))


def test_linear_and_cosine_logits_match_their_formulas() -> None:
    e = np.random.default_rng(2).normal(0, 3, (6, 4))
    lin, cos = _head(), _head(kind="cosine")
    u = (e - lin.mean) / lin.scale
    assert np.allclose(lin.logits(e), u @ lin.weight.T + lin.bias, atol=1e-4)
    un = u / np.linalg.norm(u, axis=1, keepdims=True)
    assert np.allclose(cos.logits(e), 7.0 * un @ cos.weight.T + cos.bias, atol=1e-4)


@pytest.mark.parametrize("kind", ["linear", "cosine"])
def test_logits_into_gives_the_same_numbers_in_the_given_buffers(kind: str) -> None:
    """The live stream's bound call computes a head's logits in place: bit for bit
    what :meth:`Head.logits` gives, in the buffers it was handed."""
    h = _head(k=5, d=4, kind=kind)
    e = np.random.default_rng(3).normal(0, 3, (1, 4)).astype(np.float32)
    scratch, out = np.empty((1, 4), np.float32), np.full((1, 5), np.nan, np.float32)
    got = h.logits_into(e, scratch, out)
    assert got is out
    assert np.array_equal(out, h.logits(e))


@pytest.mark.parametrize(
    "change, match",
    [
        ({"kind": "mlp"}, "kind"),
        ({"input": "logits"}, "input"),
        ({"graph_classes": 0}, "graph_classes"),
        ({"temperature": -1.0}, "temperature"),
        ({"extra": 1}, "unknown"),
    ],
)
def test_bad_head_fields_are_refused(change: dict[str, object], match: str) -> None:
    d = _head().to_dict()
    d.update(change)
    with pytest.raises(ConfigError, match=match):
        Head.from_dict(d)


def test_nonfinite_head_is_refused() -> None:
    w = _head().weight.copy()
    w[0, 0] = np.nan
    with pytest.raises(ConfigError, match="non-finite"):
        replace(_head(), weight=w)


def test_a_v2_bundle_serves_the_head_on_the_embedding() -> None:
    base = make_metadata()
    names = ("a", "b", "c", "d", "e")
    head = replace(_head(k=5), graph_classes=base.num_classes)
    meta = _v2(base, head, names)
    data = onnx_props.with_props(model_bytes(base), {METADATA_KEY: meta.to_json()})
    b = Bundle.from_bytes(data)
    assert b.metadata.format_version == 2 and b.metadata.class_names == names
    x = np.random.default_rng(0).normal(0, 1, (3, 1, 20, 16)).astype(np.float32)
    logits, emb = b.run(x)
    assert logits.shape == (3, 5)
    assert np.allclose(logits, head.logits(emb), atol=1e-5)
    # the graph's own logits (3 classes) are still declared, and checked, as the graph's
    assert b.metadata.output_shapes["logits"] == ("N", 3)


def test_head_size_must_match_class_names() -> None:
    base = make_metadata()
    with pytest.raises(BundleCorruptError, match="head maps"):
        _v2(base, replace(_head(k=4), graph_classes=3), ("a", "b", "c", "d", "e"))


def test_version_1_cannot_carry_a_head_or_lineage() -> None:
    base = make_metadata()
    with pytest.raises(BundleCorruptError, match="version 2"):
        replace(base, format_version=1, head=_head().to_dict())
    doc = base.to_dict()
    doc["format_version"] = 1
    doc["provenance"]["lineage"] = {}
    with pytest.raises(BundleCorruptError, match="version 2"):
        BundleMetadata.from_dict(doc)
    doc = base.to_dict()
    doc["format_version"] = 1
    doc["head"] = _head().to_dict()
    with pytest.raises(BundleCorruptError, match="unknown fields"):
        BundleMetadata.from_dict(doc)


def test_a_version_1_fixture_loads_and_keeps_its_version(tmp_path: Path) -> None:
    doc = make_metadata().to_dict()
    doc["format_version"] = 1
    p = tmp_path / "v1.onnx"
    p.write_bytes(model_bytes(metadata_text=json.dumps(doc)))
    b = Bundle.load(p)
    assert b.metadata.format_version == 1 and b.metadata.head_model is None
    assert json.loads(b.metadata.to_json())["format_version"] == 1
    logits, _ = b.run(np.zeros((1, 1, 20, 16), np.float32))
    assert logits.shape == (1, 3)


def test_the_formerly_shipped_version_1_model_still_loads() -> None:
    b = Bundle.load(LEGACY_SHIPPED)
    assert b.metadata.format_version == 1 and b.metadata.head_model is None
    assert b.metadata.report.get("integrity") is not None  # sealed, and the seal checks
    assert b.digest.startswith("156201e0")


def test_the_shipped_model_is_a_sealed_version_2_bundle_without_a_head() -> None:
    b = Bundle.load(default_model_path())
    assert b.metadata.format_version == 2 and b.metadata.head_model is None
    assert b.metadata.report.get("integrity") is not None


def test_memory_round_trip_and_refusals() -> None:
    m = ClassMemory(("a", "b"), np.ones((2, 4), np.float32), np.ones(4, np.float32), (3, 1))
    back = ClassMemory.from_dict(json.loads(json.dumps(m.to_dict())))
    assert back.class_names == m.class_names and np.array_equal(back.mean, m.mean)
    with pytest.raises(ConfigError, match="count"):
        ClassMemory(("a", "b"), m.mean, m.std, (3,))
    meta = replace(make_metadata(), format_version=2, memory=m.to_dict())
    assert BundleMetadata.from_json(meta.to_json()).class_memory is not None


def test_hidden_head_needs_the_graph_output() -> None:
    base = make_metadata()
    head = replace(_head(k=3, d=3), input="hidden", tensor="z")
    meta = _v2(base, head, base.class_names)
    data = onnx_props.with_props(model_bytes(base), {METADATA_KEY: meta.to_json()})
    with pytest.raises(BundleCorruptError, match="does not provide"):
        Bundle.from_bytes(data)
    exposed = onnx_props.with_output(data, "z", 3)
    b = Bundle.from_bytes(exposed)
    logits, _ = b.run(np.zeros((2, 1, 20, 16), np.float32))
    assert logits.shape == (2, 3)


def test_props_rewrite_agrees_with_the_onnx_package() -> None:
    onnx = pytest.importorskip("onnx")
    data = model_bytes()
    new = onnx_props.with_props(data, {METADATA_KEY: "x", "other": "y"})
    proto = onnx.load_from_string(new)
    props = {p.key: p.value for p in proto.metadata_props}
    assert props == {METADATA_KEY: "x", "other": "y"}
    assert onnx_props.read_props(new) == props
    # the graph is untouched, byte for byte
    assert proto.graph.SerializeToString() == onnx.load_from_string(data).graph.SerializeToString()
    assert onnx_props.graph_outputs(new) == ["logits", "embedding"]


@pytest.mark.parametrize("data", [b"\x0a\xff", b"\x07", b"\x08"])
def test_props_refuse_broken_protobuf(data: bytes) -> None:
    with pytest.raises(BundleCorruptError):
        onnx_props.read_props(data)


def test_memory_names_the_features_it_is_of() -> None:
    """A memory's ``tensor``: round-trips; "embedding" is checked against the embedding's
    width; a hidden tensor must be the head's input when there is a head."""
    m = ClassMemory(("a", "b"), np.ones((2, 3), np.float32), np.ones(3, np.float32), (3, 1),
                    tensor="hid")
    back = ClassMemory.from_dict(json.loads(json.dumps(m.to_dict())))
    assert back.tensor == "hid"
    assert ClassMemory.from_dict({k: v for k, v in m.to_dict().items()
                                  if k != "tensor"}).tensor is None
    with pytest.raises(ConfigError, match="tensor"):
        ClassMemory.from_dict({**m.to_dict(), "tensor": 3})
    base = make_metadata()  # embedding_dim 4, no head
    # A hidden-layer memory without a head: its width is the graph's business, accepted here.
    meta = replace(base, format_version=2, memory=m.to_dict())
    assert BundleMetadata.from_json(meta.to_json()).class_memory.tensor == "hid"  # type: ignore[union-attr]
    with pytest.raises(BundleCorruptError, match="dimension 3"):
        replace(base, format_version=2, memory={**m.to_dict(), "tensor": "embedding"})
    head = replace(_head(k=3, d=3), input="hidden", tensor="z")
    with pytest.raises(BundleCorruptError, match="the head reads 'z'"):
        replace(_v2(base, head, base.class_names), memory=m.to_dict())


def _relu_memory(k: int = 6, d: int = 64, t: int = 16, seed: int = 0,
                 encoding: str = "compact") -> ClassMemory:
    """A memory shaped like a hidden ReLU layer's: some dead units, means of a few stds."""
    rng = np.random.default_rng(seed)
    std = rng.uniform(0.05, 2.0, d).astype(np.float32)
    std[: d // 8] = 0.0  # dead units: every window reads 0
    mean = np.maximum(rng.normal(0, 3, (k, d)), 0).astype(np.float32) * std
    level = rng.normal(0, 1, (k, t)).astype(np.float32)
    return ClassMemory(tuple(f"c{i}" for i in range(k)), mean, std, tuple(range(1, k + 1)),
                       level, rng.uniform(0, 1, (k, t)).astype(np.float32), "hid",
                       rng.uniform(0, 0.3, t).astype(np.float32), encoding)


def test_compact_memory_is_within_half_a_step_and_reads_back_as_stored() -> None:
    """The compact encoding: means within MEMORY_STEP / 2 of each dimension's spread (dead
    units exactly 0), std float16, the other arrays within half a step of max|a| / 127;
    read back it keeps its encoding and writes the same document again; it is far smaller
    than the exact one; a bundle carries it."""
    from tactedge.runtime.head import MEMORY_STEP

    m = _relu_memory()
    doc = json.loads(json.dumps(m.to_dict()))
    back = ClassMemory.from_dict(doc)
    assert back.encoding == "compact" and back.tensor == "hid" and back.count == m.count
    np.testing.assert_allclose(back.std, m.std, rtol=1e-3)
    live = m.std > 0
    err = np.abs(back.mean - m.mean)[:, live] / m.std[live]
    assert err.max() <= MEMORY_STEP / 2 * 1.01 and err.max() > 0
    assert (back.mean[:, ~live] == 0).all()
    for a, b in ((back.level, m.level), (back.spread, m.spread),
                 (back.day_spread, m.day_spread)):
        assert a is not None and b is not None
        assert np.abs(a - b).max() <= np.abs(b).max() / 254 * 1.01
    assert back.to_dict() == doc  # idempotent: a recalibration writes it back unchanged
    exact_doc = replace(m, encoding="f32").to_dict()
    exact = json.dumps(exact_doc)
    assert len(json.dumps(doc["mean"])) < 0.2 * len(json.dumps(exact_doc["mean"]))
    assert ClassMemory.from_dict(json.loads(exact)).encoding == "f32"  # version-2 memory
    base = make_metadata()
    meta = BundleMetadata.from_json(replace(base, format_version=2, memory=doc).to_json())
    assert meta.class_memory is not None and meta.class_memory.encoding == "compact"


def test_compact_memory_refuses_what_it_cannot_read() -> None:
    doc = _relu_memory().to_dict()
    mean, level = doc["mean"], doc["level"]
    exact = _relu_memory(encoding="f32").to_dict()
    bad_mean = {
        "steps of": {**mean, "std_steps": 0.5},
        "valid zlib": {**mean, "i8z": base64_of(b"not zlib")},
        "bytes for int8": {**mean, "i8z": base64_of(zlib_of(b"\0" * 10))},
        "does not fit std": {**mean, "shape": [mean["shape"][0], 3]},
        "must be": {**mean, "extra": 1},
    }
    for match, m in bad_mean.items():
        with pytest.raises(ConfigError, match=match):
            ClassMemory.from_dict({**doc, "mean": m})
    with pytest.raises(ConfigError, match="must be"):  # the mean's steps need the std
        ClassMemory.from_dict({**doc, "level": {**mean}})
    with pytest.raises(ConfigError, match="step must be a positive"):
        ClassMemory.from_dict({**doc, "level": {**level, "step": -1.0}})
    big = zlib_of(b"\0" * (10 * len(zlib.decompress(base64.b64decode(level["i8z"])))))
    with pytest.raises(ConfigError, match="bytes for int8"):  # inflated only to its size
        ClassMemory.from_dict({**doc, "level": {**level, "i8z": base64_of(big)}})
    with pytest.raises(ConfigError, match="stored"):  # one memory, one encoding
        ClassMemory.from_dict({**doc, "level": exact["level"]})
    with pytest.raises(ConfigError, match="stored"):
        ClassMemory.from_dict({**exact, "std": doc["std"]})
    with pytest.raises(ConfigError, match="must be"):  # a head stays exact
        Head.from_dict({**_head().to_dict(), "mean": doc["std"]})
    with pytest.raises(ConfigError, match="float16"):
        replace(_relu_memory(), std=np.full(64, 1e6, np.float32)).to_dict()
    with pytest.raises(ConfigError, match="int8 steps"):  # a mean 200 stds out
        far = _relu_memory()
        replace(far, mean=far.mean + 200 * far.std.max()).to_dict()
    with pytest.raises(ConfigError, match="encoding"):
        _relu_memory(encoding="f8")
    with pytest.raises(ConfigError, match="bytes for float16"):
        ClassMemory.from_dict({**doc, "std": {**doc["std"], "shape": [3]}})


def base64_of(raw: bytes) -> str:
    return base64.b64encode(raw).decode("ascii")


def zlib_of(raw: bytes) -> bytes:
    return zlib.compress(raw)


@pytest.mark.parametrize("kind", ["linear", "cosine"])
def test_the_stream_serves_a_head_as_predict_does(kind: str) -> None:
    """One window at a time the stream calls the graph through its binding and computes
    the head in place: the same probabilities as ``predict`` on the same windows."""
    from runtime_bundles import ListSource

    from tactedge.frame import FrameBatch
    from tactedge.preprocess import Windower
    from tactedge.runtime.classifier import Classifier, softmax
    from tactedge.runtime.serving import BoundCall

    base = make_metadata()
    names = ("a", "b", "c", "d", "e")
    head = replace(_head(k=5, kind=kind), graph_classes=base.num_classes)
    data = onnx_props.with_props(model_bytes(base), {METADATA_KEY: _v2(base, head, names)
                                                     .to_json()})
    clf = Classifier(Bundle.from_bytes(data))
    assert BoundCall.of(clf._serving) is not None  # the stream below takes the bound call
    rng = np.random.default_rng(4)
    raw = rng.integers(0, 256, (60, 16), dtype=np.uint8)
    batches = [FrameBatch(seq=np.arange(a, a + 5, dtype=np.int64),
                          t_device=np.arange(a, a + 5, dtype=np.int64) * 1333,
                          t_host=np.zeros(5), taxels=raw[a:a + 5],
                          lost_before=np.zeros(5, np.int64)) for a in range(0, 60, 5)]
    got = list(clf.stream(ListSource(batches)))
    windows = Windower(base.window.length, base.window.stride, 16).push(raw).data
    assert len(got) == len(windows) == 9  # one window a batch once the first is full
    logits, _ = clf.predict(windows)
    want = softmax(logits)
    assert np.allclose(np.stack([p.probabilities for p in got]), want, atol=1e-6)
    assert [p.index for p in got] == list(want.argmax(1))
    # each prediction keeps its own probabilities (the bound buffer is the next window's)
    assert len({id(p.probabilities) for p in got}) == len(got)
