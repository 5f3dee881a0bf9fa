"""RUN_DIR → verified bundle, in named steps: fp32 → int8 → report → seal → write.

The order matters for "nothing lost, nothing half-written": every check runs on
the in-memory bytes, the final bytes are loaded back through the runtime's own
:meth:`Bundle.from_bytes` (the exact check the robot will make,
:func:`tactedge.runtime.sealing.seal_and_verify`), and only then is the file
written (temp file, fsync, ``os.replace``). Any failure raises and leaves whatever
was at ``out`` untouched.
"""

from __future__ import annotations

import json
import logging
import os
import platform
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch

from tactedge._atomic import atomic_write_bytes
from tactedge._version import __version__
from tactedge.errors import ConfigError, ExportError, VerificationError
from tactedge.geometry import SensorGeometry, WindowSpec
from tactedge.runtime.head import MEMORY_ENCODINGS
from tactedge.runtime.metadata import METADATA_KEY, BundleMetadata, plain_json
from tactedge.runtime.onnx_props import read_props, with_props
from tactedge.runtime.saturation import bundle_warnings
from tactedge.runtime.sealing import PRODUCER, seal_and_verify
from tactedge.runtime.sealing import with_metadata as _with_metadata
from tactedge.runtime.sessions import onnxruntime_module

from .fitted import baseline_tracking, class_memory_of, contact_gate
from .integrity import file_sha256
from .onnx_export import (
    MAX_BAND_BLOWUP,
    Form,
    auto_int8_form,
    build_export_module,
    is_tacnet,
    to_onnx_bytes,
)
from .prepare import PreparedRun, prepare_run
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
    # "auto": every form the model has, timed at export; the fastest that meets the
    # agreement bounds (_choose_form)
    int8_form: Form | Literal["auto"] = "auto"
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
class ExportResult:
    path: Path
    metadata: Any  # BundleMetadata
    size_bytes: int

    @property
    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = self.metadata.report
        return out


@dataclass(frozen=True, eq=False)
class _Graph:
    """A graph of one precision, checked: its bytes, its session, its test logits."""

    data: bytes
    session: Any
    logits: F32


def _call(session: Any, x: F32) -> Callable[[], object]:
    return lambda: session.run(None, {"window": x})


def _accuracy(logits: F32, labels: npt.NDArray[np.int64]) -> float:
    return float((logits.argmax(1) == labels).mean())


def with_metadata(model: bytes, key: str, value: str) -> bytes:
    """``model`` with ``metadata_props[key] = value`` (replacing any earlier value) and
    tactedge as its producer."""
    return with_props(model, {key: value}, producer=PRODUCER)


def _provenance(run: PreparedRun, run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Where the bundle came from, in terms that mean the same on every machine: file
    names and content digests, never the paths of the machine that exported it."""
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
                     "onnxruntime": onnxruntime_module().__version__,
                     "python": platform.python_version()},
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
    """Export a prepared run to ``out`` (:func:`export_run` after :func:`prepare_run`)."""
    cfg = run.model.cfg
    geometry = SensorGeometry.from_dict(run.config["geometry"])
    extremes = extreme_inputs(run.normalizer, int(cfg.length), int(cfg.taxels),
                              geometry.adc_max, float(run.normalizer.to_dict()["clip"]))
    verification: dict[str, Any] = {}
    # fp32: the reference every int8 number is compared against.
    say(f"fp32 graph ({options.fp32_form}) and its checks")
    fp32 = _fp32_step(run, options, extremes, verification)
    one = np.ascontiguousarray(run.test_x[:1])
    report: dict[str, Any] = {
        "test_windows": len(run.test_y),
        "accuracy": {"fp32": _accuracy(fp32.logits, run.test_y)},
        "latency_ms": {"batch": 1, "threads": 1},
        "size_bytes": {"fp32": len(fp32.data)},
        "macs": count_macs(fp32.data)["total"],
        "graph_form": {"fp32": options.fp32_form},
    }
    final, timed = fp32, {"fp32": fp32.session}
    if options.precision == "int8":
        final = _int8_step(run, options, extremes, fp32.logits, verification, report, say)
        timed["int8"] = final.session
    times = interleaved_ms([_call(s, one) for s in timed.values()], options.timing_repeats)
    for name, t in zip(timed, times, strict=True):
        report["latency_ms"][name] = summarize_ms(t)
    report["verification"] = verification
    data, meta = _seal_step(run, run_dir, options, final.data, report, geometry, one, say)
    out_path = Path(out)
    atomic_write_bytes(out_path, data)
    log.info("wrote %s (%d bytes)", out_path, len(data))
    return ExportResult(path=out_path, metadata=meta, size_bytes=len(data))


def _fp32_step(run: PreparedRun, options: ExportOptions, extremes: Any,
               verification: dict[str, Any]) -> _Graph:
    """The fp32 graph, checked against torch, the ONNX reference and extreme inputs."""
    cfg = run.model.cfg
    module = build_export_module(run.model, options.fp32_form)
    fp32 = to_onnx_bytes(module, int(cfg.length), int(cfg.taxels))
    verification["fp32_graph"] = check_graph(fp32)
    sess32 = make_session(fp32)
    verification["fp32_vs_torch"] = torch_parity(sess32, run.model, run.test_x, options.parity_tol)
    verification["reference_vs_ort"] = reference_parity(
        fp32, sess32, run.test_x[: options.reference_windows], options.parity_tol)
    verification["fp32_extremes"] = check_finite(sess32, extremes, "fp32")
    logits32, _ = run_session(sess32, run.test_x)
    return _Graph(fp32, sess32, logits32)


# A form other than the rule's (auto_int8_form) is chosen only when its measured time is
# this much lower: a noisy timing on a shared machine must not flip the choice.
FORM_MARGIN = 0.05
# The forms are timed call for call in turn (A B, B A, A B, ...), and compared by the median
# of the paired ratios: load from other processes that comes and goes between chunks of
# calls falls on both forms of a pair alike, where two p50s taken chunk by chunk can
# differ by the load alone.
FORM_TIMING_CHUNK = 1
# The banded taxel-major form does T / kx times the first layer's MACs: beyond this many
# times the rule's own bound it cannot win, and exporting it would cost minutes (16x16).
MAX_CANDIDATE_BLOWUP = 4 * MAX_BAND_BLOWUP


@dataclass(frozen=True, eq=False)
class _Candidate:
    """One int8 graph form, exported and checked against fp32."""

    form: Form
    graph: _Graph
    source: bytes
    agree: dict[str, Any]
    refused: str | None  # why the agreement bounds refuse it; None when it passes


def _int8_candidate(run: PreparedRun, options: ExportOptions, form: Form,
                    logits32: F32) -> _Candidate:
    int8, src = export_int8(run.model, form, run.calib_x, options.quant)
    # As the runtime will run it on this CPU: with kernels that cannot saturate where
    # the fast ones would on this graph (a --target vnni export on a CPU without VNNI).
    exact = bool(bundle_warnings("int8", {"quantization": options.quant.to_dict()}))
    sess8 = make_session(int8, exact_int8=exact)
    logits8, _ = run_session(sess8, run.test_x)
    agree = agreement(logits32, logits8, run.test_y)
    refused = None
    if agree["top1_agreement"] < options.min_agreement:
        refused = (f"int8 ({form}) agrees with fp32 on only {agree['top1_agreement']:.1%} of "
                   f"{agree['windows']} test windows (need >= {options.min_agreement:.1%})")
    elif -agree.get("accuracy_diff_pp", 0.0) > options.max_accuracy_drop_pp:
        refused = (f"int8 ({form}) loses {-agree['accuracy_diff_pp']:.2f} pp of test accuracy "
                   f"(allowed {options.max_accuracy_drop_pp} pp)")
    return _Candidate(form, _Graph(int8, sess8, logits8), src, agree, refused)


def _choose_form(run: PreparedRun, options: ExportOptions, logits32: F32,
                 say: Callable[[str], None]) -> tuple[_Candidate, dict[str, Any]]:
    """The int8 form: ``--form`` as given, else every form this model has, each checked
    against fp32 and timed here (batch 1, one thread, interleaved); the fastest that meets
    the agreement bounds, the rule's form unless another is :data:`FORM_MARGIN` faster."""
    rule = auto_int8_form(run.model)
    if options.int8_form != "auto":
        forms: tuple[Form, ...] = (options.int8_form,)
    else:
        cfg: Any = run.model.cfg
        blowup = int(cfg.taxels) / int(getattr(cfg, "taxel_kernel", 1) or 1)
        forms = (rule,) + tuple(f for f in ("taxel-major", "conv2d") if f != rule
                                and (f == "conv2d" or blowup <= MAX_CANDIDATE_BLOWUP)) \
            if is_tacnet(run.model) else (rule,)
    cands = []
    for form in forms:
        say(f"int8: {form} graph, {options.quant.method} calibration, checks")
        cands.append(_int8_candidate(run, options, form, logits32))
    ok = [c for c in cands if c.refused is None]
    if not ok:
        raise VerificationError("; ".join(str(c.refused) for c in cands)
                                + "; try another --calibration method or --precision fp32")
    one = np.ascontiguousarray(run.test_x[:1])
    times = interleaved_ms([_call(c.graph.session, one) for c in ok], options.timing_repeats,
                           chunk=FORM_TIMING_CHUNK, alternate=True) if len(ok) > 1 else []
    best, timing = pick_fastest(times, FORM_MARGIN)
    chosen = ok[best]
    timed = {c.form: t for c, t in zip(ok, timing, strict=True)}
    choice = {
        "rule": "as given (--form)" if options.int8_form != "auto" else
                f"measured: the fastest passing form, {rule} (the size rule's) unless "
                f"another is {FORM_MARGIN:.0%} faster (median of paired per-call ratios)",
        "chosen": chosen.form,
        "candidates": [{"form": c.form, "top1_agreement": c.agree["top1_agreement"],
                        **timed.get(c.form, {"p50_ms": None, "ratio_to_rule": None,
                                             "faster_share": None}),
                        "refused": c.refused} for c in cands],
    }
    return chosen, choice


def pick_fastest(times: list[npt.NDArray[np.float64]], margin: float
                 ) -> tuple[int, list[dict[str, float | None]]]:
    """Which of several graphs to keep, from their per-call times (ms) taken in turn.

    Each candidate is compared with the first (the default) by the median over calls of
    its time divided by the first's time at the same turn; the lowest median below
    ``1 - margin`` wins, else the first. Per candidate: its p50, that median ratio and
    the share of turns it was faster than the first. No times (one candidate): index 0."""
    if not times:
        return 0, [{"p50_ms": None, "ratio_to_rule": None, "faster_share": None}]
    n = min(len(t) for t in times)
    first = np.asarray(times[0][:n], np.float64)
    stats: list[dict[str, float | None]] = []
    best, best_ratio = 0, 1.0 - margin
    for i, t in enumerate(times):
        ratios = np.asarray(t[:n], np.float64) / np.maximum(first, 1e-9)
        med = float(np.median(ratios))
        stats.append({"p50_ms": round(float(np.percentile(t, 50)), 4),
                      "ratio_to_rule": round(med, 4),
                      "faster_share": round(float(np.mean(ratios < 1.0)), 4)})
        if i > 0 and med < best_ratio:
            best, best_ratio = i, med
    return best, stats


def _int8_step(run: PreparedRun, options: ExportOptions, extremes: Any, logits32: F32,
               verification: dict[str, Any], report: dict[str, Any],
               say: Callable[[str], None]) -> _Graph:
    """The calibrated int8 graph, refused unless it agrees with fp32 on the test set."""
    chosen, report["int8_form_choice"] = _choose_form(run, options, logits32, say)
    form, graph = chosen.form, chosen.graph
    verification["int8_source_vs_torch"] = torch_parity(
        make_session(chosen.source), run.model, run.test_x[:32], options.parity_tol)
    verification["int8_graph"] = check_graph(graph.data)
    verification["int8_extremes"] = check_finite(graph.session, extremes, "int8")
    agree = chosen.agree
    verification["int8_vs_fp32"] = agree
    report["accuracy"]["int8"] = agree.get("accuracy_int8")
    report["top1_agreement"] = agree["top1_agreement"]
    report["accuracy_diff_pp"] = agree.get("accuracy_diff_pp")
    report["size_bytes"]["int8"] = len(graph.data)
    report["graph_form"]["int8"] = form
    used = len(calibration_subset(run.calib_x, options.quant))
    report["quantization"] = {**options.quant.to_dict(), "calibration_windows": used,
                              "calibration_source": run.calib_source}
    return graph


def _seal_step(run: PreparedRun, run_dir: str | os.PathLike[str], options: ExportOptions,
               final: bytes, report: dict[str, Any], geometry: SensorGeometry, one: F32,
               say: Callable[[str], None]) -> tuple[bytes, BundleMetadata]:
    """The metadata (with the gate, baseline and class memory fitted on the training
    split), sealed, loaded back through the runtime and run once."""
    provenance = _provenance(run, run_dir)

    def metadata(integrity: dict[str, Any], memory: dict[str, Any] | None) -> BundleMetadata:
        return BundleMetadata(
            class_names=tuple(run.config["class_names"]),
            geometry=geometry,
            window=WindowSpec.from_dict(run.config["window"]),
            normalization=run.normalizer.to_dict(),
            precision=options.precision,
            embedding_dim=int(run.model.cfg.embedding_dim),
            provenance=provenance,
            report=plain_json({**report, "integrity": integrity}),
            contact=gate,
            baseline=baseline,
            memory=memory,
        )

    say("contact gate from the training split")
    gate = contact_gate(run)
    baseline = baseline_tracking(run, options.baseline, options.no_baseline, gate, geometry)
    memory = None
    if options.memory:
        say("class memory from the training split")
        memory, report["memory"] = class_memory_of(run, final, metadata({}, None),
                                                   options.memory_encoding)
    say("sealing, loading back through the runtime, writing")
    # The robot's own loader must accept exactly these bytes before they reach disk.
    data, loaded = seal_and_verify(
        lambda integrity: _with_metadata(final, metadata(integrity, memory).to_json(), PRODUCER),
        VerificationError, "the exported bundle", one)
    return data, loaded.metadata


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
    props = read_props(bundle)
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
        return _with_metadata(bundle, text, PRODUCER)

    data, _ = seal_and_verify(build, VerificationError, "the updated bundle")
    return data
