"""``tactedge record URL --seconds N --label NAME --out PATH``: record labelled sweeps.

Frames are cut into windows of ``--length`` frames every ``--stride`` frames
(default: non-overlapping 1000-step windows, the study's sample length); a
window that would span a gap in the stream is not kept (counted instead). The
dataset is written once, atomically, via ``save_dataset``; on Ctrl-C the
complete windows so far are saved the same way, so there is never a
half-written file. ``--capture FILE.tecap`` also keeps the raw bytes for
``replay://``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", help="sim://..., hid://VID:PID, usb://VID:PID, replay://PATH")
    parser.add_argument("--seconds", type=float, required=True, help="how long to record")
    parser.add_argument("--label", required=True, help="material name of this session")
    parser.add_argument("--out", required=True, help="dataset file to write")
    parser.add_argument("--length", type=int, default=1000, help="window length (default 1000)")
    parser.add_argument("--stride", type=int, default=None, help="default: --length")
    parser.add_argument("--capture", default=None, help="also write the raw bytes (.tecap)")
    parser.add_argument("--session", default=None, help="session id (default: start time)")
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    parser.add_argument("--reconnect", action="store_true",
                        help="wait for an unplugged skin and go on (no window spans the gap)")
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


class _Cutter:
    """Cuts windows from a frame stream, restarting at every gap."""

    def __init__(self, length: int, stride: int, taxels: int, dtype: Any) -> None:
        self.length, self.stride = length, stride
        self.buf = np.empty((0, taxels), dtype)
        self.starts: list[int] = []
        self.windows: list[npt.NDArray[Any]] = []
        self.t_start: list[int] = []
        self.dropped_partial = 0
        self._t = np.empty(0, np.int64)

    def push(self, taxels: npt.NDArray[Any], t_device: npt.NDArray[np.int64],
             lost_before: npt.NDArray[np.int64]) -> None:
        cuts = np.flatnonzero(lost_before)
        bounds = [0, *cuts.tolist(), len(taxels)]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            if a in cuts:  # a gap: what was buffered can never complete a window
                if len(self.buf):
                    self.dropped_partial += 1
                self.buf = self.buf[:0]
                self._t = self._t[:0]
            self.buf = np.concatenate([self.buf, taxels[a:b]])
            self._t = np.concatenate([self._t, t_device[a:b]])
            while len(self.buf) >= self.length:
                self.windows.append(self.buf[: self.length].copy())
                self.t_start.append(int(self._t[0]))
                self.buf = self.buf[self.stride :]
                self._t = self._t[self.stride :]


def _progress(done: float, total: float, windows: int, counters: Any) -> None:
    width = 30
    k = int(width * min(1.0, done / total)) if total > 0 else width
    sys.stderr.write(f"\r[{'#' * k}{'.' * (width - k)}] {done:5.1f}/{total:g} s  "
                     f"{windows} windows  lost {counters.lost}  crc {counters.crc_errors}")
    sys.stderr.flush()


def run(args: argparse.Namespace) -> int:
    from tactedge.data import Dataset, save_dataset
    from tactedge.errors import ConfigError, SourceError
    from tactedge.sources import open_sensor
    from tactedge.sources.capture import CaptureWriter

    out = Path(args.out)
    stride = args.stride or args.length
    if args.seconds <= 0 or args.length < 1 or stride < 1:
        raise ConfigError("--seconds, --length and --stride must be positive")
    if out.exists() and not args.force:
        raise ConfigError(f"{out} exists; pass --force to replace it")
    if not out.parent.is_dir():
        raise ConfigError(f"{out.parent} is not a directory")
    started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    session = args.session or started
    interrupted = False
    failure: SourceError | None = None
    with open_sensor(args.url, reconnect=args.reconnect) as src:
        g = src.geometry
        capture = None
        if args.capture:
            capture = CaptureWriter(args.capture, g, src.framing,
                                    {"url": args.url, "started": started, "label": args.label})
            src.tap = capture
        try:
            first = src.read(1.0)
        except BaseException:
            if capture is not None:
                capture.abort()
            raise
        cutter = _Cutter(args.length, stride, g.taxels, first.taxels.dtype)
        batch = first
        t0 = time.monotonic()
        # recording time is device time when the device runs faster than real time (sim, replay)
        frames = 0
        shown = -1.0
        tty = sys.stderr.isatty()
        try:
            while True:
                if len(batch):
                    cutter.push(batch.taxels, batch.t_device, batch.lost_before)
                    frames += len(batch)
                elapsed = max(time.monotonic() - t0, frames / g.rate_hz)
                finished = elapsed >= args.seconds or src.exhausted
                if not args.json and (finished or (tty and elapsed - shown >= 0.2)):
                    shown = elapsed
                    _progress(min(elapsed, args.seconds), args.seconds, len(cutter.windows),
                              src.counters)
                if finished:
                    break
                batch = src.read(0.5)
        except KeyboardInterrupt:
            interrupted = True
        except SourceError as exc:  # keep what was recorded; say why it stopped
            interrupted, failure = True, exc
        except BaseException:
            if capture is not None:
                capture.abort()
            raise
        counters = src.counters.as_dict()
        if capture is not None:
            capture.commit()
    if not args.json:
        sys.stderr.write("\n")
    n = len(cutter.windows)
    samples = (np.stack(cutter.windows) if n else np.empty((0, args.length, g.taxels),
                                                          first.taxels.dtype))
    ds = Dataset(
        samples=samples.reshape(n, args.length, g.rows, g.cols),
        labels=np.zeros(n, np.int64),
        class_names=(args.label,),
        geometry=g,
        provenance={"session": np.array([session] * n, dtype=str) if n else np.empty(0, "U1"),
                    "t_device_us": np.array(cutter.t_start, np.int64)},
        meta={"recorded_with": "tactedge record", "url": args.url, "started": started,
              "window": {"length": args.length, "stride": stride}, "counters": counters,
              "interrupted": interrupted, "dropped_partial_windows": cutter.dropped_partial},
    )
    save_dataset(ds, out)
    summary = {"out": str(out), "windows": n, "frames": frames, "interrupted": interrupted,
               "capture": args.capture, **{k: counters[k] for k in ("lost", "crc_errors")}}
    print(json.dumps(summary) if args.json else
          f"wrote {n} windows of {args.length} frames ({args.label}) to {out}"
          + (" (interrupted)" if interrupted else ""))
    if failure is not None:
        print(f"tactedge record: stopped early: {failure}", file=sys.stderr)
        return 1
    return 130 if interrupted else 0
