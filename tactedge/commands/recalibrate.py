"""``tactedge recalibrate --model M --out M2``: teach the hand new or drifted materials.

Shots come from a recorded dataset (``--data PATH``, e.g. from ``tactedge
record``) or are captured live (``--source URL --labels oak,felt --shots K``:
a prompt per touch, contact waited for, each window checked, bad touches
redone; no prompts when stdin is not a terminal). The parent bundle is only
read; the new one is sealed, loaded back and written atomically. ``--install
PATH`` then replaces the daemon's model file atomically and asks a running
daemon (``--socket``) to reload. Torch is never imported.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tactedge._atomic import atomic_write_bytes
from tactedge._cli_types import COUNT, SECONDS, InputPath, Number, OutputFile, check_output_file
from tactedge.daemon.client import DaemonClient
from tactedge.daemon.config import load_toml
from tactedge.data import load_dataset
from tactedge.errors import ConfigError, RecalibrationError, ShotError, TactedgeError
from tactedge.recalibrate import Options, Shots, memory_from_dataset, recalibrate
from tactedge.recalibrate.options import Mode
from tactedge.recalibrate.touches import Capture
from tactedge.recalibrate.writer import write_bundle
from tactedge.runtime.bundle import Bundle, check_geometry, default_model_path
from tactedge.runtime.head import ClassMemory
from tactedge.sources import open_sensor

# Bump when what memory_from_dataset computes changes: older cache entries are not read.
MEMORY_CACHE_VERSION = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None, type=InputPath(),
                        help="parent bundle (default: the shipped one)")
    parser.add_argument("--out", required=True, type=OutputFile(), help="the new bundle to write")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", nargs="+", metavar="PATH", type=InputPath(),
                     help="recorded, labelled datasets of the shots (several recordings, e.g. "
                          "one `tactedge record --touches` per material, are merged)")
    src.add_argument("--source", help="live skin URL (sim://, hid://, usb://, replay://)")
    parser.add_argument("--labels", default=None, help="with --source: comma-separated labels")
    parser.add_argument("--shots", type=COUNT, default=5, help="with --source: touches per label")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--add", action="store_true", help="add the shots' classes to the known ones")
    mode.add_argument("--replace", action="store_true",
                      help="refit the named known classes from the shots")
    parser.add_argument("--method", choices=("auto", "logreg", "prototype"), default="auto",
                        help="head: logistic regression, nearest prototype, or auto "
                             "(prototype when a class has a single shot, else logistic "
                             "regression)")
    parser.add_argument("--features", choices=("hidden", "embedding"), default="hidden",
                        help="fit on the hidden layer of the trained head (default) or the "
                             "encoder output")
    parser.add_argument("--memory-from", default=None, type=InputPath(),
                        help="labelled dataset of the known classes (the parent's training "
                             "split), for a bundle that carries no class memory: computed once "
                             "and kept (a cache keyed by both files' digests; every bundle "
                             "recalibrate writes carries it too)")
    parser.add_argument("--shot-copies", type=Number(lo=0, hi=64, integer=True),
                        default=Options.shot_copies, metavar="N",
                        help="jittered copies of each shot of a new class, through a skin "
                             "whose gains and force sit a little elsewhere (default "
                             f"{Options.shot_copies}; 0: none); held out with their shot")
    parser.add_argument("--drift", choices=("none", "offsets", "auto"), default="none",
                        help="refit the normalizer to a new skin or day from the shots: offsets, "
                             "or offsets and scales (auto); the contact gate is refitted too. "
                             "Estimated to hold on other days too: of the offsets' change, "
                             "only what exceeds a day's own is kept (see --drift-today)")
    parser.add_argument("--drift-today", action="store_true",
                        help="with --drift: fit the recording's day exactly (best that day, "
                             "worse on others: refit each day)")
    parser.add_argument("--drift-only", action="store_true",
                        help="with --drift: change only the normalizer and gate, keep the head")
    parser.add_argument("--install", nargs="?", const="", default=None, metavar="PATH",
                        type=OutputFile(replace=True),
                        help="also replace the daemon's model file atomically (PATH, else the "
                             "'model' of --daemon-config) and ask a running daemon to reload")
    parser.add_argument("--daemon-config", default=None, metavar="FILE.toml", type=InputPath(),
                        help="the daemon's settings file (its 'model' and 'socket')")
    parser.add_argument("--socket", default=None,
                        help="with --install: the daemon's socket (default: its config's, "
                             "else the daemon's default)")
    parser.add_argument("--timeout", type=SECONDS, default=30.0,
                        help="with --source: seconds to wait for each touch")
    parser.add_argument("--force", action="store_true",
                        help="overwrite --out if it exists, and write a new bundle even when "
                             "it scores below the parent on the held-out shots")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def _shots_from_data(paths: list[str]) -> Any:
    """The shots of one or several recordings, merged (same window length and taxels)."""
    parts = [Shots.from_dataset(load_dataset(p), source=str(p)) for p in paths]
    first = parts[0]
    for p, s in zip(paths[1:], parts[1:], strict=True):
        if s.raw.shape[1:] != first.raw.shape[1:]:
            raise ShotError(f"{p} holds windows {list(s.raw.shape[1:])}, {paths[0]} "
                            f"{list(first.raw.shape[1:])}: recordings to merge need the same "
                            "window length and taxels")
    if len(parts) == 1:
        return first
    dtype = np.result_type(*[s.raw.dtype for s in parts])
    return Shots(np.concatenate([s.raw.astype(dtype) for s in parts]),
                 tuple(label for s in parts for label in s.labels),
                 source=" + ".join(str(p) for p in paths))


def _memory(path: str, parent: bytes, features: Any) -> tuple[Any, dict[str, Any]]:
    """The class memory of the labelled dataset ``path`` under ``parent``: computed once
    (every window through the graph), then read back from a cache keyed by the digests
    of both files and the features (``$TACTEDGE_CACHE``, else ``~/.cache/tactedge``)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    key = (f"{hashlib.sha256(parent).hexdigest()[:16]}-{h.hexdigest()[:16]}-{features}"
           f"-v{MEMORY_CACHE_VERSION}")
    root = Path(os.environ.get("TACTEDGE_CACHE") or Path.home() / ".cache" / "tactedge")
    cached = root / "memory" / f"{key}.json"
    if cached.is_file():
        try:
            memory = ClassMemory.from_dict(json.loads(cached.read_text()))
            return memory, {"from": str(path), "cache": str(cached), "computed": False}
        except (ValueError, ConfigError):
            pass  # a damaged cache entry is computed again and replaced
    t0 = time.perf_counter()
    memory = memory_from_dataset(parent, load_dataset(path), features)
    seconds = round(time.perf_counter() - t0, 2)
    info: dict[str, Any] = {"from": str(path), "cache": str(cached), "computed": True,
                            "seconds": seconds}
    try:
        cached.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(cached, json.dumps(memory.to_dict()).encode())
    except OSError as exc:  # the recalibration goes on; the next one computes it again
        info["cache_error"] = str(exc)
    return memory, info


def _capture(args: argparse.Namespace, parent: bytes) -> Any:
    if not args.labels:
        raise ConfigError("--source needs --labels a,b,...")
    labels = [s.strip() for s in args.labels.split(",")]
    if not all(labels) or len(set(labels)) != len(labels):
        raise ConfigError(f"--labels {args.labels!r}: every label must be named once "
                          "(no empty or repeated names)")
    meta = Bundle.from_bytes(parent).metadata
    interactive = sys.stdin.isatty()
    with open_sensor(args.source) as skin:
        geometry = getattr(skin, "geometry", None)
        if geometry is not None:
            check_geometry(meta, geometry)
        cap = Capture(meta, skin, say=lambda s: print(s, file=sys.stderr, flush=True),
                      ask=input if interactive else None, timeout_s=args.timeout)
        return cap.collect(labels, args.shots)


def _install_target(args: argparse.Namespace) -> tuple[Path, str | None]:
    """The daemon's model file and socket, from --install PATH or --daemon-config."""
    values: dict[str, Any] = {}
    if args.daemon_config:
        values = {k.replace("-", "_"): v for k, v in load_toml(args.daemon_config).items()}
    target = args.install or values.get("model")
    if not target:
        raise ConfigError("--install needs a PATH or a --daemon-config naming the daemon's model")
    sock = args.socket or values.get("socket")
    return Path(str(target)), (str(sock) if sock else None)


def reload_daemon(sock_path: str | None, timeout: float = 10.0) -> dict[str, Any]:
    """Ask a running daemon to reload its configured model (``DaemonClient.reload``);
    ``{"ok": False, ...}`` when none answers (it loads the new file at its next start)."""
    try:
        with DaemonClient(sock_path, reconnect=False, timeout=timeout) as client:
            model = client.reload()
    except (TactedgeError, OSError) as exc:
        return {"ok": False, "error": str(exc)}
    return {"ok": True, "model": model}


def run(args: argparse.Namespace) -> int:
    parent_path = Path(args.model) if args.model else default_model_path()
    out = Path(args.out)
    if out.exists() and out.resolve() == parent_path.resolve():
        raise RecalibrationError(f"--out {out} is the parent bundle; it is never modified")
    if (args.socket or args.daemon_config) and args.install is None:
        raise ConfigError("--socket and --daemon-config go with --install")
    install = _install_target(args) if args.install is not None else None
    if install is not None:  # also a path from --daemon-config: the same rule, before the work
        check_output_file(install[0], True, "--install")
    try:
        parent = parent_path.read_bytes()
    except OSError as exc:
        raise RecalibrationError(f"cannot read the parent bundle {parent_path}: {exc}") from exc
    Bundle.from_bytes(parent, path=parent_path)  # refused now, under the user's name for it
    shots = _shots_from_data(args.data) if args.data else _capture(args, parent)
    mode: Mode = "add" if args.add else "replace" if args.replace else "fresh"
    if args.drift_only and args.drift == "none":
        raise ConfigError("--drift-only needs --drift offsets|auto")
    if args.drift_today and args.drift == "none":
        raise ConfigError("--drift-today needs --drift offsets|auto")
    memory, memory_info = (_memory(args.memory_from, parent, args.features)
                           if args.memory_from else (None, None))
    options = Options(mode=mode, method=args.method, features=args.features, drift=args.drift,
                      fit_head=not args.drift_only, drift_today=args.drift_today,
                      accept_worse=args.force, shot_copies=int(args.shot_copies))
    result = recalibrate(parent, shots, options, memory=memory)
    write_bundle(out, result.data, parent=parent_path)
    report = dict(result.report)
    if memory_info is not None:
        report["memory"] = memory_info
    report["out"] = str(out)
    report["parent_path"] = str(parent_path)
    if install is not None:
        target, sock = install
        if target.exists() and target.resolve() == parent_path.resolve():
            # Recalibrating the daemon's own model: its bytes are kept beside it first.
            previous = target.with_name(target.name + ".previous")
            write_bundle(previous, parent)
            report["previous"] = str(previous)
        # The daemon's file is replaced whole (temp file, fsync, rename): a daemon that
        # loads it at any moment sees the old model or the new one.
        write_bundle(target, result.data)
        report["installed"] = str(target)
        report["daemon_reload"] = reload_daemon(sock)
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
    else:
        print(format_report(report))
    return 0


def format_report(r: dict[str, Any]) -> str:
    if r.get("mode") == "drift":
        d = r["drift"]
        return "\n".join([
            f"wrote {r['out']}  (normalizer and gate refitted from {r['shots']} shots, "
            f"{r['seconds']:.1f} s; head kept)",
            f"offsets moved {d['offset_change_mean_abs']:.2f} units on average, "
            f"{d['scales_fitted']} scales refitted; gate threshold {d['gate_threshold']}",
            f"accuracy on the shots: {r.get('shots_accuracy_before')} before (the parent), "
            f"{r.get('shots_accuracy_after')} after",
            *[f"warning: {w}" for w in r["warnings"]],
        ])
    lines = [
        f"wrote {r['out']}  ({r['classes']} classes, {r['shots']} shots, mode {r['mode']}, "
        f"head {r['method']}, {r['seconds']:.1f} s)",
        f"accuracy on the shots, each held out ({r.get('held_out_method', 'n/a')}): "
        + (f"{r['held_out_accuracy']:.1%} of {r['held_out_samples']}"
           if r["held_out_accuracy"] is not None else "n/a (a single shot per class)"),
    ]
    ag = r.get("against_parent") or {}
    if "parent" in ag:
        lines.append(f"against the parent on the same {ag['shots']} held-out shots: "
                     f"{ag['candidate']:.1%} (new) vs {ag['parent']:.1%} (parent)"
                     + ("; the parent's head kept (no refit shown better)"
                        if r["regularisation"].get("parent_kept") else ""))
    kn = ag.get("known_classes")
    if kn:
        lines.append(f"known classes without shots (estimate on {kn['draws']} memory draws): "
                     f"{kn['candidate']:.1%} (new)"
                     + (f" vs {kn['parent']:.1%} (parent), {kn['taken_by_new']:.1%} taken by a "
                        "new class" if "parent" in kn else ""))
    conv = r["convergence"]
    lines.append(f"solver: {conv['solver']}, converged {conv['converged']} after "
                 f"{conv['iterations']} iterations; regularisation {r['regularisation']}")
    per = r["per_class_accuracy"]
    if per:
        worst = sorted(per.items(), key=lambda kv: kv[1])[:5]
        lines.append("weakest classes: " + ", ".join(f"{k} {v:.0%}" for k, v in worst))
    if r["confusable_pairs"]:
        lines.append("confusable: " + ", ".join(
            f"{a}/{b} ×{p['confusions']}" for p in r["confusable_pairs"] for a, b in
            [p["classes"]]))
    ch = r["changed"]
    lines.append(f"vs the parent: added {ch['added'] or 'none'}, removed "
                 f"{len(ch['removed'])}, refitted {ch['refitted'] or 'none'}, kept from "
                 f"memory {len(ch['kept_from_memory'])}; {ch['head']}")
    for w in r["warnings"]:
        lines.append(f"warning: {w}")
    if "installed" in r:
        lines.append(f"installed as {r['installed']}"
                     + (f"; daemon: {r['daemon_reload']}" if "daemon_reload" in r else ""))
    return "\n".join(lines)
