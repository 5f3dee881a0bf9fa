"""Training with freed memory kept against glibc's defaults, side by side, per method.

    python -m tactedge.bench.heap [--epochs 1] [--rounds 2] [--json]

For each of the supervised run (``tactedge train``, the "none" of Table II) and the
three pretraining methods, the same short run on a small synthetic skin twice per
round, once with ``TACTEDGE_KEEP_FREED_MEMORY=0`` (glibc unmaps every large block
on free) and once with the default (``tactedge._heap.keep_freed_memory``), in
alternating order (A B, then B A). Each run is its own process; its CPU time,
kernel time, page faults and peak RSS come from ``wait4``. Printed: medians per
method, the ratio of the fit times, and whether both settings wrote the same
weights bit for bit (they must: only where blocks come from changes).

Other work on the machine slows both settings alike; the ratio is the figure.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from tactedge._heap import KEEP_ENV
from tactedge.machine import cpu_label
from tactedge.runtime.integrity import file_sha256

METHODS = ("none", "ae", "mae", "jepa")


def _command(method: str, data: Path, out: Path, epochs: int) -> list[str]:
    exe = [sys.executable, "-m", "tactedge"]
    common = ["--data", str(data), "--out", str(out), "--profile", "cpu", "--epochs",
              str(epochs), "--threads", "1", "--force", "--quiet"]
    if method == "none":
        return [*exe, "train", "--split", "full", *common]
    return [*exe, "pretrain", "--method", method, "--unlabelled", *common]


def _run(method: str, data: Path, out: Path, epochs: int, keep: bool, log: Path
         ) -> dict[str, Any]:
    cmd = _command(method, data, out, epochs)
    env = {**os.environ, KEEP_ENV: "1" if keep else "0"}
    with open(log, "wb") as f:  # a file, not a pipe: wait4 reaps the child itself
        proc = subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(proc.pid, 0)
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({code}):\n{log.read_text()[-2000:]}")
    timing = json.loads((out / "config.json").read_text())["timing"]
    return {"fit_s": float(timing["fit_seconds"]), "freed_memory": timing["freed_memory"],
            "ru": ru}


def _weights(out: Path) -> str:
    name = "model.pt" if (out / "model.pt").exists() else "encoder.pt"
    return file_sha256(out / name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=2, help="A/B pairs per method")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    methods = [m for m in args.methods.split(",") if m]
    rows: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "skin.tds"
        subprocess.run([sys.executable, "-m", "tactedge", "data", "synth", "--out", str(data),
                        "--materials", "6", "--per-class", "60"], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for method in methods:
            runs: dict[bool, list[dict[str, Any]]] = {False: [], True: []}
            digests: dict[bool, set[str]] = {False: set(), True: set()}
            for r in range(args.rounds):
                for keep in ((False, True) if r % 2 == 0 else (True, False)):
                    out = Path(tmp) / f"{method}-{int(keep)}"
                    res = _run(method, data, out, args.epochs, keep, Path(tmp) / "log")
                    runs[keep].append(res)
                    digests[keep].add(_weights(out))
            rows[method] = {("kept" if keep else "returned"): _summary(rs)
                            for keep, rs in runs.items()}
            rows[method]["fit_ratio"] = round(
                rows[method]["returned"]["fit_s"] / rows[method]["kept"]["fit_s"], 2)
            rows[method]["same_weights"] = (len(digests[False]) == 1
                                            and digests[False] == digests[True])
            rows[method]["recorded"] = sorted({str(r["freed_memory"]) for rs in runs.values()
                                               for r in rs})
    doc = {"cpu": cpu_label(), "load_avg_1m": os.getloadavg()[0], "epochs": args.epochs,
           "rounds": args.rounds, "methods": rows}
    if args.json:
        print(json.dumps(doc, indent=2))
        return
    print(f"{doc['cpu']}, load {doc['load_avg_1m']:.2f}; {args.epochs} epoch(s) of the cpu "
          f"profile on 360 samples, {args.rounds} run(s) per setting, medians")
    print(f"{'method':7s} {'freed':9s} {'fit s':>7s} {'user s':>7s} {'sys s':>7s} "
          f"{'faults':>9s} {'peak RSS':>9s}")
    for method, row in rows.items():
        for key in ("returned", "kept"):
            s = row[key]
            print(f"{method:7s} {key:9s} {s['fit_s']:7.1f} {s['user_s']:7.1f} {s['sys_s']:7.1f} "
                  f"{s['minflt']:9d} {s['maxrss_mb']:7.0f}MB")
        print(f"{method:7s} fit time returned/kept {row['fit_ratio']:.2f}x; same weights bit "
              f"for bit: {'yes' if row['same_weights'] else 'NO'}")


def _summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    med = statistics.median
    return {"fit_s": round(med(r["fit_s"] for r in runs), 2),
            "user_s": round(med(r["ru"].ru_utime for r in runs), 2),
            "sys_s": round(med(r["ru"].ru_stime for r in runs), 2),
            "minflt": int(med(r["ru"].ru_minflt for r in runs)),
            "maxrss_mb": round(med(r["ru"].ru_maxrss for r in runs) / 1024, 1)}


if __name__ == "__main__":
    main()
