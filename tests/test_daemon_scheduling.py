"""The serving path's scheduling (tactedge.daemon.scheduling): SCHED_FIFO for the loop and
its socket I/O thread, SCHED_OTHER for the metrics writer and reloads, CPU affinity for
every thread, a refused priority served under SCHED_OTHER with the reason in the status,
and the unit's own settings, under its own syscall filter."""

from __future__ import annotations

import os
import shutil
import signal
import struct
import sys
from pathlib import Path

import pytest
from daemon_harness import TINY_SIM, Daemon, until
from runtime_bundles import write_bundle
from test_deploy_systemd import SANDBOX, UNIT, _sandbox_missing

from tactedge.daemon.config import DaemonConfig
from tactedge.daemon.scheduling import CPU_LATENCY_DEVICE, hold_cpu_latency, parse_cpus
from tactedge.errors import ConfigError

SCHED_OTHER, SCHED_FIFO = 0, 1
# Paced at the skin's 750 Hz, as on the robot: the serving loop blocks between frames
# (flat out, a FIFO loop never blocks and the metrics writer waits for the kernel's
# real-time throttling to run).
PACED_SIM = "sim://?material=1&seed=3"


def _threads(pid: int) -> dict[str, tuple[int, int, set[int]]]:
    """thread name -> (policy, real-time priority, CPUs), from /proc (man 5 proc: stat
    fields 40 rt_priority and 41 policy)."""
    out: dict[str, tuple[int, int, set[int]]] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rpartition(")")[2].split()
            cpus = os.sched_getaffinity(int(task.name))
        except (FileNotFoundError, ProcessLookupError):
            continue  # a thread that ended meanwhile
        # fields[0] is stat field 3 (state): field n is fields[n - 3]
        out.setdefault(name, (int(fields[38]), int(fields[37]), cpus))
    return out


def _status(d: Daemon) -> dict[str, object]:
    c = d.client()
    doc = c.until(lambda e: e.get("event") == "status")
    return dict(doc["scheduling"])


def _can_realtime() -> bool:
    try:
        os.sched_setscheduler(0, SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, SCHED_OTHER, os.sched_param(0))
    return True


needs_rt = pytest.mark.skipif(not hasattr(os, "sched_setscheduler") or not _can_realtime(),
                              reason="this process may not take SCHED_FIFO (CAP_SYS_NICE)")


@needs_rt
def test_the_serving_path_runs_fifo_and_the_metrics_writer_does_not(tmp_path: Path) -> None:
    cpu = min(os.sched_getaffinity(0))
    d = Daemon(tmp_path, "--source", PACED_SIM, "--model", str(write_bundle(tmp_path / "m.onnx")),
               "--realtime-priority", "7", "--cpu-affinity", str(cpu),
               "--metrics-file", str(tmp_path / "m.prom"), "--status-period", "0.2")
    try:
        status = _status(d)
        until(lambda: (tmp_path / "m.prom").exists())  # the writer has started and run
        threads = _threads(d.proc.pid)
        assert _threads_by_tid(d.proc.pid)[d.proc.pid] == (SCHED_FIFO, 7), threads
        assert threads["tactedge-io"][:2] == (SCHED_FIFO, 8), threads  # one above the loop
        assert threads["tactedge-metric"][:2] == (SCHED_OTHER, 0), threads  # comm: 15 chars
        assert all(t[2] == {cpu} for t in threads.values()), threads
        assert status == {"policy": "fifo", "priority": 7, "asked_priority": 7,
                          "cpus": [cpu], "error": None, "cpu_latency": None}
        # a reload's preparation runs under SCHED_OTHER, and serving stays FIFO after it
        at = len(d.notify.messages)
        d.signal(signal.SIGHUP)
        d.notify.wait_for(lambda m: m.startswith("READY=1"), start=at)
        assert _threads_by_tid(d.proc.pid)[d.proc.pid][:2] == (SCHED_FIFO, 7)
    finally:
        assert d.stop() == 0, d.log()


def _threads_by_tid(pid: int) -> dict[int, tuple[int, int]]:
    out: dict[int, tuple[int, int]] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        fields = (task / "stat").read_text().rpartition(")")[2].split()
        out[int(task.name)] = (int(fields[38]), int(fields[37]))
    return out


@pytest.mark.skipif(shutil.which("setpriv") is None, reason="setpriv (util-linux) missing")
def test_a_refused_priority_is_served_under_sched_other_with_the_reason(tmp_path: Path
                                                                          ) -> None:
    """Without CAP_SYS_NICE and with RLIMIT_RTPRIO 0, SCHED_FIFO is refused (EPERM): the
    daemon serves anyway and its status says what it asked for and why it lacks it."""
    def no_rtprio() -> None:
        import resource
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))

    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(write_bundle(tmp_path / "m.onnx")),
               "--realtime-priority", "7", "--status-period", "0.2",
               prefix=("setpriv", "--inh-caps=-all", "--bounding-set=-sys_nice", "--"),
               preexec=no_rtprio)
    try:
        status = _status(d)
        assert status["policy"] == "other" and status["asked_priority"] == 7
        assert "EPERM" in str(status["error"]) and "LimitRTPRIO" in str(status["error"])
        assert _threads_by_tid(d.proc.pid)[d.proc.pid] == (SCHED_OTHER, 0)
        c = d.client()
        assert c.until(lambda e: e["event"] == "prediction")["event"] == "prediction"
    finally:
        assert d.stop() == 0, d.log()
    assert "SCHED_FIFO 7 refused (EPERM" in d.log()


def test_settings_are_checked_with_the_reason() -> None:
    assert parse_cpus("0-2,5") == (0, 1, 2, 5) and parse_cpus("3") == (3,)
    for bad in ("x", "2-1", "-1", ""):
        with pytest.raises(ConfigError, match="cpu_affinity"):
            DaemonConfig(cpu_affinity=bad)
    with pytest.raises(ConfigError, match="realtime_priority"):
        DaemonConfig(realtime_priority=99)  # the I/O thread runs one above: 99 is the top
    assert DaemonConfig(realtime_priority=98, cpu_affinity="0").realtime_priority == 98


def test_a_cpu_latency_request_is_written_held_and_dropped(tmp_path: Path) -> None:
    # the kernel's PM QoS file reads one s32 per open; a plain file stands in for it here
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    req = hold_cpu_latency(0, device=str(dev))
    assert req is not None and req.held and req.to_dict() == {"asked_us": 0, "held": True,
                                                               "error": None}
    assert dev.read_bytes() == struct.pack("=i", 0)
    fd = req.fd
    req.close()
    assert not req.held
    with pytest.raises(OSError):
        os.fstat(fd)  # type: ignore[arg-type]
    missing = hold_cpu_latency(20, device=str(tmp_path / "absent"))
    assert missing is not None and not missing.held
    assert "ENOENT" in str(missing.error) and "udev" in str(missing.error)
    assert hold_cpu_latency(None) is None
    with pytest.raises(ConfigError, match="cpu_latency_us"):
        DaemonConfig(cpu_latency_us=-1)


def test_the_daemon_holds_the_cpu_latency_it_asks_for_while_serving(tmp_path: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(write_bundle(tmp_path / "m.onnx")),
               "--cpu-latency-us", "0", "--status-period", "0.2")
    try:
        status = _status(d)
        lat = status["cpu_latency"]
        assert isinstance(lat, dict) and lat["asked_us"] == 0
        held = [os.readlink(f) for f in Path(f"/proc/{d.proc.pid}/fd").iterdir()
                if os.path.exists(f) and os.readlink(f) == CPU_LATENCY_DEVICE]
        if lat["held"]:
            assert held == [CPU_LATENCY_DEVICE]  # open for as long as it serves
        else:  # not this account's to open: served anyway, and the status says why
            assert held == [] and CPU_LATENCY_DEVICE in str(lat["error"])
    finally:
        assert d.stop() == 0, d.log()


def test_a_cpu_the_daemon_may_not_use_is_refused_at_start(tmp_path: Path) -> None:
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(write_bundle(tmp_path / "m.onnx")),
               "--cpu-affinity", str(max(os.sched_getaffinity(0)) + 4096), wait_ready=False)
    assert d.wait() != 0
    assert "cpu_affinity" in d.log() and "may run on CPUs" in d.log()


def _unit_values(key: str) -> list[str]:
    return [line.partition("=")[2].strip() for line in UNIT.read_text().splitlines()
            if line.partition("=")[0].strip() == key]


def test_the_unit_grants_the_priority_it_asks_for_and_bounds_it() -> None:
    start = _unit_values("ExecStart")[0].split()
    asked = int(start[start.index("--realtime-priority") + 1])
    assert 1 <= asked and asked + 1 <= int(_unit_values("LimitRTPRIO")[0])  # I/O: one above
    assert _unit_values("RestrictRealtime") == ["no"]  # "yes" refuses every RT policy
    assert _unit_values("LimitRTTIME"), "a real-time daemon needs a bound on its CPU time"


@pytest.mark.slow
@needs_rt
@pytest.mark.skipif(_sandbox_missing() is not None, reason=str(_sandbox_missing()))
def test_fifo_is_taken_under_the_units_own_syscall_filter(tmp_path: Path) -> None:
    start = _unit_values("ExecStart")[0].split()
    asked = start[start.index("--realtime-priority") + 1]
    d = Daemon(tmp_path, "--source", PACED_SIM, "--model", str(write_bundle(tmp_path / "m.onnx")),
               "--realtime-priority", asked, "--status-period", "0.2",
               prefix=(sys.executable, str(SANDBOX), str(UNIT), "--"))
    try:
        assert _status(d)["policy"] == "fifo"
        assert _threads_by_tid(d.proc.pid)[d.proc.pid] == (SCHED_FIFO, int(asked))
    finally:
        assert d.stop() == 0, d.log()
