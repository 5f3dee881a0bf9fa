"""``tactedge bench BUNDLE [--baseline RUN_DIR] [--data PATH] [--json] [--plot out.png]``.

Error against run time, side by side in one run on the same test windows: every
variant's test accuracy, top-1 agreement with ORT fp32, latency p50/p99 at batch 1
with 1 and 2 intra-op threads, throughput at batch 32, and size.

Without ``--baseline`` only the bundle itself is measured (numpy + onnxruntime;
no torch). With ``--baseline RUN_DIR`` the run is re-exported in memory and the
variants are: torch eager fp32, ORT fp32 in both graph forms, int8 in the
``conv2d`` form (QDQ and QOperator), int8 in the ``taxel-major`` form with each
calibration method and with the first-layer remedies (input split, GPTQ rounding)
one at a time, and the bundle. Timings are interleaved round-robin across
variants so that load from other processes falls on all of them alike.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from tactedge._atomic import atomic_file
from tactedge.data import load_dataset
from tactedge.data.prepare import normalize, supervised_labels
from tactedge.data.splits import make_splits
from tactedge.errors import BenchmarkError, ConfigError, DatasetError, require
from tactedge.export.quantize import CALIBRATION_METHODS, QuantConfig, export_int8
from tactedge.export.report import count_macs, interleaved_ms, make_session, peak_limits
from tactedge.machine.peak import measure_peak
from tactedge.preprocess import Normalizer
from tactedge.runtime.bundle import Bundle
from tactedge.runtime.integrity import file_sha256
from tactedge.runtime.saturation import bundle_warnings

if TYPE_CHECKING:
    from tactedge.machine.peak import MeasuredPeak

__all__ = ["Variant", "check_floors", "measure", "run"]

F32 = npt.NDArray[np.float32]
THREADS = (1, 2)
THROUGHPUT_BATCH = 32
_CHUNK = 10  # calls per variant per round-robin turn


@dataclass
class Variant:
    """One way to run the model: ``make(threads)`` returns a ``run(x) -> logits`` callable."""

    name: str
    precision: str
    make: Callable[[int], Callable[[F32], F32]]
    size_bytes: int
    note: str = ""
    model: bytes | None = None  # the ONNX bytes, for ORT variants
    results: dict[str, Any] = field(default_factory=dict)


def _ort_variant(name: str, precision: str, model: bytes, note: str = "",
                 exact_int8: bool = False) -> Variant:
    """``exact_int8``: as the runtime would run it on this CPU
    (:mod:`tactedge.runtime.saturation`)."""

    def make(threads: int) -> Callable[[F32], F32]:
        sess = make_session(model, threads, exact_int8)

        def call(x: F32) -> F32:
            out: F32 = sess.run(["logits"], {"window": x})[0]
            return out

        return call

    return Variant(name, precision, make, len(model), note, model)


def _torch_variant(model: Any) -> Variant:
    import torch

    size = sum(t.numel() * t.element_size() for t in model.state_dict().values())

    def make(threads: int) -> Callable[[F32], F32]:
        # Set here, not per call: variants are interleaved at one thread count at a time.
        torch.set_num_threads(threads)

        def call(x: F32) -> F32:
            with torch.inference_mode():
                out: F32 = model(torch.from_numpy(x))[0].numpy()
            return out

        return call

    return Variant("torch eager fp32", "fp32", make, size, "the training graph, BN unfolded")


def _predict(fn: Callable[[F32], F32], x: F32, batch: int = THROUGHPUT_BATCH) -> F32:
    return np.concatenate([fn(np.ascontiguousarray(x[i : i + batch]))
                           for i in range(0, len(x), batch)])


def _bind(fn: Callable[[F32], F32], x: F32) -> Callable[[], object]:
    return lambda: fn(x)


def measure(variants: list[Variant], test_x: F32, test_y: npt.NDArray[np.int64] | None,
            repeats: int = 200, batch_repeats: int = 20) -> None:
    """Fill each variant's ``results``: accuracy, agreement, latency, throughput."""
    if len(test_x) == 0:
        raise DatasetError("no test windows to measure on")
    one = np.ascontiguousarray(test_x[:1])
    big = np.ascontiguousarray(np.resize(test_x, (THROUGHPUT_BATCH, *test_x.shape[1:])))
    ref: F32 | None = None
    for v in variants:
        fn = v.make(1)
        logits = _predict(fn, test_x)
        top1 = logits.argmax(1)
        if test_y is not None:
            v.results["accuracy"] = float((top1 == test_y).mean())
        if ref is None and v.precision == "fp32" and not v.name.startswith("torch"):
            ref = top1
        v.results["_top1"] = top1
        v.results["finite"] = bool(np.isfinite(logits).all())
    for v in variants:
        top1 = v.results.pop("_top1")
        if ref is not None:
            v.results["agreement_vs_ort_fp32"] = float((top1 == ref).mean())
    for threads in THREADS:
        fns = [v.make(threads) for v in variants]
        lat = interleaved_ms([_bind(f, one) for f in fns], repeats, chunk=_CHUNK)
        for v, t in zip(variants, lat, strict=True):
            v.results.setdefault("latency_ms", {})[f"{threads}t"] = {
                "p50": round(float(np.percentile(t, 50)), 4),
                "p99": round(float(np.percentile(t, 99)), 4),
            }
    fns = [v.make(max(THREADS)) for v in variants]
    thr = interleaved_ms([_bind(f, big) for f in fns], batch_repeats, chunk=_CHUNK)
    for v, t in zip(variants, thr, strict=True):
        v.results["throughput_wps"] = round(THROUGHPUT_BATCH / (float(np.median(t)) / 1e3), 1)
        v.results["throughput_threads"] = max(THREADS)
    for v in variants:
        v.results["size_bytes"] = v.size_bytes


def _provenance_dataset(bundle_path: Path, prov: dict[str, Any]) -> Path:
    """The dataset a bundle's provenance names (a file name and its SHA-256), looked up
    beside the bundle, then in the working directory; refused when its digest differs."""

    name = prov.get("dataset")
    if not isinstance(name, str) or not name:
        raise DatasetError("no test data: the bundle's provenance names no dataset; "
                           "pass --data PATH")
    want = prov.get("dataset_sha256")
    if any(c.isspace() for c in name) or ":" in name:
        # a description of the data (the shipped model says how to make it), not a path
        digest = f" (SHA-256 {want[:12]}…)" if isinstance(want, str) else ""
        raise DatasetError(f"no test data: the bundle was made from {name}{digest}; "
                           "make that file and pass --data PATH")
    tried = [bundle_path.parent / name, Path(name)]
    path = next((p for p in tried if p.is_file()), None)
    if path is None:
        where = " or ".join(str(p) for p in dict.fromkeys(tried))
        raise DatasetError(f"no test data: {name} is not at {where}; pass --data PATH")
    if isinstance(want, str) and file_sha256(path) != want:
        raise DatasetError(f"{path} is not the dataset the bundle was made from "
                           "(its SHA-256 differs); pass --data PATH")
    return path


def _test_windows_from_bundle(bundle: Any, bundle_path: Path,
                              data: str | None) -> tuple[F32, npt.NDArray[np.int64]]:
    """The bundle's test split, rebuilt from its provenance (dataset, split, seed)."""

    meta = bundle.metadata
    prov = meta.provenance
    path = Path(data) if data else _provenance_dataset(bundle_path, prov)
    ds = load_dataset(path)
    if tuple(ds.class_names) != tuple(meta.class_names):
        raise DatasetError(f"{path}: its classes differ from the bundle's")
    if ds.samples.shape[1] != meta.window.length or ds.geometry.taxels != meta.geometry.taxels:
        raise DatasetError(f"{path}: its windows do not fit the bundle's input")
    labels, _ = supervised_labels(ds)
    split = str(prov.get("split") or "full")
    seed = int(prov.get("seed") or 0)
    test = make_splits(labels, split, seed, n_classes=len(meta.class_names)).test
    test = test[labels[test] >= 0]
    norm = Normalizer.from_dict(meta.normalization)
    return normalize(norm, ds, test)[:, None], labels[test]


def _baseline_variants(run_dir: str, data: str | None, bundle_bytes: bytes, bundle_name: str,
                       bundle_exact: bool = False,
                       ) -> tuple[list[Variant], F32, npt.NDArray[np.int64]]:
    # torch (the train extra): only a bench given a run directory needs it
    from tactedge.export.onnx_export import build_export_module, to_onnx_bytes
    from tactedge.export.pipeline import prepare_run

    prep = prepare_run(run_dir, data=data)
    cfg = prep.model.cfg
    length, taxels = int(cfg.length), int(cfg.taxels)
    fp32 = {form: to_onnx_bytes(build_export_module(prep.model, form), length, taxels)
            for form in ("conv2d", "taxel-major")}
    variants = [
        _ort_variant("ORT fp32 conv2d", "fp32", fp32["conv2d"], "the fp32 export"),
        _torch_variant(prep.model),
        _ort_variant("ORT fp32 taxel-major", "fp32", fp32["taxel-major"]),
    ]
    split = "12-bit input split"
    alternatives = [
        ("ORT int8 conv2d QDQ", "conv2d", QuantConfig(), "TacNet-II form, QDQ per-channel"),
        ("ORT int8 conv2d QOperator", "conv2d", QuantConfig(quant_format="qoperator"), ""),
        ("ORT int8 taxel-major QOperator", "taxel-major",
         QuantConfig(quant_format="qoperator"), split),
        ("ORT int8 taxel-major 8-bit input, nearest", "taxel-major",
         QuantConfig(split_input=False, rounding="nearest"), "plain QDQ first layer"),
        ("ORT int8 taxel-major 8-bit input, GPTQ", "taxel-major",
         QuantConfig(split_input=False), "first layer GPTQ only"),
        ("ORT int8 taxel-major split, nearest", "taxel-major",
         QuantConfig(rounding="nearest"), f"{split} only"),
        ("ORT int8 taxel-major --target vnni", "taxel-major",
         QuantConfig(portable=False, input_bits=8, residual_gain=16), "saturates without VNNI"),
        ("ORT int8 taxel-major reduce_range", "taxel-major", QuantConfig(reduce_range=True), ""),
        ("ORT int8 taxel-major per-tensor", "taxel-major", QuantConfig(per_channel=False), ""),
    ]
    alternatives += [(f"ORT int8 taxel-major {m}", "taxel-major", QuantConfig(method=m), "")
                     for m in CALIBRATION_METHODS if m != QuantConfig().method]

    for name, form, qc, note in alternatives:
        int8, _ = export_int8(prep.model, form, prep.calib_x, qc)
        exact = bool(bundle_warnings("int8", {"quantization": qc.to_dict()}))
        note = note or f"calibration {qc.method}"
        if exact:
            note = f"{note}; run without saturating kernels here"
        variants.append(_ort_variant(name, "int8", int8, note, exact_int8=exact))
    variants.append(_ort_variant(f"bundle ({bundle_name})", "bundle", bundle_bytes,
                                 exact_int8=bundle_exact))
    return variants, prep.test_x, prep.test_y


def _limits(model: bytes, peak: MeasuredPeak | None) -> dict[str, Any]:
    try:
        macs = count_macs(model)
    except ImportError:
        return {"note": "MAC count needs the onnx package: pip install 'tactedge[train]'"}
    if peak is None:
        return {"macs": macs, "note": "no measured peak: tactedge._peak is not built"}
    return {"macs": macs, "peak": peak.to_dict(), "floor_ms": peak_limits(macs["total"], peak)}


def _measured_peak() -> MeasuredPeak | None:
    try:
        return measure_peak()
    except BenchmarkError as exc:
        print(f"warning: {exc}; no latency floors", file=sys.stderr)
        return None


def check_floors(variants: list[Variant], peak: MeasuredPeak, bundle_precision: str,
                 ) -> list[dict[str, Any]]:
    """Each variant's latency floor from its own graph's MACs (torch eager: those of the
    fp32 conv2d graph, the same network) at the measured peak
    (:meth:`MeasuredPeak.floor_ms`), per thread count, and its p50 against it. Returns
    the variants that came out faster than their floor: each one means the floor is
    wrong (a peak measured low, or MACs miscounted)."""

    def total(model: bytes) -> int | None:
        try:
            return int(count_macs(model)["total"])
        except ConfigError:  # a form whose shapes ONNX cannot infer (QOperator's QGemm)
            return None

    ref = next((v for v in variants if v.model is not None and v.precision == "fp32"), None)
    ref_macs = total(ref.model) if ref is not None and ref.model else None
    below: list[dict[str, Any]] = []
    for v in variants:
        macs = total(v.model) if v.model is not None else ref_macs
        if macs is None:
            v.results["floor_note"] = "no MAC count: ONNX shape inference left a node unshaped"
            continue
        prec = bundle_precision if v.precision == "bundle" else v.precision
        v.results["macs"] = macs
        floors, ratios = {}, {}
        for threads in THREADS:
            key = f"{threads}t"
            floor = peak.floor_ms(macs, prec, threads)
            p50 = float(v.results["latency_ms"][key]["p50"])
            floors[key], ratios[key] = round(floor, 4), round(p50 / floor, 2)
            if p50 < floor:
                below.append({"variant": v.name, "threads": threads, "p50_ms": p50,
                              "floor_ms": round(floor, 4)})
        v.results["floor_ms"], v.results["vs_floor"] = floors, ratios
    return below


def _plot(variants: list[Variant], path: Path) -> None:

    require("matplotlib", "plot", "the accuracy-latency plot")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 5))
    for v in variants:
        acc = v.results.get("accuracy")
        if acc is None:
            continue
        lat = v.results["latency_ms"]["1t"]["p50"]
        marker = {"fp32": "o", "int8": "s"}.get(v.precision, "*")
        ax.scatter(lat, 100 * acc, marker=marker, s=160 if marker == "*" else 60, label=v.name,
                   alpha=0.85)
    # Points crowd at similar latencies: a legend reads better than labels on the points.
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.set_xscale("log")
    ax.set_xlabel("latency p50, batch 1, 1 thread (ms, log)")
    ax.set_ylabel("test accuracy (%)")
    ax.set_title("tactedge: error against run time")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    try:
        with atomic_file(path, "wb") as f:
            fig.savefig(f, format="png", dpi=120)
    finally:
        plt.close(fig)


def _ratio(variants: list[Variant], a: str, b: str) -> float | None:
    va = next((v for v in variants if v.name.startswith(a)), None)
    vb = next((v for v in variants if v.name.startswith(b)), None)
    if va is None or vb is None:
        return None
    slow = float(vb.results["latency_ms"]["1t"]["p50"])
    fast = float(va.results["latency_ms"]["1t"]["p50"])
    return round(slow / fast, 2)


def run(args: argparse.Namespace) -> int:
    path = Path(args.target)
    bundle = Bundle.load(path)
    data = path.read_bytes()
    repeats = args.repeats if args.repeats is not None else 200
    if repeats < 1:
        raise ConfigError(f"--repeats must be >= 1, got {repeats}")
    if args.baseline:
        variants, test_x, test_y = _baseline_variants(args.baseline, args.data, data, path.name,
                                                      bundle_exact=bool(bundle.warnings))
    else:
        test_x, test_y = _test_windows_from_bundle(bundle, path, args.data)
        variants = [_ort_variant(f"bundle ({path.name})", bundle.metadata.precision, data,
                                 exact_int8=bool(bundle.warnings))]
    measure(variants, test_x, test_y, repeats=repeats, batch_repeats=max(5, repeats // 10))
    fp32 = next((v for v in variants if v.name == "ORT fp32 conv2d"), None)
    peak = _measured_peak()  # after the timings: the same load falls on both, minutes apart
    limits = _limits(data, peak)
    below = check_floors(variants, peak, bundle.metadata.precision) \
        if peak is not None and "macs" in limits else []
    doc: dict[str, Any] = {
        "bundle": str(path),
        "precision": bundle.metadata.precision,
        "test_windows": len(test_x),
        "repeats": repeats,
        "variants": [{"name": v.name, "precision": v.precision, "note": v.note, **v.results}
                     for v in variants],
        "speedup_bundle_vs_ort_fp32": _ratio(variants, "bundle", "ORT fp32 conv2d"),
        "speedup_bundle_vs_torch": _ratio(variants, "bundle", "torch eager"),
        "limits": limits,
        "below_floor": below,
    }
    if fp32 is not None and fp32.model is not None and "macs" in limits:
        # The network's own count (the conv2d graph), next to the bundle graph's.
        limits["macs_conv2d_graph"] = _limits(fp32.model, None)["macs"]
    doc["bundle_vs_floor_1t"] = variants[-1].results.get("vs_floor", {}).get("1t")
    if args.plot:
        _plot(variants, Path(args.plot))
        doc["plot"] = args.plot
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        print()
    else:
        _print_table(doc)
    for b in below:  # on stderr too, so that --json output cannot hide it
        print(f"warning: {b['variant']} at {b['threads']} thread(s) ran in {b['p50_ms']:.3f} ms, "
              f"under its floor of {b['floor_ms']:.3f} ms: the floor is wrong (peak measured "
              "low under load, or MACs miscounted)", file=sys.stderr)
    return 0


def _print_table(doc: dict[str, Any]) -> None:
    print(f"bundle {doc['bundle']} ({doc['precision']}), {doc['test_windows']} test windows, "
          f"{doc['repeats']} timed calls per cell")
    head = (f"{'variant':<36} {'acc%':>6} {'agree%':>7} {'p50 1t':>8} {'p99 1t':>8} "
            f"{'p50 2t':>8} {'p99 2t':>8} {'win/s b32':>10} {'MB':>6} {'xfloor':>7}")
    print(head)
    print("-" * len(head))
    for v in doc["variants"]:
        acc = v.get("accuracy")
        agr = v.get("agreement_vs_ort_fp32")
        lat = v["latency_ms"]
        print(f"{v['name']:<36} {100 * acc if acc is not None else float('nan'):>6.2f} "
              f"{100 * agr if agr is not None else float('nan'):>7.2f} "
              f"{lat['1t']['p50']:>8.3f} {lat['1t']['p99']:>8.3f} "
              f"{lat['2t']['p50']:>8.3f} {lat['2t']['p99']:>8.3f} "
              f"{v['throughput_wps']:>10.1f} {v['size_bytes'] / 1e6:>6.2f} "
              f"{v.get('vs_floor', {}).get('1t', float('nan')):>7.2f}")
    print("latency in ms at batch 1; throughput at batch 32 with 2 threads; xfloor: p50 at "
          "1 thread over the variant's own floor (below 1: the floor is wrong)")
    for key in ("speedup_bundle_vs_ort_fp32", "speedup_bundle_vs_torch", "bundle_vs_floor_1t"):
        if doc.get(key) is not None:
            print(f"{key:<28} {doc[key]:.2f}x")
    lim = doc["limits"]
    if "macs" in lim:
        print(f"MACs per window (bundle graph): {lim['macs']['total'] / 1e6:.1f} M on the input "
              f"({lim['macs']['padded_total'] / 1e6:.1f} M with the taps on zero padding)")
        if "macs_conv2d_graph" in lim:
            print(f"MACs per window (TacNet-II conv2d graph): "
                  f"{lim['macs_conv2d_graph']['total'] / 1e6:.1f} M")
    if "peak" in lim:
        pk, floor = lim["peak"], lim["floor_ms"]
        print(f"measured peak on one core, {pk['cpu']}: fp32 {pk['fp32_gmacs']:.1f} GMAC/s "
              f"({pk['fp32_kernel']}), int8 {pk['int8_gmacs']:.1f} GMAC/s ({pk['int8_kernel']}); "
              "load average {}".format("/".join(f"{x:.2f}" for x in pk["loadavg_before"])))
        print("latency floor at peak (bundle graph, ms): "
              + ", ".join(f"{k} {v:.3f}" for k, v in floor.items()))
    if "note" in lim:
        print(lim["note"])
    if doc.get("below_floor"):
        print(f"BELOW FLOOR: {len(doc['below_floor'])} measurement(s) faster than their floor "
              "(see the warnings): the floor is wrong")
