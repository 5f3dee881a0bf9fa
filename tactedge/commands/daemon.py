"""``tactedge daemon``: read the skin, classify every window, serve predictions on a socket.

Every option is also a key of ``--config FILE.toml`` (flags win). See
``docs/daemon.md`` for running it under systemd, ``docs/daemon-protocol.md`` for
the socket protocol.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import logging
import signal
import sys
import time
from typing import Any

from tactedge._cli_types import (
    COUNT,
    SECONDS,
    THREADS,
    InputPath,
    Number,
    OutputFile,
    OutputSocket,
    check_folder,
    check_input,
    check_socket,
)
from tactedge.daemon.config import DaemonConfig, load_toml
from tactedge.daemon.service import Service

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("--config", metavar="FILE.toml", type=InputPath(),
      help="settings file; every key is also a flag, flags win")
    a("--source", help="skin URL (default hid://1209:0001; e.g. sim://?material=3&seed=1)")
    a("--model", type=InputPath(),
      help="bundle (.onnx); default: the shipped model. SIGHUP re-reads it")
    a("--socket", type=OutputSocket(),
      help="socket path (default: $RUNTIME_DIRECTORY/tactedge.sock under systemd, "
                       "else $XDG_RUNTIME_DIR/tactedge/tactedge.sock)")
    a("--stride", type=COUNT, help="frames between windows (default: the bundle's)")
    a("--fuse", type=COUNT, help="decision fusion over the last N in-contact windows (1 = off)")
    a("--group", help="give the socket (mode 0660) to this group")
    a("--models-dir", help="folder that `reload {\"model\": NAME}` may load from (nothing else)")
    a("--log-format", choices=("text", "json"), help="log lines on stderr (default text)")
    a("--status-period", type=SECONDS, help="seconds between status events (default 1)")
    a("--client-queue", type=COUNT, help="events queued per client before the oldest drop (256)")
    a("--stall-timeout", type=SECONDS,
      help="disconnect a client that reads nothing this long (5 s)")
    a("--max-clients", type=Number(lo=1, hi=65536, integer=True),
      help="connections served at once (default 32)")
    a("--threads", type=THREADS, help="inference threads (default 1)")
    a("--metrics-file", metavar="PATH.prom", type=OutputFile(replace=True),
      help="write Prometheus metrics here every status period (node_exporter's textfile "
           "collector); replaced each time")
    a("--realtime-priority", type=Number(lo=0, hi=98, integer=True),
      help="SCHED_FIFO priority (1-98) of the serving loop, +1 for its socket I/O; 0: off. "
           "Needs CAP_SYS_NICE or LimitRTPRIO= (docs/daemon.md)")
    a("--cpu-affinity", metavar="CPUS",
      help="run the daemon on these CPUs only, e.g. 1 or 0-1,3 (default: all)")
    a("--cpu-latency-us", type=Number(lo=0, hi=2_000_000_000, integer=True), metavar="US",
      help="hold the CPUs' wake-up latency at or below US microseconds while serving "
           "(/dev/cpu_dma_latency; 0: idle cores poll, the lowest latency and the most "
           "power; default: off)")


_FLAGS = ("source", "model", "socket", "stride", "fuse", "group", "models_dir", "log_format",
          "status_period", "client_queue", "stall_timeout", "max_clients", "threads",
          "metrics_file", "realtime_priority", "cpu_affinity", "cpu_latency_us")


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            doc["exception"] = self.formatException(record.exc_info)
        return json.dumps(doc)


def _logging(fmt: str) -> None:
    root = logging.getLogger()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JsonFormatter() if fmt == "json" else
                         logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)


def run(args: argparse.Namespace) -> int:
    file_values = load_toml(args.config) if args.config else {}
    cfg = DaemonConfig.build(file_values, {k: getattr(args, k) for k in _FLAGS})
    # the file's paths get the flags' rule, before the skin is opened
    if cfg.socket is not None:
        check_socket(cfg.socket, "socket")
    if cfg.models_dir is not None:
        check_folder(cfg.models_dir, "models_dir")
    if cfg.model is not None:
        check_input(cfg.model, "model")
    # `kill -USR1 PID` prints every thread's stack to the log: a wedged service explains itself
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    _logging(cfg.log_format)
    return Service(cfg).run()
