"""RUN_DIR → verified bundle: export, quantize, verify, measure, write atomically.

The order matters for "nothing lost, nothing half-written": every check runs on
the in-memory bytes, the final bytes are loaded back through the runtime's own
:meth:`Bundle.from_bytes` (the exact check the robot will make), and only then
is the file written (temp file, fsync, ``os.replace``). Any failure raises and
leaves whatever was at ``out`` untouched.
"""

from __future__ import annotations

import logging
import os
import platform
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError, DatasetError, ExportError, VerificationError
from tactedge.runtime.features import FeatureGraph
from tactedge.runtime.head import MEMORY_ENCODINGS
from tactedge.runtime.memory import class_memory
from tactedge.runtime.metadata import plain_json

from .integrity import check as check_integrity
from .integrity import file_sha256, seal
from .onnx_export import Form, auto_int8_form, build_export_module, to_onnx_bytes
from .quantize import QuantConfig, calibration_subset, export_int8
from .report import count_macs, interleaved_ms, make_session, summarize_ms
from .verify import (
    PARITY_TOL,
    agreement,
    check_finite,
    check_graph,
    extreme_inputs,
    reference_parity,
    run_session,
    torch_parity,
)

__all__ = ["ExportOptions", "ExportResult", "PreparedRun", "export_run", "prepare_run",
           "update_metadata", "with_metadata"]

log = logging.getLogger(__name__)
Precision = Literal["fp32", "int8"]
F32 = npt.NDArray[np.float32]


@dataclass(frozen=True)
class ExportOptions:
    """How to export; defaults are the measured choices of ``docs/export.md``."""

    precision: Precision = "int8"
    quant: QuantConfig = field(default_factory=QuantConfig)
    fp32_form: Form = "conv2d"  # fastest fp32 graph
    int8_form: Form | Literal["auto"] = "auto"  # auto_int8_form: taxel-major on small skins
    parity_tol: float = PARITY_TOL
    reference_windows: int = 2
    min_agreement: float = 0.97  # int8 vs fp32 top-1 on the test set
    max_accuracy_drop_pp: float = 2.0
    timing_repeats: int = 50
    memory: bool = True  # class memory of the training split, for `recalibrate --add`
    # How the memory's arrays are stored (tactedge.runtime.head.MEMORY_ENCODINGS): "f32"
    # exactly; "compact" about 6x smaller, what fits the shipped model's 2 MB budget.
    memory_encoding: str = "f32"
    # Baseline tracking the bundle asks the runtime for (tactedge.runtime.baseline): a
    # partial BaselineTracking dict ({} = the defaults); None: the training run's config
    # "baseline" if it has one. "reference" may be left out where it can be measured:
    # "reference_from" (a dataset whose frames the gate calls no contact), else the
    # synthetic skin's no-contact level of the training recording.
    baseline: dict[str, Any] | None = None
    no_baseline: bool = False  # write no "baseline" key, whatever the run's config says

    def __post_init__(self) -> None:
        if self.precision not in ("fp32", "int8"):
            raise ConfigError(f"precision must be fp32 or int8, got {self.precision!r}")
        if not 0.0 <= self.min_agreement <= 1.0:
            raise ConfigError(f"min_agreement must be within [0, 1], got {self.min_agreement}")
        if self.memory_encoding not in MEMORY_ENCODINGS:
            raise ConfigError(f"memory_encoding must be one of {MEMORY_ENCODINGS}, "
                              f"got {self.memory_encoding!r}")


@dataclass(frozen=True)
class PreparedRun:
    """A run with its test and calibration windows, normalized as the robot does."""

    model: Any  # TacNet in eval mode
    config: dict[str, Any]
    normalizer: Any
    test_x: F32  # [n, 1, L, T]
    test_y: npt.NDArray[np.int64]
    calib_x: F32  # [m, 1, L, T], training split only
    data_path: str  # where the dataset is on this machine (never written into a bundle)
    calib_source: str  # "NAME:train" | "NAME:labelled": file names, nothing machine-specific
    train_x: F32 | None = None  # [n, L, T], the whole labelled training split (class memory)
    train_y: npt.NDArray[np.int64] | None = None


@dataclass(frozen=True)
class ExportResult:
    path: Path
    metadata: Any  # BundleMetadata
    size_bytes: int

    @property
    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = self.metadata.report
        return out


def _dataset_path(config: dict[str, Any], override: str | os.PathLike[str] | None) -> Path:
    if override is not None:
        return Path(override)
    data = config.get("data") or {}
    path = data.get("path") if isinstance(data, dict) else None
    if not path:
        raise ExportError("the run does not name its dataset; pass --data PATH")
    return Path(path)


def prepare_run(
    run_dir: str | os.PathLike[str],
    data: str | os.PathLike[str] | None = None,
    calib: str | os.PathLike[str] | None = None,
    max_calib: int = 512,
) -> PreparedRun:
    """Load a run, its test split and calibration windows from its training split.

    ``data`` overrides the dataset path recorded in the run. ``calib`` names a
    different dataset to calibrate on (all of its labelled samples are used; it must
    not be the run's test data); by default calibration uses the run's training split.
    """
    from tactedge.data import load_dataset
    from tactedge.data.prepare import check_matches, normalize, supervised_labels
    from tactedge.preprocess import Normalizer
    from tactedge.train.run import load_run

    model, config, splits = load_run(run_dir)
    path = _dataset_path(config, data)
    if not path.exists():
        raise DatasetError(f"the run's dataset {path} is not there; pass --data PATH")
    ds = load_dataset(path)
    check_matches(ds, config)
    labels, _ = supervised_labels(ds)
    splits.check_fits(len(ds))
    normalizer = Normalizer.from_dict(config["normalization"])
    test = np.asarray(splits.test, dtype=np.int64)
    test = test[labels[test] >= 0]
    if test.size == 0:
        raise DatasetError("the run's test split is empty")
    test_x = normalize(normalizer, ds, test)[:, None]
    calib_source = f"{path.name}:train"
    if calib is not None and Path(calib).resolve() != path.resolve():
        cds = load_dataset(calib)
        check_matches(cds, config)
        clabels, _ = supervised_labels(cds)
        cidx = np.flatnonzero(clabels >= 0).astype(np.int64)
        calib_source = f"{Path(calib).name}:labelled"
    else:
        cds, cidx = ds, np.asarray(splits.train, dtype=np.int64)
        cidx = cidx[labels[cidx] >= 0]
    if cidx.size == 0:
        raise DatasetError("no calibration windows: the training split is empty")
    if cidx.size > max_calib:  # evenly spaced so every class is seen
        cidx = cidx[np.linspace(0, cidx.size - 1, max_calib).round().astype(np.int64)]
    calib_x = normalize(normalizer, cds, cidx)[:, None]
    train = np.asarray(splits.train, dtype=np.int64)
    train = train[labels[train] >= 0]
    return PreparedRun(
        model=model, config=config, normalizer=normalizer, test_x=test_x,
        test_y=labels[test], calib_x=calib_x, data_path=str(path), calib_source=calib_source,
        train_x=normalize(normalizer, ds, train) if train.size else None, train_y=labels[train],
    )


def _fp32(run: PreparedRun, form: Form) -> tuple[bytes, Any]:
    cfg = run.model.cfg
    module = build_export_module(run.model, form)
    return to_onnx_bytes(module, int(cfg.length), int(cfg.taxels)), module


def _call(session: Any, x: F32) -> Callable[[], object]:
    return lambda: session.run(None, {"window": x})


def _accuracy(logits: F32, labels: npt.NDArray[np.int64]) -> float:
    return float((logits.argmax(1) == labels).mean())


def with_metadata(model: bytes, key: str, value: str) -> bytes:
    """``model`` with ``metadata_props[key] = value`` (replacing any earlier value)."""
    import onnx

    proto = onnx.load_from_string(model)
    keep = [p for p in proto.metadata_props if p.key != key]
    del proto.metadata_props[:]
    proto.metadata_props.extend(keep)
    entry = proto.metadata_props.add()
    entry.key, entry.value = key, value
    proto.producer_name = "tactedge"
    data: bytes = proto.SerializeToString()
    return data


def _provenance(run: PreparedRun, run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Where the bundle came from, in terms that mean the same on every machine: file
    names and content digests, never the paths of the machine that exported it."""
    import onnxruntime
    import torch

    from tactedge._version import __version__

    cfg = run.config
    split = cfg.get("split") or {}
    return {
        "dataset": Path(run.data_path).name,
        "dataset_sha256": file_sha256(run.data_path),
        "method": cfg.get("method", "supervised"),
        "split": split.get("name") if isinstance(split, dict) else split,
        "split_seed": split.get("seed") if isinstance(split, dict) else None,
        "seed": cfg.get("seed"),
        "code_version": cfg.get("code_version"),
        "run_dir": Path(run_dir).resolve().name,
        "calibration": run.calib_source,
        "exporter": {"tactedge": __version__, "torch": torch.__version__,
                     "onnxruntime": onnxruntime.__version__, "python": platform.python_version()},
    }


def export_run(
    run_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    options: ExportOptions = ExportOptions(),
    data: str | os.PathLike[str] | None = None,
    calib: str | os.PathLike[str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> ExportResult:
    """Export ``run_dir`` to the bundle ``out``; raises (and writes nothing) on any failure.

    ``progress(stage)`` is called as each stage starts (the CLI prints it to stderr).
    """
    say = progress or (lambda _: None)
    say("loading the run and its test / calibration windows")
    run = prepare_run(run_dir, data=data, calib=calib, max_calib=options.quant.max_windows)
    return export_prepared(run, run_dir, out, options, say)


def export_prepared(
    run: PreparedRun, run_dir: str | os.PathLike[str], out: str | os.PathLike[str],
    options: ExportOptions, say: Callable[[str], None] = lambda _: None,
) -> ExportResult:
    from tactedge._atomic import atomic_write_bytes
    from tactedge.geometry import SensorGeometry, WindowSpec
    from tactedge.runtime.bundle import Bundle
    from tactedge.runtime.metadata import METADATA_KEY, BundleMetadata

    cfg = run.model.cfg
    geometry = SensorGeometry.from_dict(run.config["geometry"])
    norm = run.normalizer.to_dict()
    extremes = extreme_inputs(run.normalizer, int(cfg.length), int(cfg.taxels),
                              geometry.adc_max, float(norm["clip"]))
    verification: dict[str, Any] = {}

    # fp32: the reference every int8 number is compared against.
    say(f"fp32 graph ({options.fp32_form}) and its checks")
    fp32, _ = _fp32(run, options.fp32_form)
    verification["fp32_graph"] = check_graph(fp32)
    sess32 = make_session(fp32)
    verification["fp32_vs_torch"] = torch_parity(sess32, run.model, run.test_x, options.parity_tol)
    verification["reference_vs_ort"] = reference_parity(
        fp32, sess32, run.test_x[: options.reference_windows], options.parity_tol)
    verification["fp32_extremes"] = check_finite(sess32, extremes, "fp32")
    logits32, _ = run_session(sess32, run.test_x)
    one = np.ascontiguousarray(run.test_x[:1])
    report: dict[str, Any] = {
        "test_windows": len(run.test_y),
        "accuracy": {"fp32": _accuracy(logits32, run.test_y)},
        "latency_ms": {"batch": 1, "threads": 1},
        "size_bytes": {"fp32": len(fp32)},
        "macs": count_macs(fp32)["total"],
        "graph_form": {"fp32": options.fp32_form},
    }
    final = fp32
    if options.precision == "int8":
        form = auto_int8_form(run.model) if options.int8_form == "auto" else options.int8_form
        say(f"int8: {form} graph, {options.quant.method} calibration, checks")
        int8, src = export_int8(run.model, form, run.calib_x, options.quant)
        verification["int8_source_vs_torch"] = torch_parity(
            make_session(src), run.model, run.test_x[:32], options.parity_tol)
        verification["int8_graph"] = check_graph(int8)
        # As the runtime will run it on this CPU: with kernels that cannot saturate where
        # the fast ones would on this graph (a --target vnni export on a CPU without VNNI).
        from tactedge.runtime.saturation import bundle_warnings

        exact = bool(bundle_warnings("int8", {"quantization": options.quant.to_dict()}))
        sess8 = make_session(int8, exact_int8=exact)
        verification["int8_extremes"] = check_finite(sess8, extremes, "int8")
        logits8, _ = run_session(sess8, run.test_x)
        agree = agreement(logits32, logits8, run.test_y)
        verification["int8_vs_fp32"] = agree
        if agree["top1_agreement"] < options.min_agreement:
            raise VerificationError(
                f"int8 agrees with fp32 on only {agree['top1_agreement']:.1%} of "
                f"{agree['windows']} test windows (need >= {options.min_agreement:.1%}); "
                "try another --calibration method or --precision fp32")
        if -agree.get("accuracy_diff_pp", 0.0) > options.max_accuracy_drop_pp:
            raise VerificationError(
                f"int8 loses {-agree['accuracy_diff_pp']:.2f} pp of test accuracy "
                f"(allowed {options.max_accuracy_drop_pp} pp)")
        report["accuracy"]["int8"] = agree.get("accuracy_int8")
        report["top1_agreement"] = agree["top1_agreement"]
        report["accuracy_diff_pp"] = agree.get("accuracy_diff_pp")
        report["size_bytes"]["int8"] = len(int8)
        report["graph_form"]["int8"] = form
        used = len(calibration_subset(run.calib_x, options.quant))
        report["quantization"] = {**options.quant.to_dict(), "calibration_windows": used,
                                  "calibration_source": run.calib_source}
        final = int8
    timed = {"fp32": sess32} if options.precision == "fp32" else {"fp32": sess32, "int8": sess8}
    times = interleaved_ms([_call(s, one) for s in timed.values()], options.timing_repeats)
    for name, t in zip(timed, times, strict=True):
        report["latency_ms"][name] = summarize_ms(t)
    report["verification"] = verification

    provenance = _provenance(run, run_dir)

    def metadata(integrity: dict[str, Any], memory: dict[str, Any] | None) -> BundleMetadata:
        return BundleMetadata(
            class_names=tuple(run.config["class_names"]),
            geometry=geometry,
            window=WindowSpec.from_dict(run.config["window"]),
            normalization=norm,
            precision=options.precision,
            embedding_dim=int(cfg.embedding_dim),
            provenance=provenance,
            report=plain_json({**report, "integrity": integrity}),
            contact=gate,
            baseline=baseline,
            memory=memory,
        )

    def build(integrity: dict[str, Any]) -> bytes:
        return with_metadata(final, METADATA_KEY, metadata(integrity, memory).to_json())

    say("contact gate from the training split")
    gate = _contact_gate(run)
    baseline = _baseline(run, options, gate, geometry)
    memory = None
    if options.memory:
        say("class memory from the training split")
        memory, report["memory"] = _class_memory(run, final, metadata({}, None),
                                                 options.memory_encoding)
    say("sealing, loading back through the runtime, writing")
    data, _ = seal(build)
    # The robot's own loader must accept exactly these bytes before they reach disk.
    try:
        loaded = Bundle.from_bytes(data)
    except Exception as exc:
        raise VerificationError(f"the runtime refuses the exported bundle: {exc}") from exc
    meta = loaded.metadata
    if not check_integrity(data, meta.report.get("integrity")):
        raise VerificationError("the sealed bundle fails its own integrity check")
    logits_back, _ = loaded.run(one)
    if not np.isfinite(logits_back).all():
        raise VerificationError("the written bundle gives non-finite logits")
    out_path = Path(out)
    atomic_write_bytes(out_path, data)
    log.info("wrote %s (%d bytes)", out_path, len(data))
    return ExportResult(path=out_path, metadata=meta, size_bytes=len(data))


def _class_memory(run: PreparedRun, graph: bytes, meta: Any, encoding: str = "f32"
                  ) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """The bundle's class memory (``docs/recalibration.md``): per class of the run, the
    mean of the trained head's hidden layer (the features ``tactedge recalibrate`` fits
    on by default) over the whole training split under the final graph, their pooled
    within-class spread, and each class's normalized level and texture spread per taxel.
    ``(memory, what the report says of it)``; no memory when a class has no training
    window (said in the report)."""
    names = tuple(run.config["class_names"])
    if run.train_x is None or run.train_y is None:
        return None, {"written": False, "why": "no labelled training windows"}
    counts = np.bincount(run.train_y, minlength=len(names))
    if (counts == 0).any():
        lacking = [names[c] for c in np.flatnonzero(counts == 0)]
        log.warning("no class memory: no training window of %s", lacking[:3])
        return None, {"written": False, "why": f"no training window of {lacking[:3]}"}
    features = FeatureGraph.of(graph, meta, "hidden")
    memory = replace(class_memory(features(run.train_x), run.train_y, names, run.train_x,
                                  features.tensor), encoding=encoding)
    return memory.to_dict(), {"written": True, "windows": int(run.train_y.size),
                              "features": features.features, "tensor": features.tensor,
                              "dim": features.dim, "encoding": encoding}


def _contact_gate(run: PreparedRun) -> dict[str, Any] | None:
    """The runtime's contact gate (``tactedge.runtime.contact``) fitted on training windows.

    ``run.calib_x`` holds the run's training split (evenly spaced, normalized as on the
    robot) unless ``--calib`` named another dataset; then the gate is left out rather
    than fitted on data the model was not trained on. None too for z-score
    normalization, which removes the signal level the gate reads.
    """
    from tactedge.runtime.contact import ContactGate

    if run.calib_source != f"{Path(run.data_path).name}:train":
        log.warning("no contact gate: calibration data is not the run's training split")
        return None
    if run.normalizer.mode != "fixed":
        log.warning("no contact gate: it needs fixed-mode normalization")
        return None
    gate = ContactGate.fit_windows(run.calib_x[:, 0], source=run.calib_source)
    return plain_json(gate.to_dict())  # type: ignore[no-any-return]


def _baseline(run: PreparedRun, options: ExportOptions, gate: dict[str, Any] | None,
              geometry: Any) -> dict[str, Any] | None:
    """The bundle's ``"baseline"`` key (:class:`~tactedge.runtime.baseline.BaselineTracking`)
    from ``options.baseline`` or the run's config, with its reference measured where the
    spec leaves it out; None when neither asks for tracking."""
    from tactedge.runtime.baseline import BaselineTracking

    spec = options.baseline if options.baseline is not None else run.config.get("baseline")
    if options.no_baseline or spec is None:
        return None
    if not isinstance(spec, dict):
        raise ExportError(f"baseline must be an object of tracking parameters, got {spec!r}")
    if gate is None:
        raise ExportError("baseline tracking needs the contact gate (it moves only while the "
                          "gate says no contact), and this export has none")
    spec = {"mode": "track", **spec}
    source = spec.pop("reference_from", None)
    if "reference" not in spec:
        level, fit = _no_contact_level(run, geometry, gate, source)
        spec["reference"] = [round(float(v), 3) for v in level]
        spec["fit"] = {**fit, **spec.get("fit", {})}
    try:
        tracking = BaselineTracking.from_dict(spec)
        tracking.check(geometry.taxels, geometry.rate_hz, geometry.adc_max)
    except ConfigError as exc:
        raise ExportError(f"baseline: {exc}") from exc
    return plain_json(tracking.to_dict())  # type: ignore[no-any-return]


def _no_contact_level(run: PreparedRun, geometry: Any, gate: dict[str, Any], source: Any
                      ) -> tuple[npt.NDArray[np.float64], dict[str, Any]]:
    """Per-taxel no-contact level (raw units) and how it was measured: the median of the
    frames of ``source`` (a dataset) that the gate calls no contact, or, with no source,
    the synthetic skin's level over the training recording (its generator's draws)."""
    from tactedge.data import load_dataset
    from tactedge.data.synth import no_contact_level

    if source is not None:
        ds = load_dataset(source)
        frames = np.asarray(ds.samples).reshape(-1, geometry.taxels)
        x = np.asarray(run.normalizer(frames[:, None, :]))[:, 0]  # [n, T] normalized
        idle = frames[x.mean(axis=-1, dtype=np.float32) <= float(gate["frame_threshold"])]
        if idle.shape[0] < geometry.rate_hz:
            raise ExportError(
                f"baseline reference: {Path(str(source)).name} has {idle.shape[0]} frames "
                f"without contact; at least one second ({geometry.rate_hz:g}) is needed")
        level = np.median(idle.astype(np.float64), axis=0)
        return level, {"source": Path(str(source)).name, "frames": int(idle.shape[0]),
                       "statistic": "median of the frames the gate calls no contact"}
    meta = load_dataset(run.data_path).meta  # memory-mapped: the header is what is read
    if meta.get("generator") != "tactedge.data.synth":
        raise ExportError(
            "baseline tracking needs the skin's no-contact level the model was trained at: "
            "give a reference (baseline.reference) or a recording with frames out of "
            "contact (baseline.reference_from / --baseline-reference)")
    level = no_contact_level(
        materials=int(meta["materials"]), per_class=int(meta["per_class"]),
        seed=int(meta["seed"]), geometry=geometry, length=int(meta["length"]),
        corpus=meta.get("corpus", "labelled"), skin=int(meta.get("skin", 0)))
    return level, {"source": f"{Path(run.data_path).name}: the synthetic skin's no-contact "
                             "level over the recording's days"}


def update_metadata(
    bundle: bytes,
    provenance: dict[str, Any] | None = None,
    report: dict[str, Any] | None = None,
    *,
    memory: dict[str, Any] | None = None,
    baseline: dict[str, Any] | None = None,
) -> bytes:
    """``bundle`` with ``provenance`` / ``report`` entries merged into its metadata,
    validated, re-sealed (a fresh integrity digest) and checked by the runtime loader;
    ``memory`` (``ClassMemory.to_dict()``) and ``baseline`` (``BaselineTracking.to_dict()``)
    replace the bundle's own where given (a memory needs format version 2).

    The one way to amend a bundle after export: editing ``metadata_props`` by hand
    would leave a digest that no longer matches the file.
    """
    import json

    import onnx

    from tactedge.runtime.bundle import Bundle
    from tactedge.runtime.metadata import METADATA_KEY, BundleMetadata

    proto = onnx.load_from_string(bundle)
    props = {p.key: p.value for p in proto.metadata_props}
    if METADATA_KEY not in props:
        raise ExportError("not a tactedge bundle: no metadata to update")
    doc = json.loads(props[METADATA_KEY])
    doc["provenance"].update(provenance or {})
    doc["report"].update(report or {})
    if memory is not None:
        if doc.get("format_version") != 2:
            raise ExportError("a class memory needs a version 2 bundle")
        doc["memory"] = memory
    if baseline is not None:
        doc["baseline"] = baseline

    def build(integrity: dict[str, Any]) -> bytes:
        doc["report"]["integrity"] = integrity
        text = BundleMetadata.from_dict(doc).to_json()
        return with_metadata(bundle, METADATA_KEY, text)

    data, _ = seal(build)
    loaded = Bundle.from_bytes(data)
    if not check_integrity(data, loaded.metadata.report.get("integrity")):
        raise VerificationError("the updated bundle fails its own integrity check")
    return data
