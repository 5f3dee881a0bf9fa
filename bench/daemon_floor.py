"""Where the daemon's per-window overhead goes, and the floor this machine puts under it.

    python -m tactedge.bench.daemon_floor [--seconds 40] [--json]

Three measurements, one after the other, each of ``--seconds``:

* **stall floor**: a busy loop reads ``perf_counter_ns`` back to back and records
  every gap over 20 µs (the guest's timer ticks, interrupts, the hypervisor taking
  the vCPU away). From them: the stall a random 3 ms interval (about one
  inference) contains, p99. No code of the daemon's can be faster than that at p99.
* **stages**: the daemon's own read → window → classify path in this process
  (``Classifier.stream(...).poll`` on the ``tactedge bench daemon`` source, sim://
  at 750 Hz, stride 75), with the decoder, the windower, the model call and the
  softmax timed, kept only for the reads that completed a classified window
  (the ones whose cost is overhead).
* **client**: a real ``tactedge daemon`` and two clients of it in turn, one
  blocked in ``recv`` (what ``DaemonClient`` does) and one polling a non-blocking
  socket in a loop (burns a core; what a fixed-rate control loop that checks the
  socket each tick approaches). The difference is the client's own wake-up.

Print ``uptime`` beside the figures and stop other work for the run: the figures
are about this machine's floor, not about load.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import tactedge.runtime.classifier as classifier
import tactedge.runtime.stream as stream_mod
from tactedge.bench import daemon as bench
from tactedge.machine import cpu_label
from tactedge.runtime.bundle import default_model_path
from tactedge.sources import open_sensor

URL = "sim://?rate=750&seed=1&material=5"


def _p(a: Any, q: float) -> float:
    return round(float(np.percentile(np.asarray(a, np.float64), q)), 1)


def stall_floor(seconds: float, interval_us: float = 3000.0) -> dict[str, Any]:
    clock = time.perf_counter_ns
    start = last = clock()
    stop = start + int(seconds * 1e9)
    ends: list[int] = []
    gaps: list[int] = []
    while last < stop:
        now = clock()
        if now - last > 20_000:
            ends.append(now - start)
            gaps.append(now - last)
        last = now
    total_us = (last - start) / 1e3
    g = np.asarray(gaps, np.float64) / 1e3
    e = np.asarray(ends, np.float64) / 1e3
    b = e - g
    rng = np.random.default_rng(0)
    starts = rng.uniform(0.0, total_us - interval_us, 100_000)
    stall = np.zeros_like(starts)
    for lo, hi in zip(b, e, strict=True):  # overlap of each gap with each interval
        stall += np.clip(np.minimum(starts + interval_us, hi) - np.maximum(starts, lo), 0, None)
    return {
        "seconds": round(total_us / 1e6, 1),
        "gaps_per_s": round(len(g) / (total_us / 1e6), 1),
        "gaps_over_100us": int((g > 100).sum()),
        "gaps_over_300us": int((g > 300).sum()),
        "max_gap_us": round(float(g.max()), 1) if len(g) else 0.0,
        "interval_us": interval_us,
        "stall_in_interval_us": {"p50": _p(stall, 50), "p99": _p(stall, 99)},
    }


def stages(seconds: float) -> dict[str, Any]:
    clf = classifier.Classifier.load(default_model_path(), threads=1)
    src = open_sensor(URL, reconnect=True)
    stream = clf.stream(src, bench.STRIDE, emit_no_contact=True)
    now = time.perf_counter
    current: list[tuple[str, float]] = []

    def timed(obj: Any, name: str, key: str) -> None:
        f: Callable[..., Any] = getattr(obj, name)

        def wrapper(*a: Any, **k: Any) -> Any:
            t = now()
            r = f(*a, **k)
            current.append((key, (now() - t) * 1e6))
            return r

        setattr(obj, name, wrapper)

    timed(src._decoder, "feed_reports", "decode")
    timed(stream._windower, "push", "window")
    timed(stream_mod, "infer", "model")
    timed(stream, "_softmax", "softmax")
    kept: dict[str, list[float]] = defaultdict(list)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < seconds:
            current.clear()
            preds = stream.poll(0.1)
            mine = [p for p in preds if p.label is not None]
            if len(mine) != 1:
                continue
            for key, us in current:
                kept[key].append(us)
            p = mine[0]
            kept["before_ready"].append((p.latency_ms - p.inference_ms) * 1e3)
    finally:
        src.close()
    return {"windows": len(kept["before_ready"]),
            **{k: {"p50": _p(v, 50), "p99": _p(v, 99)} for k, v in kept.items()}}


def _client(d: Any, seconds: float, spin: bool) -> dict[str, Any]:
    s, f, _hello = bench._connect(d.sock_path)
    f.close()  # the hello is read; from here on, plain recv
    s.setblocking(not spin)
    if not spin:
        s.settimeout(5.0)
    buf = b""
    own: list[float] = []
    e2e: list[float] = []
    infer: list[float] = []
    first = True
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < seconds:
            try:
                data = s.recv(65536)
            except BlockingIOError:
                continue
            t = time.monotonic()
            if not data:
                raise SystemExit("the daemon closed the connection")
            buf += data
            *lines, buf = buf.split(b"\n")
            for line in lines:
                ev = json.loads(line)
                if ev.get("event") != "prediction" or ev.get("label") is None:
                    continue
                if first:  # the first one may have waited for the subscription
                    first = False
                    continue
                ms = (t - float(ev["t_host"])) * 1e3
                e2e.append(ms)
                infer.append(float(ev["inference_ms"]))
                own.append(ms - float(ev["inference_ms"]))
    finally:
        s.close()
    return {"windows": len(own),
            "overhead_ms": round(float(np.percentile(e2e, 99) - np.percentile(infer, 99)), 3),
            "per_window_ms": {"p50": round(float(np.percentile(own, 50)), 3),
                              "p99": round(float(np.percentile(own, 99)), 3)}}


def clients(seconds: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="tactedge-floor-") as tmp:
        d = bench._start(Path(tmp), "floor", URL, [], timeout=30.0)
        try:
            return {"blocking": _client(d, seconds, spin=False),
                    "polling": _client(d, seconds, spin=True)}
        finally:
            bench._stop(d)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    f = stall_floor(min(args.seconds, 20.0))
    st = stages(args.seconds)
    c = clients(args.seconds)
    doc = {"cpu": cpu_label(), "stall_floor": f, "stages_us": st, "client": c}
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        print()
        return 0
    print(f"{doc['cpu']}")
    print(f"stall floor ({f['seconds']} s busy loop): {f['gaps_per_s']} gaps > 20 µs a second, "
          f"{f['gaps_over_100us']} > 100 µs, {f['gaps_over_300us']} > 300 µs, max "
          f"{f['max_gap_us']} µs; stall inside a {f['interval_us'] / 1e3:g} ms interval p50 "
          f"{f['stall_in_interval_us']['p50']} µs, p99 {f['stall_in_interval_us']['p99']} µs")
    print(f"stages of the {st['windows']} reads that completed a classified window (µs):")
    for k in ("decode", "window", "model", "softmax", "before_ready"):
        if k in st:
            print(f"  {k:13s} p50 {st[k]['p50']:8.1f}  p99 {st[k]['p99']:8.1f}")
    for k, v in c.items():
        print(f"client {k:9s}: {v['windows']} windows, overhead (e2e p99 - inference p99) "
              f"{v['overhead_ms']:.3f} ms; per window p50 {v['per_window_ms']['p50']:.3f} "
              f"p99 {v['per_window_ms']['p99']:.3f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
