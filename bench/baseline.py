"""What baseline tracking adds to the windower, side by side in one run.

    python -m tactedge.bench.baseline [--seconds 20] [--repeats 15] [--json]

The same recording (uint8, 4×4 taxels at 750 Hz: idle stretches, presses, a level
step) is pushed in the chunk sizes a daemon meets (1, 8, 64 and 750 frames) through
the stream's windower (1000 frames, stride 250, fixed normalization fused, the gate's
per-frame count) twice per round, with and without the C baseline tracker fused into
its ring write. The two take turns within every round, so a neighbour slows both
alike. Printed per chunk size: milliseconds of CPU per second of skin data for each,
and the tracker's share, ``(tracked - plain) / plain``: of the best runs (timeit's
convention on a shared machine), of the medians, and the median of each round's own
ratio (its two runs adjacent in time, the estimate least moved by neighbours). The
numpy twin is timed once for scale.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from tactedge import preprocess
from tactedge.machine import cpu_label
from tactedge.preprocess import baseline_reference as _baseline_ref

L, S, T, RATE = 1000, 250, 16, 750
CHUNKS = (1, 8, 64, 750)
PARAMS: dict[str, Any] = {"offset": np.full(T, 40.0), "inv_scale": np.full(T, 1 / 15),
                          "frame_threshold": 0.0, "rate_hz": float(RATE),
                          "rate_digits_per_s": 0.5, "tau_s": 4.0, "hold_s": 0.5,
                          "band_digits": 12.0, "update_hz": 25.0}


def recording(seconds: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    level = np.full((n, T), 20.0)
    for a in range(0, n, 3 * RATE):  # a 2 s press every 3 s
        level[a + RATE : a + 3 * RATE] += 60.0
    level[n // 2 :] += 5.0
    out: np.ndarray = np.clip(np.rint(level + rng.normal(0, 0.7, (n, T))), 0, 255)
    return out.astype(np.uint8)


def _pusher(x: np.ndarray, chunk: int, tracked: bool, backend: Any) -> Callable[[], int]:
    def run() -> int:
        norm = backend.Normalizer(np.full(T, 40.0), np.full(T, 15.0))
        tracker = backend.BaselineTracker(np.full(T, 20.0), **PARAMS) if tracked else None
        w = backend.Windower(L, S, T, normalizer=norm, frame_threshold=0.0, tracker=tracker)
        m = 0
        for a in range(0, x.shape[0], chunk):
            m += len(w.push(x[a : a + chunk]))
        return m

    return run


def _rounds(fns: dict[str, Callable[[], int]], repeats: int) -> dict[str, list[float]]:
    for fn in fns.values():
        fn()
    out: dict[str, list[float]] = {k: [] for k in fns}
    for i in range(repeats):
        order = list(fns) if i % 2 == 0 else list(fns)[::-1]
        for k in order:
            t0 = time.process_time()
            fns[k]()
            out[k].append(time.process_time() - t0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="skin data per push run")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if preprocess.BACKEND != "c":
        raise SystemExit("the C core is not built: nothing to measure")
    x = recording(args.seconds)
    per_s = 1e3 / args.seconds  # seconds of CPU per run → ms per second of skin data
    rows = []
    for chunk in CHUNKS:
        t = _rounds({"plain": _pusher(x, chunk, False, preprocess),
                     "tracked": _pusher(x, chunk, True, preprocess)}, args.repeats)
        best = {k: min(v) * per_s for k, v in t.items()}
        med = {k: statistics.median(v) * per_s for k, v in t.items()}
        rows.append({"chunk": chunk, "plain_ms_per_s": best["plain"],
                     "tracked_ms_per_s": best["tracked"],
                     "tracker_share": (best["tracked"] - best["plain"]) / best["plain"],
                     "median_share": (med["tracked"] - med["plain"]) / med["plain"],
                     # each round's two runs are adjacent in time: their ratio cancels
                     # the neighbours' slow changes; the median over the rounds
                     "paired_share": statistics.median(
                         a / b - 1 for a, b in zip(t["tracked"], t["plain"], strict=True))})
    t0 = time.process_time()
    _baseline_ref.BaselineTracker(np.full(T, 20.0), **PARAMS).push(x)
    numpy_ms = (time.process_time() - t0) * per_s
    doc = {"cpu": cpu_label(), "seconds": args.seconds, "repeats": args.repeats, "rows": rows,
           "numpy_tracker_ms_per_s": numpy_ms}
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    print(f"CPU: {doc['cpu']}; {args.seconds:g} s of 4x4 @ 750 Hz per run, best of "
          f"{args.repeats} (ms of CPU per second of skin data)")
    print(f"{'chunk':>6} {'windower':>10} {'+tracker':>10} {'share (best)':>13} "
          f"{'(medians)':>10} {'(paired)':>9}")
    for r in rows:
        print(f"{r['chunk']:>6} {r['plain_ms_per_s']:>10.3f} {r['tracked_ms_per_s']:>10.3f} "
              f"{r['tracker_share']:>13.1%} {r['median_share']:>10.1%} "
              f"{r['paired_share']:>9.1%}")
    print(f"numpy twin alone, 750-frame pushes: {numpy_ms:.2f} ms per second of skin data")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
