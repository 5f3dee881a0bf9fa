"""``tactedge bench daemon [--json]``: the real daemon process, a real client, one run.

Three processes are measured side by side on the same machine:

* ``real time`` — ``tactedge daemon`` on ``sim://`` at 750 Hz with stride 75 (a
  decision every 100 ms), a client on its socket subscribed to predictions.
  End-to-end latency of each prediction: ``CLOCK_MONOTONIC`` when the client has
  read and parsed the JSON line, minus the event's ``t_host`` (the host time the
  window's last frame left the source, ``FrameBatch.t_host``; both processes
  read the same system-wide clock). Beside it the model's own ``inference_ms``
  from the same events, and their difference at p50 and p99: what the daemon
  (decoding, windowing, the gate, JSON, the socket, the client's wake-up) adds.
  CPU share of one core: ``utime + stime`` of the daemon from ``/proc/PID/stat``
  over the measured wall time (after READY); peak RSS: ``VmHWM``; start to
  ``READY=1`` on a fake ``NOTIFY_SOCKET`` (a datagram socket of this process);
  torch / onnx: whether any of their shared objects is mapped in the daemon
  (``import torch`` / ``import onnx`` load them; onnxruntime is not onnx).
* ``sim alone`` — the same ``sim://`` source read by a bare loop in another
  process (for up to 30 s): the simulated skin's own CPU cost, which a real
  skin does not have, reported apart and subtracted for the CPU goal.
* ``flat out`` — the daemon on ``sim://?speed=max``: windows per second and CPU
  when the source never waits (a throughput figure, not a latency one).

Tests run it with short durations; the figures in ``docs/daemon.md`` come from
the default ones.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tactedge.errors import ConfigError
from tactedge.machine import cpu_label

__all__ = ["GOALS", "measure", "run"]

RATE, STRIDE = 750, 75
GOALS = {"overhead_p99_ms": 0.3, "cpu_share": 0.08, "peak_rss_mb": 150.0, "ready_s": 1.5}
# beside busy competitors (--load), under the unit's scheduling
LOADED_OVERHEAD_P99_MS = 1.0
_FORBIDDEN = ("/torch/", "/onnx/")  # site-packages folders of torch and of the onnx package


@dataclass
class _Daemon:
    proc: subprocess.Popen[bytes]
    sock_path: Path
    ready_s: float | None
    log_path: Path
    notify: list[str] = field(default_factory=list)


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        rest = f.read().rsplit(")", 1)[1].split()
    # fields 14 and 15 (utime, stime) of proc(5); rest[0] is field 3
    return (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")


def _status_kb(pid: int, key: str) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return -1


def _forbidden_mapped(pid: int) -> list[str]:
    with open(f"/proc/{pid}/maps") as f:
        paths = {line.split(None, 5)[-1].strip() for line in f if "/" in line}
    return sorted(p for p in paths if any(b in p for b in _FORBIDDEN))


def _start(tmp: Path, name: str, source: str, extra: list[str], timeout: float) -> _Daemon:
    """Start ``tactedge daemon``; wait for READY=1 on a fake notify socket."""
    notify_path = tmp / f"{name}.notify"
    sock_path = tmp / f"{name}.sock"
    log_path = tmp / f"{name}.log"
    nsock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    nsock.bind(str(notify_path))
    env = {**os.environ, "NOTIFY_SOCKET": str(notify_path)}
    env.pop("WATCHDOG_USEC", None)
    cmd = [sys.executable, "-m", "tactedge", "daemon", "--source", source,
           "--socket", str(sock_path), "--stride", str(STRIDE), *extra]
    log = open(log_path, "wb")  # noqa: SIM115 - the daemon writes it until it exits
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=log,
                            stderr=subprocess.STDOUT)
    log.close()
    messages: list[str] = []
    ready: float | None = None
    nsock.settimeout(0.05)
    try:
        while ready is None and time.monotonic() - t0 < timeout:
            if proc.poll() is not None:
                break
            try:
                msg = nsock.recv(4096).decode("utf-8", "replace")
            except TimeoutError:
                continue
            messages.append(msg)
            if "READY=1" in msg.split("\n"):
                ready = time.monotonic() - t0
    finally:
        nsock.close()
        notify_path.unlink(missing_ok=True)
    d = _Daemon(proc, sock_path, ready, log_path, messages)
    if ready is None:
        _stop(d)
        raise ConfigError(f"the daemon did not become READY within {timeout:g} s; its log:\n"
                          + log_path.read_text(errors="replace")[-2000:])
    return d


def _scheduling(pid: int) -> dict[str, Any]:
    """The daemon's main thread's policy and real-time priority, read from /proc
    (man 5 proc: stat fields 41 and 40)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return {"policy": {0: "other", 1: "fifo", 2: "rr"}.get(int(fields[38]), fields[38]),
            "priority": int(fields[37])}


def _consumer_realtime(priority: int) -> str:
    """This (the client's) thread under SCHED_FIFO ``priority``, or back under SCHED_OTHER
    for 0; what it runs under (``"other"`` where this process may not take FIFO)."""
    try:
        if priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            return "fifo"
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    return "other"


def _stop(d: _Daemon) -> int:
    if d.proc.poll() is None:
        d.proc.terminate()
        try:
            d.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            d.proc.kill()
            d.proc.wait()
    return int(d.proc.returncode)


def _connect(path: Path) -> tuple[socket.socket, Any, dict[str, Any]]:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(path))
    f = s.makefile("rb")
    hello = json.loads(f.readline())
    s.sendall(b'{"request":"subscribe","events":["prediction"],"probabilities":false}\n')
    return s, f, hello


def _pct(x: list[float], q: float) -> float | None:
    return round(float(np.percentile(x, q)), 4) if x else None


@dataclass
class Samples:
    """What one client read from a running daemon: per window, in ms (and CPU seconds)."""

    e2e: list[float] = field(default_factory=list)  # classified: client receipt - t_host
    infer: list[float] = field(default_factory=list)  # their inference_ms
    internal: list[float] = field(default_factory=list)  # their latency_ms (ready - arrival)
    idle: list[float] = field(default_factory=list)  # not in contact: end to end
    events: int = 0
    cpu_s: float = 0.0
    wall_s: float = 0.0


def read_predictions(d: _Daemon, seconds: float) -> tuple[Samples, dict[str, Any]]:
    """Read prediction events for ``seconds`` (``hello`` too); CPU and wall from the first
    event on, so the samples are of the steady state."""
    s, f, hello = _connect(d.sock_path)
    out = Samples()
    cpu0 = wall0 = None
    s.settimeout(5.0)
    try:
        while True:
            line = f.readline()
            now = time.monotonic()
            if not line:
                raise ConfigError("the daemon closed the connection during the benchmark")
            ev = json.loads(line)
            if ev.get("event") != "prediction":
                continue
            if cpu0 is None or wall0 is None:  # the clock starts at the first prediction
                cpu0, wall0 = _cpu_seconds(d.proc.pid), now
                continue
            out.events += 1
            ms = (now - float(ev["t_host"])) * 1e3
            if ev.get("label") is None:
                out.idle.append(ms)
            else:
                out.e2e.append(ms)
                out.infer.append(float(ev["inference_ms"]))
                out.internal.append(float(ev["latency_ms"]))
            if now - wall0 >= seconds:
                break
        out.cpu_s, out.wall_s = _cpu_seconds(d.proc.pid) - cpu0, time.monotonic() - wall0
    finally:
        s.close()
    return out, hello


def _phase(d: _Daemon, seconds: float) -> dict[str, Any]:
    """Read predictions for ``seconds``; CPU and wall from the first event on."""
    got, hello = read_predictions(d, seconds)
    e2e, e2e_idle, infer, internal = got.e2e, got.idle, got.infer, got.internal
    e2e_all = e2e + e2e_idle
    n_events, classified = got.events, len(e2e)
    wall = got.wall_s
    out: dict[str, Any] = {
        "seconds": round(wall, 2),
        "events": n_events,
        "events_per_s": round(n_events / wall, 2),
        "classified": classified,
        "cpu_s": round(got.cpu_s, 3),
        "cpu_share": round(got.cpu_s / wall, 4),
        "e2e_ms": {"p50": _pct(e2e, 50), "p99": _pct(e2e, 99), "max": _pct(e2e, 100)},
        "e2e_all_windows_ms": {"p50": _pct(e2e_all, 50), "p99": _pct(e2e_all, 99)},
        "e2e_no_contact_ms": {"p50": _pct(e2e_idle, 50), "p99": _pct(e2e_idle, 99)},
        "inference_ms": {"p50": _pct(infer, 50), "p99": _pct(infer, 99)},
        "in_daemon_ms": {"p50": _pct(internal, 50), "p99": _pct(internal, 99)},
        "model": hello.get("model", {}).get("digest") if isinstance(hello, dict) else None,
    }
    if e2e:
        out["overhead_ms"] = {
            q: round(out["e2e_ms"][q] - out["inference_ms"][q], 4) for q in ("p50", "p99")
        }
        # where it goes, per window: before the prediction is ready (decode, window, gate,
        # softmax) and after it (JSON, the socket, the client's wake-up); inference_ms is
        # the model call alone (the softmax after it counts as overhead)
        before = [a - b for a, b in zip(internal, infer, strict=True)]
        after = [a - b for a, b in zip(e2e, internal, strict=True)]
        out["before_ready_ms"] = {"p50": _pct(before, 50), "p99": _pct(before, 99)}
        out["after_ready_ms"] = {"p50": _pct(after, 50), "p99": _pct(after, 99)}
        # the goal's figure is a difference of two p99s (of ~140 windows a minute: each
        # p99 is about the second largest); the overhead of each window itself is steadier
        own = [a - b for a, b in zip(e2e, infer, strict=True)]
        out["overhead_per_window_ms"] = {"p50": _pct(own, 50), "p99": _pct(own, 99),
                                         "max": _pct(own, 100)}
    return out


_SIM_ALONE = """
import json, os, sys, time
from tactedge.sources import open_sensor
url, seconds = sys.argv[1], float(sys.argv[2])
with open_sensor(url) as skin:
    skin.read(timeout=1.0)
    t = os.times(); c0 = t.user + t.system; w0 = time.monotonic(); frames = 0
    while time.monotonic() - w0 < seconds:
        frames += len(skin.read(timeout=0.5))
    t = os.times(); c1 = t.user + t.system; w1 = time.monotonic()
print(json.dumps({"cpu_s": c1 - c0, "seconds": w1 - w0, "frames": frames}))
"""


def _sim_alone(url: str, seconds: float) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-c", _SIM_ALONE, url, str(seconds)],
                         capture_output=True, text=True, check=True)
    doc: dict[str, Any] = json.loads(out.stdout)
    doc["cpu_share"] = round(doc["cpu_s"] / doc["seconds"], 4)
    doc["frames_per_s"] = round(doc["frames"] / doc["seconds"], 1)
    return doc


# A competitor: one process that keeps a core busy, as a robot's controller or planner
# does, at the default policy and nice level.
_BUSY = "while True:\n    pass\n"


def _competitors(n: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen([sys.executable, "-c", _BUSY], stdin=subprocess.DEVNULL)
            for _ in range(n)]


def _stop_competitors(procs: list[subprocess.Popen[bytes]]) -> list[float]:
    """Stop them; each one's CPU seconds (what it took from the daemon's cores), or -1
    for one that was no longer running."""
    out = []
    for p in procs:
        out.append(_cpu_seconds(p.pid) if p.poll() is None else -1.0)
        p.kill()
        p.wait()
    return out


def measure(seconds: float = 120.0, flat_seconds: float = 10.0, model: str | None = None,
            fuse: int = 1, load: int = 0, realtime_priority: int = 0,
            cpu_latency_us: int | None = None) -> dict[str, Any]:
    """The real-time run beside ``load`` busy competitors (the daemon under SCHED_FIFO at
    ``realtime_priority`` when not 0, and holding the CPUs' wake-up latency at
    ``cpu_latency_us``, as the unit runs it), then the flat-out run alone."""
    if not seconds > 0 or not flat_seconds > 0:
        raise ConfigError("bench daemon needs --seconds > 0")
    extra = [] if model is None else ["--model", model]
    if fuse > 1:
        extra += ["--fuse", str(fuse)]
    if realtime_priority:
        extra += ["--realtime-priority", str(realtime_priority)]
    if cpu_latency_us is not None:
        extra += ["--cpu-latency-us", str(cpu_latency_us)]
    url = f"sim://?rate={RATE}&seed=1&material=5"
    with tempfile.TemporaryDirectory(prefix="tactedge-bench-") as tmpdir:
        tmp = Path(tmpdir)
        d = _start(tmp, "rt", url, extra, timeout=30.0)
        busy = _competitors(load)
        t_busy = time.monotonic()
        try:
            # a real-time consumer: the client reads at the daemon's priority too, so that
            # its own wake-up is not what the competitors delay
            client_policy = _consumer_realtime(realtime_priority)
            try:
                real = _phase(d, seconds)
            finally:
                _consumer_realtime(0)
            real["client_policy"] = client_policy
            real["peak_rss_mb"] = round(_status_kb(d.proc.pid, "VmHWM") / 1024, 1)
            real["rss_mb"] = round(_status_kb(d.proc.pid, "VmRSS") / 1024, 1)
            real["forbidden_mapped"] = _forbidden_mapped(d.proc.pid)
            real["ready_s"] = round(d.ready_s or -1.0, 3)
            real["notify"] = d.notify
            real["scheduling"] = _scheduling(d.proc.pid)
        finally:
            cpu = _stop_competitors(busy)
            real["competitors"] = {"n": load, "cpu_share": [
                round(c / max(time.monotonic() - t_busy, 1e-9), 3) for c in cpu]}
            real["exit_code"] = _stop(d)
        alone = _sim_alone(url, min(seconds, 30.0))
        flat_d = _start(tmp, "max", url + "&speed=max", extra, timeout=30.0)
        try:
            flat = _phase(flat_d, flat_seconds)
            flat["peak_rss_mb"] = round(_status_kb(flat_d.proc.pid, "VmHWM") / 1024, 1)
            flat["ready_s"] = round(flat_d.ready_s or -1.0, 3)
        finally:
            flat["exit_code"] = _stop(flat_d)
    net = round(real["cpu_share"] - alone["cpu_share"], 4)
    overhead = real.get("overhead_ms", {}).get("p99")
    goals = {**GOALS, "overhead_p99_ms": LOADED_OVERHEAD_P99_MS if load else
             GOALS["overhead_p99_ms"]}
    checks = {
        "overhead_p99_ms": overhead is not None and overhead <= goals["overhead_p99_ms"],
        # a negative difference is below the skin figure's noise: judge the total instead
        "cpu_share": (net if net >= 0 else real["cpu_share"]) <= GOALS["cpu_share"],
        "peak_rss_mb": real["peak_rss_mb"] <= GOALS["peak_rss_mb"],
        "ready_s": 0 <= real["ready_s"] <= GOALS["ready_s"],
        "no_torch_onnx": not real["forbidden_mapped"],
    }
    return {
        "cpu": cpu_label(),
        "cores": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "source": url,
        "stride": STRIDE,
        "fuse": fuse,
        "load": load,
        "realtime_priority": realtime_priority,
        "cpu_latency_us": cpu_latency_us,
        "real_time": real,
        "sim_alone": alone,
        "daemon_minus_sim_cpu_share": net,
        "flat_out": flat,
        "goals": goals,
        "met": checks,
    }


def _fmt(v: float | None, unit: str = " ms") -> str:
    return "n/a" if v is None else f"{v:.3f}{unit}"


def _cpu_line(doc: dict[str, Any], verdict: str) -> str:
    """The CPU figure for the goal: the daemon's share less the simulated skin's.

    The skin is measured in a process of its own, so the difference is only as good as
    that figure's run-to-run spread (about 2 points of one core): where the skin alone
    came out above the whole daemon, the line says so instead of printing a negative
    share, and the goal is judged on the total, which includes the skin."""
    r, a = doc["real_time"], doc["sim_alone"]
    net = doc["daemon_minus_sim_cpu_share"]
    head = (f"  CPU {100 * r['cpu_share']:.2f} % of one core in all; the simulated skin alone "
            f"{100 * a['cpu_share']:.2f} %; ")
    goal = f"goal <= {100 * doc['goals']['cpu_share']:g} %: {verdict}"
    if net < 0:
        return (head + "the daemon without it: not resolved (the skin alone, measured in "
                f"its own process, came out above the total; the total {goal})")
    return head + f"the daemon without it {100 * net:.2f} % ({goal})"


def _table(doc: dict[str, Any]) -> str:
    r, f = doc["real_time"], doc["flat_out"]
    met = doc["met"]

    def mark(k: str) -> str:
        return "ok" if met[k] else "MISSED"

    ov = r.get("overhead_ms", {})
    return "\n".join([
        f"bench daemon: {doc['source']}, stride {doc['stride']}, fuse {doc['fuse']}; "
        f"{doc['cpu']}, {doc['cores']} cores, load {doc['load_avg_1m']}",
        f"beside {doc['load']} busy competitor(s) (CPU share "
        f"{', '.join(f'{100 * c:.0f} %' for c in r['competitors']['cpu_share']) or '-'}); "
        f"serving loop under {r['scheduling']['policy'].upper()}"
        f"{' ' + str(r['scheduling']['priority']) if r['scheduling']['priority'] else ''}, "
        f"client under {r['client_policy'].upper()}",
        f"real time ({r['seconds']:.0f} s, {r['events']} events, {r['classified']} classified):",
        f"  end to end        p50 {_fmt(r['e2e_ms']['p50'])}  p99 {_fmt(r['e2e_ms']['p99'])}"
        f"  (max {_fmt(r['e2e_ms']['max'])})",
        f"  inference         p50 {_fmt(r['inference_ms']['p50'])}  "
        f"p99 {_fmt(r['inference_ms']['p99'])}",
        f"  daemon overhead   p50 {_fmt(ov.get('p50'))}  p99 {_fmt(ov.get('p99'))}  "
        f"(goal <= {doc['goals']['overhead_p99_ms']} ms: {mark('overhead_p99_ms')})",
        f"    per window (e2e - its own inference) p50 "
        f"{_fmt(r.get('overhead_per_window_ms', {}).get('p50'))}  p99 "
        f"{_fmt(r.get('overhead_per_window_ms', {}).get('p99'))}  max "
        f"{_fmt(r.get('overhead_per_window_ms', {}).get('max'))}",
        f"  inside the daemon p50 {_fmt(r['in_daemon_ms']['p50'])}  "
        f"p99 {_fmt(r['in_daemon_ms']['p99'])}  (frame arrival → prediction ready)",
        f"    of the overhead: before ready (decode, window, gate, softmax) p50 "
        f"{_fmt(r.get('before_ready_ms', {}).get('p50'))}"
        f" p99 {_fmt(r.get('before_ready_ms', {}).get('p99'))}; after ready (JSON, socket, "
        f"client) p50 {_fmt(r.get('after_ready_ms', {}).get('p50'))} "
        f"p99 {_fmt(r.get('after_ready_ms', {}).get('p99'))}",
        f"  windows not in contact (no inference: the pipeline alone) end to end p50 "
        f"{_fmt(r['e2e_no_contact_ms']['p50'])} p99 {_fmt(r['e2e_no_contact_ms']['p99'])}",
        _cpu_line(doc, mark("cpu_share")),
        f"  peak RSS {r['peak_rss_mb']:.1f} MB ({mark('peak_rss_mb')}), READY after "
        f"{r['ready_s']:.3f} s ({mark('ready_s')}), torch/onnx mapped: "
        f"{r['forbidden_mapped'] or 'none'} ({mark('no_torch_onnx')})",
        f"flat out ({f['seconds']:.0f} s): {f['events_per_s']:.0f} windows/s, CPU "
        f"{100 * f['cpu_share']:.1f} % of one core, end to end p50 {_fmt(f['e2e_ms']['p50'])} "
        f"p99 {_fmt(f['e2e_ms']['p99'])}",
    ])


def run(args: argparse.Namespace) -> int:
    doc = measure(seconds=args.seconds, flat_seconds=max(2.0, args.seconds / 12),
                  model=args.model, fuse=args.fuse, load=args.load,
                  realtime_priority=args.realtime_priority,
                  cpu_latency_us=args.cpu_latency_us)
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        print()
    else:
        print(_table(doc))
    return 0
