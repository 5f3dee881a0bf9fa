"""``tactedge bench preprocess``: the C core against its numpy twin, on the same data.

Two measurements, both backends in one run, plus a floor:

* ``window``: cost per 1000×16 window of emit (+ normalize), stride 1 so that a
  push of 64 frames emits 64 windows; the floor is ``np.copyto`` of the same
  output bytes.
* ``stream``: one second of frames (750 at 750 Hz, uint8) pushed in the chunk
  sizes a daemon uses (1, 8, 64 frames), window 1000, stride 250 and 1, fused
  fixed normalization; reported as milliseconds of CPU per second of skin data.

Timings are the best of ``--repeats`` runs (timeit's convention: on a shared
machine the minimum is the code, the rest is the neighbours); medians are in
the JSON as well.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any

import numpy as np

from tactedge import preprocess as pp
from tactedge.preprocess import reference as ref

L, T, RATE = 1000, 16, 750
BATCH = 64  # windows per timed push in the per-window measurement


def _time_all(
    fns: Mapping[str, Callable[[], object]], repeats: int
) -> dict[str, tuple[float, float]]:
    """(median, best) seconds of each ``fn()`` over ``repeats`` rounds after a warm-up.

    The candidates take turns within every round, so a noisy neighbour slows them
    alike instead of spoiling one backend's figures.
    """
    for fn in fns.values():
        fn()  # warm: first-touch page faults and caches are not the steady state
    runs: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            runs[k].append(time.perf_counter() - t0)
    return {k: (statistics.median(v), min(v)) for k, v in runs.items()}


def _backends() -> dict[str, Any]:
    out: dict[str, Any] = {"numpy": ref}
    if pp.BACKEND == "c":
        out = {"c": pp, "numpy": ref}
    return out


def _normalizer(mod: Any, mode: str | None) -> Any:
    if mode is None:
        return None
    return mod.Normalizer(np.full(T, 128.0), np.full(T, 40.0), clip=8.0, mode=mode)


def bench_window(repeats: int) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    prime = rng.integers(0, 256, (L - 1, T)).astype(np.uint8)
    chunk = rng.integers(0, 256, (BATCH, T)).astype(np.uint8)
    res: dict[str, Any] = {}
    for mode in (None, "fixed", "zscore"):
        fns: dict[str, Callable[[], object]] = {}
        for name, mod in _backends().items():
            w = mod.Windower(L, 1, T, normalizer=_normalizer(mod, mode))
            w.push(prime)
            fns[name] = partial(w.push, chunk)
        res[mode or "emit"] = {
            name: {"us_per_window": best / BATCH * 1e6, "median_us": med / BATCH * 1e6}
            for name, (med, best) in _time_all(fns, repeats).items()
        }
    # The floor: the same output bytes written by one np.copyto from one cache-hot
    # window, as the emitter copies from its cache-hot ring.
    src = np.broadcast_to(rng.normal(0, 1, (L, T)).astype(np.float32), (BATCH, L, T))
    dst = np.empty((BATCH, L, T), np.float32)
    med, best = _time_all({"memcpy": partial(np.copyto, dst, src)}, repeats)["memcpy"]
    res["memcpy"] = {"us_per_window": best / BATCH * 1e6, "median_us": med / BATCH * 1e6}
    return res


def bench_stream(repeats: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(1)
    prime = rng.integers(0, 256, (L, T)).astype(np.uint8)
    second = rng.integers(0, 256, (RATE, T)).astype(np.uint8)
    rows = []
    for stride in (250, 1):
        for chunk in (1, 8, 64):
            pieces = [second[i : i + chunk] for i in range(0, RATE, chunk)]
            row: dict[str, Any] = {"stride": stride, "chunk": chunk}
            fns: dict[str, Callable[[], object]] = {}
            for name, mod in _backends().items():
                w = mod.Windower(L, stride, T, normalizer=_normalizer(mod, "fixed"))
                w.push(prime)

                def one_second(w: Any = w, pieces: list[Any] = pieces) -> None:
                    for p in pieces:
                        w.push(p)

                fns[name] = one_second
            for name, (med, best) in _time_all(fns, repeats).items():
                row[name] = {"ms_per_s": best * 1e3, "median_ms": med * 1e3}
            rows.append(row)
    return rows


def _ratio(res: dict[str, Any], key: str) -> float | None:
    if "c" not in res:
        return None
    return float(res["numpy"][key] / res["c"][key])


def run(args: argparse.Namespace) -> int:
    repeats = int(args.repeats) if getattr(args, "repeats", None) else 50
    window = bench_window(repeats)
    stream = bench_stream(max(1, repeats // 6))
    floor = window["memcpy"]["us_per_window"]
    for key in ("emit", "fixed", "zscore"):
        window[key]["numpy_over_c"] = _ratio(window[key], "us_per_window")
        if "c" in window[key]:
            window[key]["c_over_memcpy"] = window[key]["c"]["us_per_window"] / floor
    for row in stream:
        row["numpy_over_c"] = _ratio(row, "ms_per_s")
    doc = {
        "backend": pp.BACKEND,
        "window": {"length": L, "taxels": T, "batch": BATCH, "repeats": repeats, **window},
        "stream": {"rate_hz": RATE, "length": L, "normalization": "fixed", "runs": stream},
        "machine": {"python": platform.python_version(), "cpu": platform.processor()
                    or platform.machine(), "numpy": np.__version__},
    }
    if getattr(args, "json", False):
        print(json.dumps(doc, indent=2))
        return 0
    print(f"tactedge bench preprocess  (live backend: {pp.BACKEND}; best of {repeats})")
    print(f"\nper {L}×{T} window, emit + normalize, {BATCH} windows per push (stride 1)")
    print(f"  {'mode':<8}{'C µs':>10}{'numpy µs':>12}{'numpy/C':>10}{'C/memcpy':>10}")
    for key in ("emit", "fixed", "zscore"):
        r = window[key]
        c = r.get("c", {}).get("us_per_window", float("nan"))
        ratio = r["numpy_over_c"] or float("nan")
        print(f"  {key:<8}{c:>10.2f}{r['numpy']['us_per_window']:>12.2f}{ratio:>9.1f}×"
              f"{r.get('c_over_memcpy', float('nan')):>9.2f}×")
    print(f"  {'memcpy':<8}{floor:>10.2f}   (np.copyto of the same bytes: the floor)")
    print(f"\none second of frames ({RATE} × uint8[{T}]), window {L}, fixed normalization")
    print(f"  {'stride':>6}{'chunk':>7}{'C ms/s':>10}{'numpy ms/s':>12}{'numpy/C':>10}")
    for row in stream:
        c = row.get("c", {}).get("ms_per_s", float("nan"))
        ratio = row["numpy_over_c"] or float("nan")
        print(f"  {row['stride']:>6}{row['chunk']:>7}{c:>10.2f}{row['numpy']['ms_per_s']:>12.2f}"
              f"{ratio:>9.1f}×")
    return 0
