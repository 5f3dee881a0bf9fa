"""Start-to-READY, SIGTERM-to-exit (under load, with stalled clients) and idle CPU of the daemon.

    python scripts/daemon_timings.py [--runs 5] [--cpu-seconds 30] [--json]

Runs `tactedge daemon` as a process through the tests' harness (a fake notify
socket: READY is the datagram, not a guess) with the shipped model on sim://.
Figures are wall-clock on this machine; print `lscpu` beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from daemon_harness import Daemon  # noqa: E402

REAL_TIME = "sim://?material=3&seed=1"
FLAT_OUT = "sim://?material=3&seed=1&speed=max"
SILENT = "sim://?faults=unplug@0&downtime=1e9"


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def start_to_ready(tmp: Path) -> float:
    d = Daemon(tmp, "--source", REAL_TIME)
    t = time.monotonic() - d.t_start
    d.stop()
    return t


def sigterm_to_exit(tmp: Path, stalled: bool) -> float:
    d = Daemon(tmp, "--source", FLAT_OUT, "--stall-timeout", "600", "--status-period", "0.2")
    readers = [d.client() for _ in range(3)]
    for r in readers:
        r.until(lambda e: e["event"] == "prediction")
    if stalled:  # one more that never reads; wait until the daemon is dropping its events
        d.client(rcvbuf=4096).send('subscribe {"probabilities": true}')
        w = d.client()
        w.send('subscribe {"events": ["status"]}')
        w.until(lambda e: e["event"] == "status" and e["clients"]["dropped_events"] > 0)
    t0 = time.monotonic()
    d.signal(signal.SIGTERM)
    rc = d.wait()
    dt = time.monotonic() - t0
    if rc != 0 or d.socket.exists():
        raise SystemExit(f"daemon exited {rc}, socket left: {d.socket.exists()}")
    return dt


def cpu_share(tmp: Path, url: str, seconds: float) -> float:
    d = Daemon(tmp, "--source", url)
    time.sleep(2.0)
    c0, t0 = _cpu_seconds(d.proc.pid), time.monotonic()
    time.sleep(seconds)
    c1, t1 = _cpu_seconds(d.proc.pid), time.monotonic()
    d.stop()
    return 100.0 * (c1 - c0) / (t1 - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--cpu-seconds", type=float, default=30.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    def fresh() -> Path:
        return Path(tempfile.mkdtemp(prefix="tactedge-timings-"))

    out = {
        "start_to_ready_s": [start_to_ready(fresh()) for _ in range(args.runs)],
        "sigterm_to_exit_s": [sigterm_to_exit(fresh(), False) for _ in range(args.runs)],
        "sigterm_to_exit_stalled_s": [sigterm_to_exit(fresh(), True) for _ in range(args.runs)],
        "cpu_percent_silent_skin": cpu_share(fresh(), SILENT, args.cpu_seconds),
        "cpu_percent_real_time": cpu_share(fresh(), REAL_TIME, args.cpu_seconds),
    }
    if args.json:
        print(json.dumps(out))
        return
    for key, value in out.items():
        if isinstance(value, list):
            print(f"{key:28} {' '.join(f'{v:.3f}' for v in value)}  "
                  f"(median {statistics.median(value):.3f}, max {max(value):.3f})")
        else:
            print(f"{key:28} {value:.2f} % of one core")


if __name__ == "__main__":
    main()
