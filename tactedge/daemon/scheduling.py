"""Where and how urgently the daemon's serving path runs: CPU affinity and real-time priority.

On a robot the daemon shares its cores with the controller and whatever else the hand
runs. Under the default policy (SCHED_OTHER) a prediction that is ready waits behind
those processes for its time slice, and the latency the daemon adds grows with the
machine's load. Two settings, both off unless asked for (``daemon.toml`` or flags):

- ``cpu_affinity`` (``"1"``, ``"0-1"``, ``"2,3"``): the CPUs the whole daemon may run on,
  set before any thread starts, so every thread inherits it;
- ``cpu_latency_us`` (0 and up; unset = off): the most wake-up latency the CPUs may add,
  asked of the kernel's PM QoS (``/dev/cpu_dma_latency``, held open while the daemon
  runs, as ``cyclictest`` and tuned's latency profiles do). A core idle in a deep C-state
  (or a virtual CPU halted in its hypervisor) takes tens to hundreds of microseconds to
  wake for the next frame, the I/O thread and the client — each hop of a prediction's
  path. 0 keeps idle cores polling: the lowest latency and the most power, a trade-off
  for a robot on battery (:func:`hold_cpu_latency`);
- ``realtime_priority`` (1–98; 0 = off): SCHED_FIFO at that priority for the serving
  loop, and one above it for the socket I/O thread it starts (:func:`io_thread`): the two
  threads on the path from a frame to a client. Model preparation and the metrics writer
  go back to SCHED_OTHER at their start (:func:`background`): a reload's seconds of CPU
  must never run ahead of the robot's own processes.

A real-time thread that never blocks would starve everything below it; the serving
loop blocks on every read of the skin. ``deploy/systemd/tactedge.service`` grants the
priority (``LimitRTPRIO=``, with ``RestrictRealtime=no``) and bounds it
(``LimitRTTIME=``: a thread that runs that long without blocking is stopped), and the
kernel's real-time throttling leaves the rest of the machine a share in any case.

A priority the process may not take (EPERM: no ``CAP_SYS_NICE`` and ``RLIMIT_RTPRIO``
below it) is not fatal: the daemon serves under SCHED_OTHER, warns once, and its
status says what it asked for and why it did not get it.
"""

from __future__ import annotations

import errno
import logging
import os
import struct
import threading
from dataclasses import dataclass

from tactedge.errors import ConfigError

__all__ = ["CPU_LATENCY_DEVICE", "CpuLatency", "Scheduling", "background", "hold_cpu_latency",
           "io_thread", "name_thread", "parse_cpus", "pin", "serve_realtime"]

log = logging.getLogger("tactedge.daemon")

MAX_PRIORITY = 98  # the serving loop's highest: its I/O thread runs one above (99 at most)
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
MAX_CPU_LATENCY_US = 2_000_000_000  # the kernel's s32 request


def parse_cpus(text: str) -> tuple[int, ...]:
    """``"0-1,3"`` → ``(0, 1, 3)``, as systemd's ``CPUAffinity=`` writes CPU sets."""
    cpus: set[int] = set()
    for part in text.replace(" ", "").split(","):
        lo, sep, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi if sep else lo)
        except ValueError:
            raise ConfigError(f"cpu_affinity: {part!r} is not a CPU number or range "
                              "(e.g. \"1\", \"0-1\", \"2,3\")") from None
        if a < 0 or b < a:
            raise ConfigError(f"cpu_affinity: {part!r} is not a CPU range")
        cpus.update(range(a, b + 1))
    if not cpus:
        raise ConfigError("cpu_affinity names no CPU")
    return tuple(sorted(cpus))


@dataclass(frozen=True)
class Scheduling:
    """What the serving path asked for and what it runs under (the status event's
    ``scheduling``)."""

    policy: str  # "fifo" or "other": what the serving loop runs under
    priority: int
    asked_priority: int
    cpus: tuple[int, ...] | None  # None: every CPU the daemon was started with
    error: str | None = None  # why the asked priority was not taken
    cpu_latency: CpuLatency | None = None  # the PM QoS request, when one was asked for

    def to_dict(self) -> dict[str, object]:
        return {"policy": self.policy, "priority": self.priority,
                "asked_priority": self.asked_priority,
                "cpus": list(self.cpus) if self.cpus is not None else None,
                "error": self.error,
                "cpu_latency": None if self.cpu_latency is None else self.cpu_latency.to_dict()}

    def close(self) -> None:
        """Drop what is held for the serving path (the PM QoS request)."""
        if self.cpu_latency is not None:
            self.cpu_latency.close()  # the kernel drops the request with the file


@dataclass
class CpuLatency:
    """A held PM QoS request: ``fd`` open on :data:`CPU_LATENCY_DEVICE` with ``asked_us``
    written (the kernel drops the request when the file is closed, the process ending
    included); ``fd`` None and ``error`` when it could not be made."""

    asked_us: int
    fd: int | None
    error: str | None = None

    @property
    def held(self) -> bool:
        return self.fd is not None

    def close(self) -> None:
        if self.fd is not None:
            try:
                os.close(self.fd)
            finally:
                self.fd = None

    def to_dict(self) -> dict[str, object]:
        return {"asked_us": self.asked_us, "held": self.held, "error": self.error}


def _refused(exc: OSError, what: str, then: str) -> str:
    """The warning (logged once) and status text of a setting the kernel refused."""
    why = errno.errorcode.get(exc.errno or 0, "error")
    error = f"{what} ({why}: {exc.strerror}); {then}"
    log.warning("%s", error)
    return error


def hold_cpu_latency(us: int | None, device: str = CPU_LATENCY_DEVICE) -> CpuLatency | None:
    """Ask the kernel to keep every CPU's wake-up latency at or below ``us`` microseconds
    for as long as the returned request stays open (None: nothing asked). Not fatal: where
    the device is missing or not the daemon's to open, the daemon serves without it, warns
    once, and its status says why."""
    if us is None:
        return None
    if not 0 <= us <= MAX_CPU_LATENCY_US:
        raise ConfigError(f"cpu_latency_us must be 0 to {MAX_CPU_LATENCY_US}, got {us}")
    try:
        fd = os.open(device, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        return CpuLatency(us, None, _refused(
            exc, f"CPU latency {us} us not requested from {device}", "the CPUs idle as the "
            "system sets them. Grant it with the udev rule deploy/udev/70-tactedge.rules and "
            "DeviceAllow= in the unit"))
    try:
        os.write(fd, struct.pack("=i", us))
    except OSError as exc:
        os.close(fd)
        error = f"CPU latency {us} us refused by {device}: {exc.strerror}"
        log.warning("%s", error)
        return CpuLatency(us, None, error)
    log.info("CPU wake-up latency held at <= %d us (%s)", us, device)
    return CpuLatency(us, fd)


def pin(cpu_affinity: str | None) -> tuple[int, ...] | None:
    """Keep every thread of the daemon on these CPUs: those running now, and those started
    afterwards (the model's inference threads among them), which inherit it from their
    creator. ConfigError for CPUs this daemon may not use."""
    if not cpu_affinity:
        return None
    cpus = parse_cpus(cpu_affinity)
    try:
        os.sched_setaffinity(0, cpus)
        for tid in _other_threads():
            try:
                os.sched_setaffinity(tid, cpus)
            except ProcessLookupError:
                pass  # ended meanwhile
    except OSError as exc:
        have = sorted(os.sched_getaffinity(0))
        raise ConfigError(f"cpu_affinity {cpu_affinity!r}: {exc.strerror} (this daemon "
                          f"may run on CPUs {have})") from exc
    return cpus


def _other_threads() -> list[int]:
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []
    return [t for t in tids if t != threading.get_native_id()]


def serve_realtime(priority: int, cpus: tuple[int, ...] | None,
                   cpu_latency_us: int | None = None) -> Scheduling:
    """Put the calling thread (the serving loop) under SCHED_FIFO; the threads it starts
    afterwards inherit it. Call it once the model is loaded, so that the model's own
    inference threads stay under SCHED_OTHER. ``cpu_latency_us``: the wake-up latency
    bound held beside it (:func:`hold_cpu_latency`), carried in the result."""
    if not 0 <= priority <= MAX_PRIORITY:
        raise ConfigError(f"realtime_priority must be 0 (off) to {MAX_PRIORITY}, "
                          f"got {priority}")
    cpu_latency = hold_cpu_latency(cpu_latency_us)
    if priority == 0:
        return Scheduling("other", 0, 0, cpus, cpu_latency=cpu_latency)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        error = _refused(exc, f"SCHED_FIFO {priority} refused", "serving under SCHED_OTHER. "
                         "Grant it with LimitRTPRIO= (and RestrictRealtime=no) in the unit, "
                         "or CAP_SYS_NICE")
        return Scheduling("other", 0, priority, cpus, error, cpu_latency)
    log.info("serving loop under SCHED_FIFO %d%s", priority,
             f" on CPUs {list(cpus)}" if cpus is not None else "")
    return Scheduling("fifo", priority, priority, cpus, cpu_latency=cpu_latency)


def name_thread(name: str) -> None:
    """Give the calling thread its name in the kernel too (``top -H``, ``ps -L``,
    /proc/PID/task/TID/comm: 15 characters), so an operator sees which thread is which
    and under what policy. Best effort: outside Linux nothing happens."""
    try:
        with open(f"/proc/self/task/{threading.get_native_id()}/comm", "w") as comm:
            comm.write(name[:15])
    except OSError:
        pass


def io_thread(name: str) -> None:
    """Name the socket I/O thread and, under SCHED_FIFO, put it one priority above the
    serving loop that started it: it blocks in its selector almost all the time, and when
    it has a line to send it must not wait for a loop that is catching up on a backlog of
    frames (on one CPU, or on several with the loop's neighbours busy) — a FIFO thread of
    equal priority would. Where the process may not go higher it stays at the loop's."""
    name_thread(name)
    if os.sched_getscheduler(0) != os.SCHED_FIFO:
        return
    above = os.sched_getparam(0).sched_priority + 1
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(above, 99)))
    except OSError:
        log.warning("socket I/O stays at the serving loop's SCHED_FIFO priority: %d refused "
                    "(LimitRTPRIO= must allow the loop's priority + 1)", above)


def background(name: str) -> None:
    """Name the calling thread and put it back under SCHED_OTHER, for work that must never
    run ahead of the robot's own processes (model preparation, the metrics writer).
    Lowering one's own policy is always allowed; under SCHED_OTHER already, nothing
    happens."""
    name_thread(name)
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
