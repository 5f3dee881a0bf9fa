"""``tactedge record URL --seconds N --label NAME --out PATH``: record labelled sweeps.

Frames are cut into windows of ``--length`` frames every ``--stride`` frames
(default: non-overlapping 1000-step windows, the study's sample length); a
window that would span a gap in the stream is not kept (counted instead).

A session is never lost:

- every output path is checked before the first frame is read (its folder
  exists and takes a new file, it is not a folder, ``--force`` to replace);
  so is the request itself (``--seconds`` long enough for one window);
- while it records, the raw bytes go to ``OUT.partial`` (or
  ``CAPTURE.partial`` with ``--capture``), flushed on every read;
- Ctrl-C (exit 130) and SIGTERM (exit 143) stop the recording, and what was
  recorded is written; the dataset is written once, atomically (``save_dataset``);
- after SIGKILL or a power cut the ``.partial`` file is still there: a later
  ``record`` to the same place refuses and names it, and
  ``tactedge record --recover PATH.partial`` turns it into the dataset (and the
  capture) that the recording would have written.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge._atomic import check_writable, fsync_dir, partial_path
from tactedge._cli_types import COUNT, SECONDS, InputPath, OutputFile
from tactedge._signals import interrupt_status
from tactedge.data import Dataset, save_dataset
from tactedge.errors import ConfigError, SourceError
from tactedge.frame import source_restarts
from tactedge.geometry import SensorGeometry
from tactedge.preprocess import BaselineTracker, Normalizer
from tactedge.recalibrate.shots import WHOLE_WINDOW
from tactedge.runtime.baseline import make_tracker
from tactedge.runtime.bundle import Bundle, default_model_path
from tactedge.runtime.cutter import WindowCutter
from tactedge.sources import open_sensor
from tactedge.sources.base import FrameSource
from tactedge.sources.replay import ReplaySource
from tactedge.sources.tecap import CaptureWriter, read_capture

DEFAULT_LENGTH = 1000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("url", nargs="?",
                        help="sim://..., hid://VID:PID, usb://VID:PID, replay://PATH")
    parser.add_argument("--seconds", type=SECONDS, help="how long to record")
    parser.add_argument("--label", help="material name of this session")
    parser.add_argument("--out", type=OutputFile(), help="dataset file to write")
    parser.add_argument("--length", type=COUNT, default=None,
                        help=f"window length (default {DEFAULT_LENGTH})")
    parser.add_argument("--stride", type=COUNT, default=None, help="default: --length")
    parser.add_argument("--capture", default=None, type=OutputFile(),
                        help="also write the raw bytes (.tecap)")
    parser.add_argument("--session", default=None, help="session id (default: start time)")
    parser.add_argument("--force", action="store_true",
                        help="replace --out and --capture if they exist")
    parser.add_argument("--reconnect", action="store_true",
                        help="wait for an unplugged skin and go on (no window spans the gap)")
    parser.add_argument("--recover", metavar="PARTIAL", type=InputPath(),
                        help="turn the .partial file of a killed recording into its dataset "
                             "(and capture); no URL needed")
    parser.add_argument("--touches", action="store_true",
                        help="keep only windows in contact from their first frame to their last "
                             "(the shots a recalibration needs), none overlapping; the stream "
                             "is searched every --stride frames (default: a tenth of --length)")
    parser.add_argument("--model", default=None,
                        help="with --touches: the bundle whose normalizer and contact gate say "
                             "what contact is, and whose baseline tracking (if any) the frames "
                             "go through (default: the shipped model)")
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


class _Touches:
    """Says whether a window is one touch: the bundle's contact gate on every frame
    (at least ``WHOLE_WINDOW`` of them), as ``tactedge recalibrate`` checks its shots.

    A bundle that tracks its baseline gets its frames as the runtime hands them: the
    stream goes through the bundle's tracker (:mod:`tactedge.runtime.baseline`, fed by
    the untouched frames between touches and reset when the skin restarts), and the
    windows are cut from the tracked frames, rounded to the digit. The shots are then
    what the robot's model sees, not the day's raw levels."""

    def __init__(self, model: str | None) -> None:
        path = Path(model) if model else default_model_path()
        meta = Bundle.load(path).metadata
        if meta.contact_gate is None:
            raise ConfigError(f"{path} has no contact gate: --touches cannot tell contact")
        self.gate = meta.contact_gate
        self.norm = Normalizer.from_dict(meta.normalization)
        self.whole = WHOLE_WINDOW
        self.model = str(path)
        self.length = meta.window.length
        self.taxels = meta.geometry.taxels
        self.tracking = meta.baseline_tracking
        self._meta = meta
        self._tracker: BaselineTracker | None = None
        self._restarts = 0

    def start(self, g: SensorGeometry) -> None:
        """Before the first frame of a skin of geometry ``g``: a fresh tracker, if any."""
        if self.tracking is not None:
            self._tracker = make_tracker(self.tracking, self._meta.normalization,
                                         self.gate.frame_threshold, g.rate_hz)
        self._adc_max = g.adc_max

    def frames(self, taxels: npt.NDArray[Any], restarts: int) -> npt.NDArray[Any]:
        """One batch's frames as the windows are cut from them (tracked, if the bundle
        tracks); ``restarts``: the source's count of resets and reconnects so far."""
        if self._tracker is None:
            return taxels
        if restarts != self._restarts:  # a new boot of the skin: its old level is gone
            self._restarts = restarts
            self._tracker.reset()
        tracked = self._tracker.push(taxels)
        return np.clip(np.rint(tracked), 0, self._adc_max).astype(taxels.dtype)

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"model": self.model}
        if self.tracking is not None:
            out["tracked"] = {"reference": list(self.tracking.reference),
                              "rounded": "to the digit"}
        return out

    def __call__(self, window: npt.NDArray[Any]) -> bool:
        x = self.norm(window[None].astype(np.float32))
        above = self.gate.frame_statistic(x)[0] > self.gate.frame_threshold
        return bool(above.mean() >= self.whole)


@dataclass(frozen=True)
class _Plan:
    """What one recording writes, fixed before the first frame; kept in the journal's header."""

    url: str
    label: str
    out: Path
    capture: Path | None
    length: int
    stride: int
    session: str
    started: str

    def to_dict(self) -> dict[str, Any]:
        return {"url": self.url, "label": self.label, "out": os.path.abspath(self.out),
                "capture": None if self.capture is None else os.path.abspath(self.capture),
                "length": self.length, "stride": self.stride, "session": self.session,
                "started": self.started}

    @property
    def journal(self) -> Path:
        return partial_path(self.capture if self.capture is not None else self.out)


def _progress(done: float, total: float, windows: int, counters: Any) -> None:
    width = 30
    k = int(width * min(1.0, done / total)) if total > 0 else width
    sys.stderr.write(f"\r[{'#' * k}{'.' * (width - k)}] {done:5.1f}/{total:g} s  "
                     f"{windows} windows  lost {counters.lost}  crc {counters.crc_errors}")
    sys.stderr.flush()


def _window_args(length: int | None, stride: int | None) -> tuple[int, int]:
    length = DEFAULT_LENGTH if length is None else length
    stride = length if stride is None else stride
    for flag, value in (("--length", length), ("--stride", stride)):
        if value < 1:
            raise ConfigError(f"{flag} must be positive, got {value}")
    return length, stride


def _check_outputs(out: Path, capture: Path | None, force: bool) -> None:
    check_writable(out, force, "--out")
    if capture is not None:
        check_writable(capture, force, "--capture")
        if os.path.abspath(capture) == os.path.abspath(out):
            raise ConfigError(f"--out and --capture are the same file: {out}")
    for target in (out,) if capture is None else (out, capture):
        journal = partial_path(target)
        if journal.exists():
            raise ConfigError(
                f"an unfinished recording is at {journal} (the recorder was stopped before it "
                f"could finish); recover it with: tactedge record --recover {journal} "
                "(or delete it)")


def _check_long_enough(seconds: float, length: int, g: SensorGeometry) -> None:
    frames = int(seconds * g.rate_hz)
    if frames < length:
        raise ConfigError(
            f"--seconds {seconds:g} at {g.rate_hz:g} Hz is {frames} frames, and one window "
            f"needs --length {length} frames ({length / g.rate_hz:.3g} s): record at least "
            f"{length / g.rate_hz:.3g} s or shorten --length")


def _dataset(plan: _Plan, cutter: WindowCutter, g: SensorGeometry, dtype: Any,
             meta: dict[str, Any]) -> Dataset:
    n = len(cutter.windows)
    samples = (np.stack(cutter.windows) if n else np.empty((0, plan.length, g.taxels), dtype))
    return Dataset(
        samples=samples.reshape(n, plan.length, g.rows, g.cols),
        labels=np.zeros(n, np.int64),
        class_names=(plan.label,),
        geometry=g,
        provenance={"session": np.array([plan.session] * n, dtype=str) if n
                    else np.empty(0, "U1"),
                    "t_device_us": np.array(cutter.t_start, np.int64)},
        meta={"recorded_with": "tactedge record", "url": plan.url, "started": plan.started,
              "window": {"length": plan.length, "stride": plan.stride},
              "dropped_partial_windows": cutter.dropped_partial, **meta},
    )


def _no_window(plan: _Plan, cutter: WindowCutter) -> str:
    return (f"no complete window: {cutter.frames} frames arrived, a window needs "
            f"{plan.length} contiguous frames; nothing written to {plan.out}")


def run(args: argparse.Namespace) -> int:
    if args.recover is not None:
        return _recover(args)
    missing = [flag for flag, v in (("URL", args.url), ("--seconds", args.seconds),
                                    ("--label", args.label), ("--out", args.out)) if v is None]
    if missing:
        raise ConfigError(f"record needs {', '.join(missing)} (or --recover PARTIAL)")
    if not args.seconds > 0:
        raise ConfigError(f"--seconds must be positive, got {args.seconds:g}")
    touch = _Touches(args.model) if args.touches else None
    if args.model and not args.touches:
        raise ConfigError("--model goes with --touches")
    length, stride = _window_args(
        args.length if args.length is not None or touch is None else touch.length,
        args.stride if args.stride is not None or touch is None
        else max(1, (args.length or touch.length) // 10))
    if touch is not None and length != touch.length:
        raise ConfigError(f"--touches: {touch.model} reads windows of {touch.length} frames, "
                          f"not --length {length}")
    args.touch = touch
    started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    plan = _Plan(args.url, args.label, Path(args.out),
                 None if args.capture is None else Path(args.capture), length, stride,
                 args.session or started, started)
    _check_outputs(plan.out, plan.capture, args.force)
    return _record(plan, args)


def _record(plan: _Plan, args: argparse.Namespace) -> int:
    status = 0
    failure: SourceError | None = None
    touch: _Touches | None = getattr(args, "touch", None)
    with open_sensor(plan.url, reconnect=args.reconnect) as src:
        g = src.geometry
        _check_long_enough(args.seconds, plan.length, g)
        journal = _journal(plan, src)
        try:
            first = src.read(1.0)
        except BaseException:
            journal.abort()
            raise
        if touch is not None and touch.taxels != g.taxels:
            journal.abort()
            raise ConfigError(f"--touches: {touch.model} reads {touch.taxels} taxels, the "
                              f"skin has {g.taxels}")
        cutter = WindowCutter(plan.length, plan.stride, g.taxels, first.taxels.dtype, touch)
        try:
            if touch is not None:
                touch.start(g)
            status, failure = _loop(src, cutter, first, args)
        except BaseException:
            _keep(journal)
            raise
        counters = src.counters.as_dict()
    if not args.json:
        sys.stderr.write("\n")
    interrupted = status != 0 or failure is not None
    n = len(cutter.windows)
    try:
        if n:
            extra: dict[str, Any] = {"counters": counters, "interrupted": interrupted}
            if touch is not None:
                extra["touches"] = {**touch.describe(), "searched_not_kept": cutter.rejected}
            save_dataset(_dataset(plan, cutter, g, first.taxels.dtype, extra), plan.out)
    except BaseException:
        _keep(journal)
        raise
    if plan.capture is not None:
        journal.commit()
    else:
        journal.abort()  # the dataset is safely written; the raw bytes were only insurance
    _report(plan, args, cutter, counters, interrupted, failure, touch)
    if status:
        return status
    return 1 if failure is not None or not n else 0


def _journal(plan: _Plan, src: FrameSource) -> CaptureWriter:
    """The raw bytes as they arrive, in the journal (and, with --capture, the capture)."""
    journal = CaptureWriter(plan.capture, src.geometry, src.framing,
                            {"url": plan.url, "started": plan.started, "label": plan.label,
                             "recording": plan.to_dict()}, journal=plan.journal)
    src.tap = journal
    return journal


def _report(plan: _Plan, args: argparse.Namespace, cutter: WindowCutter,
            counters: dict[str, int], interrupted: bool, failure: SourceError | None,
            touch: _Touches | None) -> None:
    n = len(cutter.windows)
    summary = {"out": str(plan.out) if n else None, "windows": n, "frames": cutter.frames,
               "interrupted": interrupted, "capture": args.capture,
               **({"touches": True, "searched_not_kept": cutter.rejected}
                  if touch is not None else {}),
               **{k: counters[k] for k in ("lost", "crc_errors")}}
    if args.json:
        print(json.dumps(summary))
    elif n:
        print(f"wrote {n} windows of {plan.length} frames ({plan.label}) to {plan.out}"
              + (" (interrupted)" if interrupted else ""))
    if failure is not None:
        print(f"tactedge record: stopped early: {failure}", file=sys.stderr)
    if not n:
        print(f"tactedge record: error: {_no_window(plan, cutter)}"
              + ("; --touches kept none: no window was in contact throughout (touch and "
                 "slide for longer than one window)" if touch is not None else ""),
              file=sys.stderr)


def _loop(src: FrameSource, cutter: WindowCutter, first: Any,
          args: argparse.Namespace) -> tuple[int, Any]:
    """Read until ``--seconds`` or the end of the source; the exit status of a stop, if any."""
    g = src.geometry
    batch = first
    touch: _Touches | None = getattr(args, "touch", None)
    t0 = time.monotonic()
    shown = -1.0
    tty = sys.stderr.isatty()
    try:
        while True:
            if len(batch):
                frames = batch.taxels if touch is None else touch.frames(
                    batch.taxels, source_restarts(src))
                cutter.push(frames, batch.t_device, batch.lost_before)
            # recording time is device time when the device runs faster than real time
            elapsed = max(time.monotonic() - t0, cutter.frames / g.rate_hz)
            finished = elapsed >= args.seconds or src.exhausted
            if not args.json and (finished or (tty and elapsed - shown >= 0.2)):
                shown = elapsed
                _progress(min(elapsed, args.seconds), args.seconds, len(cutter.windows),
                          src.counters)
            if finished:
                return 0, None
            batch = src.read(0.5)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (tactedge._signals)
        return interrupt_status(exc), None
    except SourceError as exc:  # keep what was recorded; say why it stopped
        return 0, exc


def _keep(journal: Any) -> None:
    """Something failed after frames were recorded: leave the journal, and say how to use it."""
    if not journal.records:
        journal.abort()
        return
    path = journal.close()
    print(f"tactedge record: the raw recording so far is kept in {path}; "
          f"recover it with: tactedge record --recover {path}", file=sys.stderr)


def _recover(args: argparse.Namespace) -> int:
    journal = Path(args.recover)
    header, _ = read_capture(journal)
    rec: dict[str, Any] = dict(header.get("recording") or {})
    out = args.out or rec.get("out")
    label = args.label or rec.get("label")
    if out is None or label is None:
        raise ConfigError(f"{journal} does not say where its recording goes; "
                          "pass --out PATH and --label NAME")
    length, stride = _window_args(args.length if args.length is not None else rec.get("length"),
                                  args.stride if args.stride is not None else rec.get("stride"))
    capture = rec.get("capture") if args.capture is None else args.capture
    started = str(rec.get("started") or header.get("started") or "")
    plan = _Plan(str(rec.get("url") or header.get("url") or ""), str(label), Path(out),
                 None if capture is None else Path(capture), length, stride,
                 args.session or str(rec.get("session") or started), started)
    check_writable(plan.out, args.force, "--out")
    if plan.capture is not None:
        check_writable(plan.capture, args.force, "--capture")
    with ReplaySource(journal, speed=None) as src:
        g = src.geometry
        cutter: WindowCutter | None = None
        dtype: Any = np.uint8 if g.adc_bits <= 8 else np.uint16
        for batch in src:
            if cutter is None:
                cutter = WindowCutter(length, stride, g.taxels, batch.taxels.dtype)
                dtype = batch.taxels.dtype
            if len(batch):
                cutter.push(batch.taxels, batch.t_device, batch.lost_before)
        counters = src.counters.as_dict()
    cutter = cutter or WindowCutter(length, stride, g.taxels, dtype)
    n = len(cutter.windows)
    if not n:
        raise ConfigError(_no_window(plan, cutter) + f"; {journal} is left as it was")
    save_dataset(_dataset(plan, cutter, g, dtype, {"counters": counters, "interrupted": True,
                                                   "recovered_from": journal.name}), plan.out)
    if plan.capture is not None:
        os.replace(journal, plan.capture)
        fsync_dir(plan.capture.parent)
    else:
        journal.unlink()
    summary = {"out": str(plan.out), "windows": n, "frames": cutter.frames,
               "capture": None if plan.capture is None else str(plan.capture),
               "recovered_from": str(journal),
               **{k: counters[k] for k in ("lost", "crc_errors")}}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"recovered {n} windows of {length} frames ({plan.label}) from {journal} "
              f"to {plan.out}" + (f"; the raw capture is {plan.capture}" if plan.capture else ""))
    return 0
