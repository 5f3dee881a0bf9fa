"""``tactedge info BUNDLE``: what a bundle is, where it came from, how well it did."""

from __future__ import annotations

import argparse
import json
from typing import Any

from tactedge._cli_types import InputPath
from tactedge.runtime.bundle import Bundle, default_model_path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "bundle", nargs="?", default=None, type=InputPath(),
        help="bundle (.onnx); default: the shipped model"
    )
    parser.add_argument("--json", action="store_true", help="print the metadata as JSON")


def run(args: argparse.Namespace) -> int:
    path = args.bundle if args.bundle is not None else default_model_path()
    bundle = Bundle.load(path)
    meta = bundle.metadata
    if args.json:
        doc = meta.to_dict()
        doc["path"] = str(bundle.path)
        doc["size_bytes"] = bundle.path.stat().st_size if bundle.path else None
        doc["warnings_here"] = list(bundle.warnings)  # this machine's, not the bundle's
        print(json.dumps(doc, indent=2, sort_keys=True))
        return 0
    print(format_metadata(meta.to_dict(), str(bundle.path)))
    for text in bundle.warnings:
        print(f"WARNING on this machine: {text}")
    return 0


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict | list):
        return json.dumps(value)
    return str(value)


def _flatten(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    # Nested reports (accuracy.fp32, latency_ms.int8, ...) read best as dotted keys.
    items: list[tuple[str, Any]] = []
    for key in sorted(d):
        value = d[key]
        if isinstance(value, dict) and value:
            items += _flatten(value, f"{prefix}{key}.")
        else:
            items.append((f"{prefix}{key}", value))
    return items


def _section(title: str, d: dict[str, Any], skip: tuple[str, ...] = ()) -> list[str]:
    lines = [f"{title}:"]
    items = [(k, v) for k, v in _flatten(d) if not k.startswith(skip)]
    if not items:
        lines.append("  (none)")
    width = max((len(k) for k, _ in items), default=0)
    for key, value in items:
        lines.append(f"  {key:<{width}}  {_fmt(value)}")
    return lines


def format_metadata(doc: dict[str, Any], path: str) -> str:
    g, w, n = doc["geometry"], doc["window"], doc["normalization"]
    names = doc["class_names"]
    length, taxels = doc["inputs"]["window"][2:]
    seconds = w["length"] / g["rate_hz"]
    lines = [
        f"bundle      {path}",
        f"format      {doc['format']} v{doc['format_version']}, precision {doc['precision']}",
        f"geometry    {g['rows']}×{g['cols']} taxels, {g['rate_hz']:g} Hz, {g['adc_bits']}-bit",
        f"window      {w['length']} steps ({seconds:.3g} s), stride {w['stride']}",
        f"input       window [N, 1, {length}, {taxels}] float32",
        f"outputs     logits [N, {len(names)}], embedding [N, {doc['outputs']['embedding'][1]}]",
        f"normalize   mode {n['mode']}, clip {n['clip']}, adc_max {n['adc_max']}",
        f"  offset    {' '.join(f'{x:.3g}' for x in n['offset'])}",
        f"  scale     {' '.join(f'{x:.3g}' for x in n['scale'])}",
        f"classes     {len(names)}: {', '.join(names)}",
    ]
    head = doc.get("head")
    if head is not None:  # format version 2: a head served in place of the graph's logits
        k, d = head["weight"]["shape"]
        lines.append(f"head        {head['kind']} on {head['input']} [{d}] → {k} classes "
                     f"(replaces the graph's {head['graph_classes']}; {head['fit']})")
    if doc.get("memory") is not None:
        lines.append(f"memory      {len(doc['memory']['class_names'])} classes "
                     "(what tactedge recalibrate --add learns against)")
    lines += _section("provenance", doc["provenance"])
    # The export's parity checks are long; --json has them, the summary line says they ran.
    lines += _section("report", doc["report"], skip=("verification",))
    if "verification" in doc["report"]:
        lines.append(f"  verification: {len(doc['report']['verification'])} checks passed "
                     "(see --json)")
    return "\n".join(lines)
