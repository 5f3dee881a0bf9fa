"""``tactedge demo``: simulated skin → C preprocessing → int8 model, live, with latency.

Works offline on a fresh install: the simulated skin (``sim://``) and the shipped
model are part of the package. By default it sweeps four materials for
``DEFAULT_SECONDS`` each in real time (``--speed 1``); its first lines say how many
frames and windows that makes with the model's window and stride, and the
latency printed is what a robot would see (frame arrival → prediction), not a
throughput figure. ``--speed max`` runs as fast as the CPU allows.

The simulated skin rests between sweeps and presses on and lifts off; with a
bundle that carries a contact gate, windows where the skin touches nothing are
counted as no-contact and not classified, and the accuracy is over the
classified (in-contact) windows. Ctrl-C (or SIGTERM) stops it with the summary
of what ran so far and exit status 130 (143).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from tactedge._cli_types import SECONDS, SEED, THREADS, InputPath, Number
from tactedge._signals import interrupt_status, stops_deferred
from tactedge.data.materials import labelled_bank
from tactedge.errors import ConfigError
from tactedge.frame import FrameBatch
from tactedge.geometry import SensorGeometry
from tactedge.runtime.bundle import default_model_path
from tactedge.runtime.classifier import Classifier, Prediction
from tactedge.runtime.contact import ContactGate
from tactedge.runtime.metadata import BundleMetadata
from tactedge.sources import open_sensor

DEFAULT_MATERIALS = 4
# Long enough for two sweeps per material: the skin idles between sweeps and only
# windows in steady contact are classified.
DEFAULT_SECONDS = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--material",
        type=Number(lo=0, hi=10**6, integer=True),
        action="append",
        default=None,
        metavar="M",
        help="simulated material index (repeatable); default: four spread over the classes",
    )
    parser.add_argument(
        "--seconds",
        type=SECONDS,
        default=DEFAULT_SECONDS,
        help=f"simulated seconds per material (default {DEFAULT_SECONDS:g})",
    )
    parser.add_argument(
        "--speed",
        default="1.0",
        help="'1.0' = real time (default), another factor, or 'max' = as fast as possible",
    )
    parser.add_argument("--model", default=None, type=InputPath(),
                        help="bundle (.onnx); default: the shipped model")
    parser.add_argument("--seed", type=SEED, default=1, help="simulation seed (default 1)")
    parser.add_argument("--threads", type=THREADS, default=1, help="inference threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON document at the end")


@dataclass(frozen=True)
class _Limited:
    """The first ``frames`` frames of a source, as an iterable of FrameBatch."""

    source: Any
    frames: int

    @property
    def geometry(self) -> SensorGeometry:
        g: SensorGeometry = self.source.geometry
        return g

    def __iter__(self) -> Iterator[FrameBatch]:
        left = self.frames
        while left > 0:
            batch: FrameBatch = self.source.read(timeout=1.0)
            n = len(batch)
            if n == 0:
                continue
            if n > left:
                batch = FrameBatch(
                    batch.seq[:left],
                    batch.t_device[:left],
                    batch.t_host[:left],
                    batch.taxels[:left],
                    batch.lost_before[:left],
                )
            left -= len(batch)
            yield batch


def _speed(text: str) -> str:
    if text == "max":
        return text
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0 < value <= 1e6:  # a finite factor: 'max' is the way to say "no limit"
        raise ConfigError(f"--speed must be a positive factor up to 1e6 or 'max', got {text!r}")
    # plain digits: "1e+06" would put a '+' in the sim:// query, which reads as a space
    return f"{value:.10g}"


def _materials(requested: list[int] | None, classes: int) -> list[int]:
    if requested:
        bad = [m for m in requested if not 0 <= m < classes]
        if bad:
            raise ConfigError(f"--material must be within 0..{classes - 1}, got {bad}")
        return requested
    n = min(DEFAULT_MATERIALS, classes)
    # Spread over the class list rather than the first few, which tend to be similar.
    return [int(round(i * classes / n)) % classes for i in range(n)]


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _wilson(correct: int, n: int, z: float = 1.96) -> tuple[float, float] | None:
    """The Wilson score interval (95 % by default) of ``correct`` out of ``n``: a tour of a
    dozen windows says little about the model, and the summary should say how little."""
    if n <= 0:
        return None
    p = correct / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * float(np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def run(args: argparse.Namespace) -> int:
    if not args.seconds > 0:
        raise ConfigError(f"--seconds must be positive, got {args.seconds}")
    speed = _speed(args.speed)
    model = args.model if args.model is not None else default_model_path()
    clf = Classifier.load(model, threads=args.threads)
    meta = clf.metadata
    materials = _materials(args.material, meta.num_classes)
    frames_each = max(1, int(round(args.seconds * meta.geometry.rate_hz)))
    out = sys.stderr if args.json else sys.stdout
    w = meta.window
    per = _windows_per_material(frames_each, w.length, w.stride)
    _introduce(meta, speed, len(materials), args.seconds, frames_each, per, out)
    gate = clf.contact_gate
    print(_gate_note(gate), file=out)
    records: list[dict[str, Any]] = []
    totals = {"frames": 0, "lost_frames": 0, "windows": 0, "dropped_gap": 0, "no_contact": 0}
    t0 = time.perf_counter()
    status = 0
    try:
        _sweep(clf, materials, frames_each, speed, args, records, totals)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (tactedge._signals)
        status = interrupt_status(exc)
        print("interrupted", file=out)
    summary = _summary(
        records, totals, time.perf_counter() - t0, materials, args, str(model), clf.class_names
    )
    summary.update(interrupted=bool(status), frames_per_material=frames_each,
                   windows_per_material=per, window={"length": w.length, "stride": w.stride},
                   contact_gate=None if gate is None else gate.to_dict())
    if args.json:
        print(json.dumps({"summary": summary, "predictions": records}, indent=2))
    else:
        print(_format_summary(summary))
    return status


def _introduce(meta: BundleMetadata, speed: str, materials: int, seconds: float,
               frames_each: int, per: int, out: Any) -> None:
    """The first lines: what runs, and how many frames and windows that makes."""
    w = meta.window
    print(
        f"tactedge demo: sim skin {meta.geometry.rows}×{meta.geometry.cols} @ "
        f"{meta.geometry.rate_hz:g} Hz, speed {speed} → C windowing/normalization → "
        f"{meta.precision} model ({meta.num_classes} classes, window {w.length}, "
        f"stride {w.stride})",
        file=out,
    )
    print(
        f"{materials} material{'s' if materials > 1 else ''} × {seconds:g} s "
        f"= {frames_each} frames each: "
        f"{per} windows of {w.length} frames (stride {w.stride}) per material",
        file=out,
    )


def _sweep(clf: Classifier, materials: list[int], frames_each: int, speed: str,
           args: argparse.Namespace, records: list[dict[str, Any]],
           totals: dict[str, int]) -> None:
    """Classify each material's simulated sweeps in turn, into ``records`` and ``totals``."""
    # Score by name: the simulated skin's material m is the labelled world's m-th material;
    # a model trained on other classes still runs, it just cannot be scored.
    sim_names = [mat.name for mat in labelled_bank(max(materials) + 1)]
    for m in materials:
        url = f"sim://?material={m}&seed={args.seed}&speed={speed}"
        with open_sensor(url) as skin:
            stream = clf.stream(_Limited(skin, frames_each))
            try:
                for pred in stream:
                    rec = _record(sim_names[m], m, pred)
                    # printed and counted, or neither: a Ctrl-C between the two waits, so
                    # the summary counts exactly the lines that were shown
                    with stops_deferred():
                        if not args.json:
                            print(_line(rec), flush=True)
                        records.append(rec)
            finally:  # an interrupted material counts what it got this far
                for key in totals:
                    totals[key] += int(getattr(stream.stats, key))


def _windows_per_material(frames: int, length: int, stride: int) -> int:
    return 0 if frames < length else (frames - length) // stride + 1


def _gate_note(gate: ContactGate | None) -> str:
    if gate is None:
        return ("contact gate: none in this bundle, so every window is classified, also those "
                "in which the skin touches nothing")
    return (
        "contact gate: windows in which the skin touches nothing (between sweeps, or while "
        "it presses on or lifts off) are not classified, only counted as 'no contact'; a "
        f"window counts as touching when at least {100 * gate.min_fraction:g} % of its frames "
        "press about as hard as the lightest steady contact in the training data "
        f"(threshold {gate.frame_threshold:.3f}, normalized)"
    )


def _record(true: str, material: int, pred: Prediction) -> dict[str, Any]:
    return {
        "material": material,
        "true": true,
        "label": pred.label,
        "index": pred.index,
        "confidence": round(pred.confidence, 4),
        "correct": pred.label == true,
        "t_end_s": pred.t_end / 1e6,
        "seq_end": pred.seq_end,
        "latency_ms": round(pred.latency_ms, 3),
        "inference_ms": round(pred.inference_ms, 3),
    }


def _line(r: dict[str, Any]) -> str:
    mark = "ok " if r["correct"] else "MISS"
    return (
        f"  t={r['t_end_s']:8.3f}s  true {r['true']:<16.16} pred {r['label']:<16.16} "
        f"{r['confidence']:5.2f} {mark}  latency {r['latency_ms']:7.2f} ms "
        f"(inference {r['inference_ms']:.2f} ms)"
    )


def _summary(
    records: list[dict[str, Any]],
    totals: dict[str, int],
    wall_s: float,
    materials: list[int],
    args: argparse.Namespace,
    model: str,
    class_names: tuple[str, ...] = (),
) -> dict[str, Any]:
    lat = [r["latency_ms"] for r in records]
    inf = [r["inference_ms"] for r in records]
    correct = sum(bool(r["correct"]) for r in records)
    scored = [r for r in records if r["true"] in class_names]
    return {
        "model": model,
        "materials": materials,
        "speed": args.speed,
        "seconds_per_material": args.seconds,
        "predictions": len(records),
        "correct": correct,
        "scored": len(scored),
        "accuracy": correct / len(scored) if scored else None,
        "accuracy_ci95": _wilson(correct, len(scored)) if scored else None,
        # The simulated skin streams a day of its own (SweepStream): the model never saw it.
        "accuracy_kind": "new-day",
        "latency_ms_p50": _percentile(lat, 50),
        "latency_ms_p99": _percentile(lat, 99),
        "inference_ms_p50": _percentile(inf, 50),
        "inference_ms_p99": _percentile(inf, 99),
        **totals,
        "wall_s": round(wall_s, 3),
    }


def _why_not_scored(s: dict[str, Any]) -> str:
    """Why a demo has no accuracy, in the words of what happened."""
    length = s["window"]["length"]
    if s["windows"] == 0:
        return (f"no window formed: the skin sent {s['frames']} frames, "
                f"{s['frames_per_material']} per material at most, and a window needs "
                f"{length} frames of one material; give a longer --seconds")
    if s["predictions"] == 0 and s["dropped_gap"] and s["lost_frames"]:
        return (f"every window that formed spanned frames the skin lost ({s['dropped_gap']} "
                f"dropped, {s['lost_frames']} frames lost): the simulated skin produced "
                f"faster than the model read, and its buffer overflowed, as a real device's "
                "does; use a lower --speed, or --speed max (as fast as the reader reads)")
    if s["predictions"] == 0 and s["no_contact"] and \
            s["no_contact"] == s["windows"] - s["dropped_gap"]:
        return (f"no window was in contact: the contact gate set all {s['no_contact']} aside "
                "as 'nothing touched' (the simulated skin rests between sweeps); a longer "
                "--seconds covers more sweeps")
    if s["predictions"] == 0:
        return f"every window spanned a gap in the stream ({s['dropped_gap']} dropped)"
    return "the model's classes are not the simulated materials"


def _format_summary(s: dict[str, Any]) -> str:
    def ms(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.2f} ms"

    if s["accuracy"] is None:
        acc = f"n/a ({_why_not_scored(s)})"
    else:
        lo, hi = s["accuracy_ci95"]
        acc = (
            f"{100 * s['accuracy']:.1f} % ({s['correct']}/{s['scored']}; 95 % interval "
            f"{100 * lo:.0f}–{100 * hi:.0f} %) against the simulated materials, on a day of "
            "the skin the model never saw"
        )
    return "\n".join(
        [
            f"summary: {s['predictions']} predictions, new-day accuracy {acc}"
            + (" (windows in contact)" if s.get("no_contact") else ""),
            f"  latency p50 {ms(s['latency_ms_p50'])}, p99 {ms(s['latency_ms_p99'])}"
            f"  (inference p50 {ms(s['inference_ms_p50'])}, p99 {ms(s['inference_ms_p99'])})",
            f"  frames {s['frames']}, lost {s['lost_frames']}, windows {s['windows']}, "
            f"dropped across gaps {s['dropped_gap']}, no contact (not classified) "
            f"{s.get('no_contact', 0)}, wall {s['wall_s']:.2f} s",
        ]
    )
