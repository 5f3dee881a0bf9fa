"""``tactedge watch [SOCKET]``: a live terminal view of a running daemon.

Shows the current label and confidence, the frame and decision rates, latency,
the skin's connection, clients and drops, redrawn in place. ``--json`` passes
the daemon's event lines through unchanged (one JSON object per line), for
pipes and scripts. It reconnects when the daemon restarts.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from tactedge._cli_types import COUNT
from tactedge.daemon.client import DaemonClient

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("socket", nargs="?", default=None,
                        help="daemon socket (default: the one the daemon uses)")
    parser.add_argument("--json", action="store_true", help="print the events as JSON lines")
    parser.add_argument("--probabilities", action="store_true",
                        help="ask for the class probabilities too")
    parser.add_argument("--count", type=COUNT, default=None, metavar="N",
                        help="stop after N prediction events")
    parser.add_argument("--no-reconnect", action="store_true",
                        help="exit when the daemon goes away instead of waiting for it")


def _header(hello: dict[str, Any]) -> list[str]:
    model = hello.get("model", {})
    lines = [f"tactedge daemon {hello.get('daemon', '?')} (pid {hello.get('pid', '?')}), "
             f"model {str(model.get('digest', '?'))[:12]}, {len(model.get('class_names', []))} "
             f"classes, stride {hello.get('stride')}, fuse {hello.get('fuse')}"]
    for text in model.get("warnings", []):  # e.g. int8 kernels that saturate on this CPU
        text = str(text)
        lines.append(f"MODEL WARNING: {text if len(text) <= 110 else text[:109] + '…'}")
    return lines


def _label(pred: dict[str, Any] | None) -> str:
    if pred is None:
        return "label: (waiting for the first window)"
    if pred.get("label") is None:
        return "label: -- nothing in contact --"
    return (f"label: {pred['label']:<16} confidence {pred['confidence']:.2f}"
            f"  (fused over {pred.get('fused', 1)})  latency {pred['latency_ms']:.2f} ms")


def _status(status: dict[str, Any]) -> list[str]:
    lines: list[str] = []
    src = status.get("source", {})
    lat = status.get("latency_ms", {})
    e2e, inf = lat.get("end_to_end", {}), lat.get("inference", {})
    clients = status.get("clients", {})
    c = src.get("counters", {})
    lines.append(
        f"skin: {'connected' if src.get('connected') else 'UNPLUGGED'}  "
        f"{status.get('frame_rate_hz', 0):.0f} frames/s  "
        f"{status.get('prediction_rate_hz', 0):.1f} windows/s  "
        f"lost {c.get('lost', 0)}  corrupt {c.get('crc_errors', 0) + c.get('malformed', 0)}"
        f"  reconnects {c.get('reconnects', 0)}")
    lines.append(f"latency p50/p99: inference {_ms(inf)}  end-to-end {_ms(e2e)}")
    lines.append(f"clients {clients.get('connected', 0)}  dropped events "
                 f"{clients.get('dropped_events', 0)}  stalled {clients.get('stalled', 0)}"
                 f"  uptime {status.get('uptime_s', 0):.0f} s")
    return lines


def _screen(hello: dict[str, Any], pred: dict[str, Any] | None,
            status: dict[str, Any] | None) -> str:
    """The terminal view: cleared and redrawn in place."""
    lines = [*_header(hello), _label(pred), *(_status(status) if status is not None else [])]
    return "\x1b[H\x1b[J" + "\n".join(lines) + "\n"


def _plain(hello: dict[str, Any], ev: dict[str, Any]) -> str:
    """Into a file or a pipe: plain lines, the header once, then one line per event."""
    kind = ev.get("event")
    if kind == "hello":
        return "\n".join(_header(hello)) + "\n"
    if kind == "prediction":
        return _label(ev) + "\n"
    return "status: " + " | ".join(_status(ev)) + "\n"


def _ms(d: dict[str, Any]) -> str:
    if d.get("p50") is None:
        return "-"
    return f"{d['p50']:.2f}/{d['p99']:.2f} ms"


def run(args: argparse.Namespace) -> int:
    seen = 0
    pred: dict[str, Any] | None = None
    status: dict[str, Any] | None = None
    def waiting(path: Path, why: str) -> None:  # on stderr: stdout stays the view / events
        print(f"tactedge watch: waiting for the daemon at {path} ({why})", file=sys.stderr,
              flush=True)

    terminal = sys.stdout.isatty()
    with DaemonClient(args.socket, reconnect=not args.no_reconnect,
                      probabilities=args.probabilities, on_wait=waiting) as client:
        if args.json:
            print(json.dumps(client.hello), flush=True)
        elif not terminal:
            sys.stdout.write(_plain(client.hello, {"event": "hello"}))
        try:
            for ev in client.events():
                kind = ev.get("event")
                if args.json:
                    print(json.dumps(ev), flush=True)
                elif kind == "prediction":
                    pred = ev
                elif kind == "status":
                    status = ev
                if not args.json and kind in ("prediction", "status", "hello"):
                    sys.stdout.write(_screen(client.hello, pred, status) if terminal
                                     else _plain(client.hello, ev))
                    sys.stdout.flush()
                if kind == "prediction":
                    seen += 1
                    if args.count is not None and seen >= args.count:
                        return 0
                if kind == "bye" and args.no_reconnect:
                    return 0
        except BrokenPipeError:
            return 0
    return 0
