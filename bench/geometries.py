"""``tactedge bench geometries [--geometries 4x4/1000,6x10/75,8x8/500,16x16/250]``.

One command, one process, one run: for each skin geometry (rows × columns / window
steps) a synthetic corpus at that geometry (``tactedge data synth``), a briefly
trained TacNet-II (``tactedge train --profile smoke``), its bundle through the real
export (``tactedge export``: calibrated int8, the graph form chosen by measurement),
then torch eager, ORT fp32 in both graph forms, int8 in both forms and the bundle
timed side by side (:func:`tactedge.bench.model.measure`, interleaved round-robin)
against the measured peak. Prints per geometry the bundle's ratio to ORT fp32 and
to its int8 floor, its size, and its accuracy against fp32's on the run's test
windows; ``--json`` the whole document.

A geometry may end in ``/rR`` (``6x10/75/r64``): the model's head then factors its
first FC through R features (``tactedge train --head-rank R``), so that one sweep
compares the full and the low-rank head on one skin side by side.

The corpora and runs land in ``--work DIR`` (default: a temporary folder) and are
reused when found there, so a second sweep only times. A brief run's accuracy says
whether int8 keeps fp32's decisions, not how good the model is.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tactedge.errors import BenchmarkError, ConfigError
from tactedge.export.quantize import QuantConfig, export_int8
from tactedge.machine.peak import measure_peak
from tactedge.runtime.bundle import Bundle

from .model import Variant, _ort_variant, _torch_variant, check_floors, measure

__all__ = ["DEFAULT_GEOMETRIES", "Geometry", "parse_geometries", "run"]

DEFAULT_GEOMETRIES = "4x4/1000,6x10/75,8x8/500,16x16/250"
# The goals, printed beside each geometry's figures (docs/results/geometries.md).
MIN_SPEEDUP_VS_ORT_FP32 = 2.0
MAX_VS_FLOOR = 1.5
MAX_ACCURACY_LOSS_PP = 0.5
MAX_BUNDLE_BYTES = 2_000_000
_SPEC = re.compile(r"^(\d+)x(\d+)/(\d+)(?:/r(\d+))?$")


@dataclass(frozen=True)
class Geometry:
    rows: int
    cols: int
    length: int  # window steps
    head_rank: int = 0  # > 0: tactedge train --head-rank

    @property
    def name(self) -> str:
        return f"{self.rows}x{self.cols}/{self.length}" + (f"/r{self.head_rank}"
                                                           if self.head_rank else "")

    @property
    def taxels(self) -> int:
        return self.rows * self.cols


def parse_geometries(spec: str) -> list[Geometry]:
    """``"4x4/1000,6x10/75,6x10/75/r64"`` → geometries; a clear error for anything else."""
    out = []
    for part in (p.strip() for p in spec.split(",")):
        m = _SPEC.match(part)
        if m is None:
            raise ConfigError(f"--geometries: {part!r} is not ROWSxCOLS/STEPS[/rRANK] "
                              "(e.g. 6x10/75 or 6x10/75/r64)")
        g = Geometry(*(int(v) for v in m.groups() if v is not None))
        if min(g.rows, g.cols) < 1 or g.taxels > 1024 or not 16 <= g.length <= 4000:
            raise ConfigError(f"--geometries: {part!r} is outside 1..1024 taxels and "
                              "16..4000 steps")
        if m.group(4) is not None and not 1 <= g.head_rank < 512:
            raise ConfigError(f"--geometries: {part!r}: the head rank must be 1..511 "
                              "(below the head's 512 features)")
        out.append(g)
    if len({g.name for g in out}) != len(out):
        raise ConfigError(f"--geometries names one geometry twice: {spec!r}")
    return out


def _tactedge(*args: str) -> dict[str, Any]:
    print("+ tactedge " + shlex.join(args), file=sys.stderr, flush=True)
    proc = subprocess.run([sys.executable, "-m", "tactedge", *args], stdout=subprocess.PIPE,
                          text=True)
    if proc.returncode != 0:  # its own error is on stderr, above
        raise BenchmarkError(f"geometry sweep: step failed ({proc.returncode}): "
                             f"tactedge {shlex.join(args)}")
    return json.loads(proc.stdout) if proc.stdout.strip() else {}


def _build(g: Geometry, work: Path, sweeps: int, threads: int) -> tuple[Path, Path, Path]:
    """The corpus, the smoke-trained run and its int8 bundle for ``g`` (reused if there)."""
    d = work / f"{g.rows}x{g.cols}-{g.length}-n{sweeps}"  # another --sweeps: another corpus
    d.mkdir(parents=True, exist_ok=True)
    rank = f"-r{g.head_rank}" if g.head_rank else ""  # one corpus, a run per head
    data, run_dir, bundle = d / "synth.tedata", d / f"run{rank}", d / f"bundle{rank}.onnx"
    if not data.is_file():
        _tactedge("data", "synth", "--out", str(data), "--rows", str(g.rows), "--cols",
                  str(g.cols), "--length", str(g.length), "--per-class", str(sweeps),
                  "--seed", "0", "--json")
    if not (run_dir / "config.json").is_file():
        _tactedge("train", "--data", str(data), "--out", str(run_dir), "--profile", "smoke",
                  "--seed", "0", "--threads", str(threads), "--force", "--quiet", "--json",
                  *(("--head-rank", str(g.head_rank)) if g.head_rank else ()))
    if not bundle.is_file():
        _tactedge("export", str(run_dir), "--out", str(bundle), "--precision", "int8",
                  "--no-memory", "--quiet", "--json")
    return data, run_dir, bundle


def _variants(run_dir: Path, data: Path, bundle: Path) -> tuple[list[Variant], Any, Any]:
    from tactedge.export.onnx_export import build_export_module, to_onnx_bytes
    from tactedge.export.pipeline import prepare_run

    prep = prepare_run(run_dir, data=data)
    cfg = prep.model.cfg
    length, taxels = int(cfg.length), int(cfg.taxels)
    variants = [
        _ort_variant("ORT fp32 conv2d", "fp32",
                     to_onnx_bytes(build_export_module(prep.model, "conv2d"), length, taxels)),
        _torch_variant(prep.model),
        _ort_variant("ORT fp32 taxel-major", "fp32",
                     to_onnx_bytes(build_export_module(prep.model, "taxel-major"), length,
                                   taxels)),
    ]
    for form in ("conv2d", "taxel-major"):
        int8, _ = export_int8(prep.model, form, prep.calib_x, QuantConfig())
        variants.append(_ort_variant(f"ORT int8 {form}", "int8", int8))
    variants.append(_ort_variant("bundle", "bundle", bundle.read_bytes()))
    return variants, prep.test_x, prep.test_y


def _summary(g: Geometry, variants: list[Variant], bundle: Path, n_test: int
             ) -> dict[str, Any]:
    by = {v.name: v.results for v in variants}
    b, f32 = by["bundle"], by["ORT fp32 conv2d"]
    report = Bundle.load(bundle).metadata.report
    p50 = {name: r["latency_ms"]["1t"]["p50"] for name, r in by.items()}
    loss_pp = 100 * (f32["accuracy"] - b["accuracy"])
    return {
        "geometry": g.name, "taxels": g.taxels, "length": g.length,
        "form": report["graph_form"]["int8"],
        "form_choice": report.get("int8_form_choice"),
        "macs": b.get("macs"),
        "size_bytes": bundle.stat().st_size,
        "accuracy_fp32": f32["accuracy"], "accuracy_bundle": b["accuracy"],
        "accuracy_loss_pp": round(loss_pp, 2),
        "agreement_vs_ort_fp32": b["agreement_vs_ort_fp32"],
        "p50_ms_1t": p50,
        "bundle_vs_ort_fp32": round(p50["ORT fp32 conv2d"] / p50["bundle"], 2),
        "bundle_vs_torch": round(p50["torch eager fp32"] / p50["bundle"], 2),
        "bundle_vs_floor_1t": b.get("vs_floor", {}).get("1t"),
        "test_windows": n_test,
        "variants": {name: r for name, r in by.items()},
    }


def _goals(s: dict[str, Any]) -> dict[str, bool]:
    vs_floor = s["bundle_vs_floor_1t"]
    return {
        f">= {MIN_SPEEDUP_VS_ORT_FP32:g}x ORT fp32": s["bundle_vs_ort_fp32"]
        >= MIN_SPEEDUP_VS_ORT_FP32,
        f"<= {MAX_VS_FLOOR:g}x floor": vs_floor is not None and vs_floor <= MAX_VS_FLOOR,
        f"within {MAX_ACCURACY_LOSS_PP:g} pp of fp32": abs(s["accuracy_loss_pp"])
        <= MAX_ACCURACY_LOSS_PP,
        "<= 2 MB": s["size_bytes"] <= MAX_BUNDLE_BYTES,
    }


def _print(doc: dict[str, Any]) -> None:
    peak = doc["peak"]
    print(f"geometry sweep on {peak['cpu']}: peak int8 {peak['int8_gmacs']:.1f}, fp32 "
          f"{peak['fp32_gmacs']:.1f} GMAC/s on one core; {doc['repeats']} timed calls per "
          "cell, batch 1, 1 thread")
    head = (f"{'geometry':<12} {'form':<12} {'MMACs':>7} {'MB':>5} {'fp32%':>6} {'int8%':>6} "
            f"{'torch':>7} {'ORT32':>7} {'bundle':>7} {'xORT32':>7} {'xfloor':>7}  goals missed")
    print(head)
    print("-" * len(head))
    for s in doc["geometries"]:
        p = s["p50_ms_1t"]
        missed = [k for k, ok in s["goals"].items() if not ok]
        print(f"{s['geometry']:<12} {s['form']:<12} {(s['macs'] or 0) / 1e6:>7.1f} "
              f"{s['size_bytes'] / 1e6:>5.2f} {100 * s['accuracy_fp32']:>6.1f} "
              f"{100 * s['accuracy_bundle']:>6.1f} {p['torch eager fp32']:>7.3f} "
              f"{p['ORT fp32 conv2d']:>7.3f} {p['bundle']:>7.3f} {s['bundle_vs_ort_fp32']:>7.2f} "
              f"{s['bundle_vs_floor_1t'] or float('nan'):>7.2f}  {', '.join(missed) or '-'}")
    print("ms are p50 at batch 1, 1 thread; xORT32: ORT fp32 p50 over the bundle's; xfloor: "
          "the bundle's p50 over its int8 floor (MACs of its own graph at the measured peak)")
    for b in doc["below_floor"]:
        print(f"warning: {b['geometry']} {b['variant']} ran under its floor "
              f"({b['p50_ms']:.3f} < {b['floor_ms']:.3f} ms): the floor is wrong",
              file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    geometries = parse_geometries(args.geometries or DEFAULT_GEOMETRIES)
    repeats = args.repeats if args.repeats is not None else 100
    ctx = tempfile.TemporaryDirectory(prefix="tactedge-geom-") if args.work is None else None
    work = Path(ctx.name) if ctx is not None else Path(args.work)
    try:
        sweeps = args.sweeps if args.sweeps is not None else 20
        built = [(g, *_build(g, work, sweeps, threads=2)) for g in geometries]
        measured = []
        for g, data, run_dir, bundle in built:
            variants, test_x, test_y = _variants(run_dir, data, bundle)
            measure(variants, test_x, test_y, repeats=repeats, batch_repeats=max(5, repeats // 10))
            measured.append((g, variants, bundle, len(test_x)))
        peak = measure_peak()  # after the timings: the same load falls on both
        doc: dict[str, Any] = {"repeats": repeats, "peak": peak.to_dict(), "geometries": [],
                               "below_floor": []}
        for g, variants, bundle, n_test in measured:
            below = check_floors(variants, peak, "int8")
            s = _summary(g, variants, bundle, n_test)
            s["goals"] = _goals(s)
            doc["geometries"].append(s)
            doc["below_floor"] += [{"geometry": g.name, **b} for b in below]
    finally:
        if ctx is not None:
            ctx.cleanup()
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        print()
    else:
        _print(doc)
    return 0
