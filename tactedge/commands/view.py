"""``tactedge view URL``: a live terminal heatmap of the taxels, with rate, drops and CRC errors.

``--seconds N`` or ``--frames N`` stop it; ``--once`` prints one frame of the
picture and exits (what tests and scripts use). Without a TTY it prints plain
lines instead of redrawing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge._cli_types import COUNT, SECONDS
from tactedge.sources import open_sensor

_SHADES = " .:-=+*#%@"
_REFRESH_S = 0.1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", help="sim://..., hid://VID:PID, usb://VID:PID, replay://PATH")
    parser.add_argument("--seconds", type=SECONDS, default=None, help="stop after N seconds")
    parser.add_argument("--frames", type=COUNT, default=None, help="stop after N frames")
    parser.add_argument("--once", action="store_true", help="draw once and exit")
    parser.add_argument("--reconnect", action="store_true", help="wait for a replugged skin")
    parser.add_argument("--json", action="store_true", help="print the final counters as JSON")


def heatmap(frame: npt.NDArray[Any], rows: int, cols: int, top: int) -> list[str]:
    """One frame as ``rows`` lines: a shade character and the raw value per taxel."""
    grid = np.asarray(frame, np.int64).reshape(rows, cols)
    lines = []
    for r in range(rows):
        cells = []
        for v in grid[r]:
            shade = _SHADES[min(len(_SHADES) - 1, int(v) * len(_SHADES) // (top + 1))]
            cells.append(f"{shade * 2}{int(v):>{len(str(top))}}")
        lines.append(" ".join(cells))
    return lines


def status_line(frames: int, rate: float, counters: Any, what: str = "") -> str:
    return (f"{what}{frames} frames  {rate:7.1f} Hz  lost {counters.lost}"
            f"  crc {counters.crc_errors}"
            f"  malformed {counters.malformed}  resets {counters.resets}"
            f"  reconnects {counters.reconnects}")


def run(args: argparse.Namespace) -> int:
    tty = sys.stdout.isatty() and not args.once
    frames = 0
    with open_sensor(args.url, reconnect=args.reconnect) as src:
        g = src.geometry
        # a simulated skin says which of the world's materials it sweeps
        name = getattr(src, "material_name", None)
        what = f"sim material {getattr(src, 'material', '?')} ({name})  " if name else ""
        start = time.monotonic()
        last_draw = 0.0
        recent: list[tuple[float, int]] = []
        while True:
            batch = src.read(0.25)
            now = time.monotonic()
            frames += len(batch)
            recent = [(t, n) for t, n in recent if now - t < 1.0] + [(now, len(batch))]
            span = max(1e-3, now - recent[0][0])
            rate = sum(n for _, n in recent[1:]) / span if len(recent) > 1 else 0.0
            done = (
                src.exhausted
                or (args.seconds is not None and now - start >= args.seconds)
                or (args.frames is not None and frames >= args.frames)
                or (args.once and frames > 0)
            )
            if len(batch) and (done or now - last_draw >= _REFRESH_S):
                last_draw = now
                picture = heatmap(batch.taxels[-1], g.rows, g.cols, g.adc_max)
                text = "\n".join(picture + [status_line(frames, rate, src.counters, what)])
                if tty:
                    sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")
                elif not args.json:
                    sys.stdout.write(text + "\n")
                sys.stdout.flush()
            elif not src.connected and now - last_draw >= 1.0:
                last_draw = now
                sys.stdout.write(("\x1b[H\x1b[2J" if tty else "")
                                 + "skin disconnected; waiting for it to come back\n")
                sys.stdout.flush()
            if done:
                break
        if args.json:
            print(json.dumps({"frames": frames, **src.counters.as_dict()}))
    return 0
