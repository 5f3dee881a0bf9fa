"""The daemon's real-time latency, two source trees side by side (A/B), in one run.

    python -m tactedge.bench.daemon_ab [--seconds 60] [--rounds 3] [--json] TREE_A TREE_B

Each TREE is a tactedge checkout with its C core built in place (``pip install -e .``
there, or ``git worktree add /tmp/old <commit>`` and a build). Rounds alternate the
order (A B, B A, ...); each phase starts ``python -m tactedge daemon`` with that tree
as its working directory (so that tree's code runs) on the ``tactedge bench daemon``
source (sim:// at 750 Hz, stride 75) and reads its predictions with this process's
client, the same for both. Samples are pooled per tree over the rounds. Besides the
goal's figure (end-to-end p99 minus inference p99) it prints the per-window parts,
which a loaded machine disturbs less: before ready (decode … softmax), after ready
(event, socket, client) and the end to end of windows not in contact (no inference).
Print ``uptime`` and the CPU model beside the figures (the JSON carries both).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from tactedge.bench import daemon as bench

URL = f"sim://?rate={bench.RATE}&seed=1&material=5"


def _phase(d: Any, seconds: float, rec: dict[str, list[float]]) -> None:
    got, _ = bench.read_predictions(d, seconds)
    rec["e2e"] += got.e2e
    rec["inf"] += got.infer
    rec["int"] += got.internal
    rec["idle"] += got.idle
    rec["cpu"].append(got.cpu_s)
    rec["wall"].append(got.wall_s)


def _pcts(x: list[float]) -> dict[str, float | None]:
    if not x:
        return {"p50": None, "p99": None}
    p50, p99 = np.percentile(x, [50, 99])
    return {"p50": round(float(p50), 4), "p99": round(float(p99), 4)}


def _summary(rec: dict[str, list[float]]) -> dict[str, Any]:
    e2e, inf, ready = rec["e2e"], rec["inf"], rec["int"]
    out: dict[str, Any] = {
        "classified": len(e2e), "not_in_contact": len(rec["idle"]),
        "e2e_ms": _pcts(e2e), "inference_ms": _pcts(inf),
        "before_ready_ms": _pcts([a - b for a, b in zip(ready, inf, strict=True)]),
        "after_ready_ms": _pcts([a - b for a, b in zip(e2e, ready, strict=True)]),
        "overhead_per_window_ms": _pcts([a - b for a, b in zip(e2e, inf, strict=True)]),
        "e2e_not_in_contact_ms": _pcts(rec["idle"]),
        "cpu_share": round(sum(rec["cpu"]) / sum(rec["wall"]), 4) if rec["wall"] else None,
    }
    if e2e:
        out["overhead_ms"] = {q: round(out["e2e_ms"][q] - out["inference_ms"][q], 4)
                              for q in ("p50", "p99")}
    return out


def measure(trees: list[Path], seconds: float, rounds: int) -> dict[str, Any]:
    keys = ("e2e", "inf", "int", "idle", "cpu", "wall")
    pool: dict[str, dict[str, list[float]]] = {str(t): {k: [] for k in keys} for t in trees}
    loads = [round(os.getloadavg()[0], 2)]
    here = Path.cwd()
    with tempfile.TemporaryDirectory(prefix="tactedge-ab-") as tmp:
        try:
            for r in range(rounds):
                for i, t in enumerate(trees if r % 2 == 0 else trees[::-1]):
                    os.chdir(t)
                    d = bench._start(Path(tmp), f"r{r}t{i}", URL, [], 30.0)
                    try:
                        _phase(d, seconds, pool[str(t)])
                    finally:
                        bench._stop(d)
                    loads.append(round(os.getloadavg()[0], 2))
        finally:
            os.chdir(here)
    return {"cpu": bench.cpu_label(), "cores": os.cpu_count(), "load_avg_1m": loads,
            "source": URL, "seconds_per_phase": seconds, "rounds": rounds,
            "trees": {str(t): _summary(pool[str(t)]) for t in trees}}


def _table(doc: dict[str, Any]) -> str:
    lines = [f"daemon A/B: {doc['source']}, {doc['rounds']} rounds x {doc['seconds_per_phase']:g}"
             f" s per tree; {doc['cpu']}, {doc['cores']} cores, load {doc['load_avg_1m']}"]
    for tree, v in doc["trees"].items():
        lines.append(f"{tree}: {v['classified']} classified, {v['not_in_contact']} not in "
                     f"contact, CPU {100 * (v['cpu_share'] or 0):.2f} % of one core")
        for key in ("e2e_ms", "inference_ms", "overhead_ms", "overhead_per_window_ms",
                    "before_ready_ms", "after_ready_ms", "e2e_not_in_contact_ms"):
            q = v.get(key, {"p50": None, "p99": None})
            fmt = [("n/a" if q[k] is None else f"{q[k]:.3f}") for k in ("p50", "p99")]
            lines.append(f"  {key[:-3]:24s} p50 {fmt[0]:>7s}  p99 {fmt[1]:>7s} ms")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trees", nargs=2, type=Path, help="two tactedge source trees, built")
    ap.add_argument("--seconds", type=float, default=60.0, help="per phase")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    trees = [t.absolute() for t in args.trees]
    for t in trees:
        if not (t / "tactedge" / "__init__.py").is_file():
            ap.error(f"{t} is not a tactedge source tree")
    doc = measure(trees, args.seconds, args.rounds)
    print(json.dumps(doc, indent=2) if args.json else _table(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
