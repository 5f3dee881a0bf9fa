"""``tactedge ros`` measured against the daemon's own socket, side by side in one run.

    python -m tactedge.bench.ros_bridge latency --seconds 120   # overhead and CPU
    python -m tactedge.bench.ros_bridge soak --seconds 600 --restarts 10
    python -m tactedge.bench.ros_bridge unplug --unplugs 5

One daemon on a real-time ``sim://`` skin (750 Hz, stride 75 by default) and one bridge,
as processes; a socket client (``DaemonClient``, its own process) and, in this one, a
ROS 2 subscriber of the bridge's predictions both time every prediction from the same
origin, the daemon's ``t_host`` (CLOCK_MONOTONIC when the window's last frame arrived),
so the difference is what the bridge adds. ROS traffic stays on the loopback
(:func:`tactedge.ros.localhost.localhost_env`).

- ``latency``: p50/p99 of both paths, the paired per-window difference, the bridge's
  CPU (% of one core, from /proc), predictions lost on each path (by ``seq``).
- ``soak``: the daemon restarted ``--restarts`` times; per daemon, every ``seq`` from
  the first the bridge delivered to the last the daemon sent must reach the subscriber
  (what a daemon publishes before the bridge has reconnected is the restart's gap,
  counted apart).
- ``frames``: the cost of ``--frames``: the bridge's and the daemon's CPU with a bridge
  without, then with the raw frames, half of ``--seconds`` each, on one daemon.
- ``unplug``: the skin unplugged (sim faults) ``--unplugs`` times; seconds from each
  unplug to ERROR on /diagnostics, and from its return to OK.
"""

from __future__ import annotations

import argparse
import calendar
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import String

from tactedge.errors import DaemonError
from tactedge.ros.localhost import localhost_env
from tactedge.ros.node import DIAGNOSTICS_QOS, PREDICTIONS_QOS

NS = "/bench"


def start_daemon(tmp: Path, sock: Path, source: str, stride: int, period: float
                 ) -> subprocess.Popen[bytes]:
    argv = [sys.executable, "-m", "tactedge", "daemon", "--socket", str(sock), "--source",
            source, "--stride", str(stride), "--status-period", str(period),
            "--log-format", "json"]
    log = open(tmp / "daemon.log", "ab")  # noqa: SIM115 - lives as long as the process
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=log)
    end = time.monotonic() + 60
    while not sock.exists():  # a start guard only; the clients below reconnect anyway
        if proc.poll() is not None or time.monotonic() > end:
            raise SystemExit(f"daemon did not start: {(tmp / 'daemon.log').read_text()[-2000:]}")
        time.sleep(0.05)
    return proc


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Sink:
    """Both paths' predictions: (pid, seq) -> latency (ms), per path."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.socket: dict[tuple[int, int], float] = {}
        self.socket_t: dict[tuple[int, int], float] = {}
        self.ros: dict[tuple[int, int], float] = {}
        self.diagnostics: list[tuple[float, int, str]] = []  # (Unix time, level, message)
        self.ros_t: dict[tuple[int, int], float] = {}


# The socket path runs in its own process: in this one it would share the GIL with the
# ROS executor, and each would wait for the other's switch interval (5 ms).
SOCKET_CLIENT = """
import sys, time
from tactedge.daemon.client import DaemonClient
out = open(sys.argv[2], "w", buffering=1)
with DaemonClient(sys.argv[1], events=["prediction"]) as client:
    pid = client.hello["pid"]
    for ev in client.events():
        now = time.monotonic()
        if ev.get("event") == "hello":
            pid = ev["pid"]
        elif ev.get("event") == "prediction":
            out.write(f"{pid} {ev['seq']} {(now - ev['t_host']) * 1e3:.6f} {ev['t_host']}\\n")
"""


def read_socket_log(path: Path, sink: Sink) -> None:
    for line in path.read_text().splitlines():
        pid, seq, ms, t_host = line.split()
        sink.socket[(int(pid), int(seq))] = float(ms)
        sink.socket_t[(int(pid), int(seq))] = float(t_host)


def ros_node(sink: Sink) -> tuple[Node, rclpy.Context]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = Node("bench_listener", context=ctx)

    def pred(msg: String) -> None:
        now = time.monotonic()
        p = json.loads(msg.data)
        with sink.lock:
            sink.ros[(p["daemon_pid"], p["seq"])] = (now - p["t_host"]) * 1e3
            sink.ros_t[(p["daemon_pid"], p["seq"])] = p["t_host"]

    def diag(msg: DiagnosticArray) -> None:
        for s in msg.status:
            if s.name.startswith(NS + "/"):
                sink.diagnostics.append((time.time(), s.level[0], s.message))

    node.create_subscription(String, f"{NS}/predictions", pred, PREDICTIONS_QOS)
    node.create_subscription(DiagnosticArray, "/diagnostics", diag, DIAGNOSTICS_QOS)
    return node, ctx


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", choices=("latency", "soak", "unplug", "frames"))
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--restarts", type=int, default=10)
    ap.add_argument("--unplugs", type=int, default=5)
    ap.add_argument("--spacing", type=int, default=4000, help="reports between unplugs")
    ap.add_argument("--stride", type=int, default=75)
    ap.add_argument("--rate", type=float, default=750.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-ros-"))
    os.environ.update(localhost_env(tmp))
    sock = tmp / "d.sock"
    source = f"sim://?material=3&seed=1&rate={args.rate:g}"
    downtime = 1.5
    if args.mode == "unplug":  # unplugs spaced by --spacing reports; the gaps are found below
        at = ",".join(f"unplug@{args.spacing * (k + 1)}" for k in range(args.unplugs))
        source += f"&faults={at}&downtime={downtime}"
    period = 1.0
    daemon = start_daemon(tmp, sock, source, args.stride, period)
    bridge_log = open(tmp / "bridge.log", "wb")  # noqa: SIM115

    def start_bridge(*extra: str) -> subprocess.Popen[bytes]:
        return subprocess.Popen([sys.executable, "-m", "tactedge", "ros", str(sock),
                                 "--namespace", NS, *extra], stdout=subprocess.DEVNULL,
                                stderr=bridge_log)

    bridge = start_bridge()
    sink = Sink()
    socket_log = tmp / "socket.txt"
    reader = subprocess.Popen([sys.executable, "-c", SOCKET_CLIENT, str(sock), str(socket_log)])
    node, ctx = ros_node(sink)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    def spin() -> None:
        with contextlib.suppress(ExternalShutdownException):
            while ctx.ok():
                ex.spin_once(0.05)

    spinning = threading.Thread(target=spin, daemon=True)
    spinning.start()

    # warm-up: both paths deliver before the clock starts
    end = time.monotonic() + 60
    while not (sink.ros and socket_log.exists() and socket_log.stat().st_size) \
            and time.monotonic() < end:
        time.sleep(0.1)
    t0, c0 = time.monotonic(), cpu_seconds(bridge.pid)
    pids = [daemon.pid]
    restart_at = [t0 + args.seconds * (k + 1) / (args.restarts + 1)
                  for k in range(args.restarts)] if args.mode == "soak" else []
    phases: list[dict[str, Any]] = []
    if args.mode == "frames":  # the same daemon: a bridge without frames, then one with them
        for name, extra in (("without --frames", ()), ("with --frames", ("--frames",))):
            if extra:
                bridge.send_signal(signal.SIGINT)
                bridge.wait(30)
                bridge = start_bridge(*extra)
                time.sleep(5.0)  # its start (imports, discovery) is not its running cost
            b0, d0, w0 = cpu_seconds(bridge.pid), cpu_seconds(daemon.pid), time.monotonic()
            time.sleep(args.seconds / 2)
            w = time.monotonic() - w0
            phases.append({"bridge": name,
                           "bridge_cpu_percent_of_core": round(100 * (cpu_seconds(bridge.pid)
                                                                      - b0) / w, 2),
                           "daemon_cpu_percent_of_core": round(100 * (cpu_seconds(daemon.pid)
                                                                      - d0) / w, 2)})
        c0 = cpu_seconds(bridge.pid)
    while args.mode != "frames" and time.monotonic() - t0 < args.seconds:
        if restart_at and time.monotonic() >= restart_at[0]:
            restart_at.pop(0)
            daemon.send_signal(signal.SIGTERM)
            daemon.wait(30)
            daemon = start_daemon(tmp, sock, source, args.stride, period)
            pids.append(daemon.pid)
        time.sleep(0.05)
    wall, cpu = time.monotonic() - t0, cpu_seconds(bridge.pid) - c0
    daemon.send_signal(signal.SIGTERM)
    daemon.wait(30)
    drain_until = time.monotonic() + 30  # the last lines in flight: until 2 s bring nothing
    count, quiet_since = -1, time.monotonic()
    while time.monotonic() < drain_until and time.monotonic() - quiet_since < 2.0:
        if len(sink.ros) != count:
            count, quiet_since = len(sink.ros), time.monotonic()
        time.sleep(0.1)
    reader.terminate()
    reader.wait(30)
    read_socket_log(socket_log, sink)
    # the same span on both paths: windows that ended after the warm-up
    # (whenever they arrived: a window made before t0 may arrive after it)
    sink.socket = {k: v for k, v in sink.socket.items() if sink.socket_t[k] >= t0}
    with sink.lock:
        sink.ros = {k: v for k, v in sink.ros.items() if sink.ros_t[k] >= t0}
    bridge.send_signal(signal.SIGTERM)
    bridge_rc = bridge.wait(30)
    ctx.try_shutdown()

    with sink.lock:
        sock_lat, ros_lat = dict(sink.socket), dict(sink.ros)
    out: dict[str, Any] = {"mode": args.mode, "seconds": round(wall, 1), "stride": args.stride,
                           "rate_hz": args.rate, "bridge_exit": bridge_rc,
                           "bridge_cpu_percent_of_core": round(100 * cpu / wall, 2)}
    both = sorted(set(sock_lat) & set(ros_lat))
    diff = [ros_lat[k] - sock_lat[k] for k in both]
    out["socket_ms"] = {"n": len(sock_lat), "p50": pct(list(sock_lat.values()), 50),
                        "p99": pct(list(sock_lat.values()), 99)}
    out["ros_ms"] = {"n": len(ros_lat), "p50": pct(list(ros_lat.values()), 50),
                     "p99": pct(list(ros_lat.values()), 99)}
    out["p99_beyond_socket_ms"] = out["ros_ms"]["p99"] - out["socket_ms"]["p99"]
    out["paired_diff_ms"] = {"n": len(diff), "p50": pct(diff, 50), "p99": pct(diff, 99)}
    per_daemon: list[dict[str, Any]] = []
    for pid in pids:
        ros_seqs = sorted(s for p, s in ros_lat if p == pid)
        sock_seqs = sorted(s for p, s in sock_lat if p == pid)
        if not ros_seqs:
            per_daemon.append({"pid": pid, "ros": 0})
            continue
        last = max(ros_seqs[-1], sock_seqs[-1] if sock_seqs else 0)
        expected = set(range(ros_seqs[0], last + 1))
        missing = sorted(expected - set(ros_seqs))
        per_daemon.append({"pid": pid, "first_seq": ros_seqs[0], "last_seq": last,
                           "received": len(ros_seqs), "lost": len(missing),
                           "missing": missing[:20], "before_reconnect": ros_seqs[0] - 1})
    out["daemons"] = per_daemon
    out["frames_phases"] = phases
    out["lost_total"] = sum(d.get("lost", 0) for d in per_daemon)
    if args.mode == "unplug":
        out["diagnostics"] = unplug_delays(tmp / "daemon.log", sink.diagnostics, downtime)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"{args.mode}: {out['seconds']} s, {args.rate:g} Hz, stride {args.stride}; "
              f"bridge CPU {out['bridge_cpu_percent_of_core']} % of a core; exit {bridge_rc}")
        for name in ("socket_ms", "ros_ms", "paired_diff_ms"):
            d = out[name]
            print(f"  {name:<15} n={d['n']:<6} p50={d['p50']:.3f}  p99={d['p99']:.3f}")
        print(f"  ROS p99 beyond the socket client's: {out['p99_beyond_socket_ms']:.3f} ms")
        for d in per_daemon:
            if d.get("lost"):
                print(f"  daemon {d['pid']}: seqs {d['first_seq']}..{d['last_seq']}, missing "
                      f"{d['missing']}")
        print(f"  lost by seq (bridge path): {out['lost_total']} over {len(pids)} daemons; "
              f"before the bridge reconnected: "
              f"{[d.get('before_reconnect') for d in per_daemon]}")
        if phases:
            print("  (frames: the bridge is replaced halfway, so its gap is in the loss above)")
        for ph in phases:
            print(f"  bridge {ph['bridge']:<17} bridge CPU {ph['bridge_cpu_percent_of_core']} %"
                  f", daemon CPU {ph['daemon_cpu_percent_of_core']} % of a core")
        if "diagnostics" in out:
            print(f"  unplugs: {out['diagnostics']['unplugs']}")
            print(f"  unplug -> ERROR (s): {out['diagnostics']['to_error_s']}")
            print(f"  return -> OK (s):    {out['diagnostics']['to_ok_s']}")
    return 0


def unplug_delays(daemon_log: Path, diags: list[tuple[float, int, str]],
                  downtime: float) -> dict[str, Any]:
    """Seconds from each unplug to ERROR on /diagnostics, and from the skin's return to OK.

    The unplug's time is the daemon's log record of it: the emulated skin vanishes inside
    the daemon's read, so that record is the unplug itself. The return is ``downtime``
    later (when the emulated skin is back; the daemon notices within its reconnect
    backoff, which the figure includes)."""
    unplugs = []
    for line in daemon_log.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if "the skin is unplugged" in rec.get("message", ""):
            t = calendar.timegm(time.strptime(rec["time"][:19], "%Y-%m-%dT%H:%M:%S"))
            unplugs.append(t + float("0." + rec["time"][20:23]))
    to_error, to_ok = [], []
    for u in unplugs:
        err = next((t for t, lvl, _ in diags if t > u and lvl == 2), None)
        back = u + downtime
        ok = next((t for t, lvl, _ in diags if t > back and lvl == 0), None)
        if err is not None:
            to_error.append(round(err - u, 3))
        if ok is not None:
            to_ok.append(round(ok - back, 3))
    return {"unplugs": len(unplugs), "to_error_s": to_error, "to_ok_s": to_ok}


if __name__ == "__main__":
    try:
        sys.exit(main())
    except DaemonError as exc:
        sys.exit(f"error: {exc}")
