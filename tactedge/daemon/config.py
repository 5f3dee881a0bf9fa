"""The daemon's settings: a TOML file where every key is also a flag; flags win.

Keys are the long flag names, with ``-`` or ``_`` (``models-dir`` = ``models_dir``)::

    source = "hid://1209:0001"
    model = "/var/lib/tactedge/models/current.onnx"
    models_dir = "/var/lib/tactedge/models"
    group = "tactedge"
    fuse = 3
"""

from __future__ import annotations

import os
import stat
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, cast

from tactedge._cli_types import YEAR_S, check_number
from tactedge.daemon.scheduling import MAX_CPU_LATENCY_US, MAX_PRIORITY, parse_cpus
from tactedge.errors import ConfigError

__all__ = ["SOCKET_NAME", "DaemonConfig", "check_private_dir", "default_socket_path",
           "fallback_socket_path", "load_toml"]

SOCKET_NAME = "tactedge.sock"
# The AF_UNIX sun_path limit on Linux (108 bytes with the trailing NUL).
MAX_SOCKET_PATH = 107


@dataclass(frozen=True)
class DaemonConfig:
    """Validated settings (see ``tactedge daemon --help`` for each)."""

    source: str = "hid://1209:0001"
    model: str | None = None  # None: the shipped model
    socket: str | None = None  # None: default_socket_path()
    stride: int | None = None  # None: the bundle's
    fuse: int = 1
    group: str | None = None
    models_dir: str | None = None
    log_format: str = "text"
    status_period: float = 1.0
    client_queue: int = 256
    stall_timeout: float = 5.0
    max_clients: int = 32
    threads: int = 1
    metrics_file: str | None = None  # None: no Prometheus textfile
    realtime_priority: int = 0  # SCHED_FIFO priority of the serving path; 0: off
    cpu_affinity: str | None = None  # "0-1,3": the CPUs the daemon runs on; None: all
    cpu_latency_us: int | None = None  # PM QoS wake-up latency bound held; None: off

    def __post_init__(self) -> None:
        # the flags' rule (tactedge._cli_types), for values from the TOML file and the SDK
        if self.stride is not None:
            check_number("stride", self.stride, lo=1, hi=10**9, integer=True)
        check_number("fuse", self.fuse, lo=1, hi=10**9, integer=True)
        if self.log_format not in ("text", "json"):
            raise ConfigError(f"log_format must be 'text' or 'json', got {self.log_format!r}")
        for name in ("status_period", "stall_timeout"):
            check_number(name, getattr(self, name), lo=0, lo_open=True, hi=YEAR_S, unit="s")
        for name, hi in (("client_queue", 10**9), ("max_clients", 65536), ("threads", 1024)):
            check_number(name, getattr(self, name), lo=1, hi=hi, integer=True)
        check_number("realtime_priority", self.realtime_priority, lo=0, hi=MAX_PRIORITY,
                     integer=True)
        if self.cpu_affinity is not None:
            parse_cpus(self.cpu_affinity)
        if self.cpu_latency_us is not None:
            check_number("cpu_latency_us", self.cpu_latency_us, lo=0, hi=MAX_CPU_LATENCY_US,
                         integer=True)

    @classmethod
    def build(cls, file_values: dict[str, Any], flags: dict[str, Any]) -> DaemonConfig:
        """File values, overridden by every flag that was given (not None)."""
        values = {**file_values, **{k: v for k, v in flags.items() if v is not None}}
        return cls(**values)


def _types() -> dict[str, tuple[type, ...]]:
    out: dict[str, tuple[type, ...]] = {}
    for f in fields(DaemonConfig):
        t = str(f.type)
        if t.startswith("int"):
            out[f.name] = (int,)
        elif t.startswith("float"):
            out[f.name] = (int, float)
        else:
            out[f.name] = (str,)
    return out


def load_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a config file: known keys with the right types, or a ConfigError naming the key."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read config {p}: {exc.strerror or exc}") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config {p} is not valid TOML: {exc}") from exc
    types = _types()
    out: dict[str, Any] = {}
    for key, value in doc.items():
        name = key.replace("-", "_")
        if name not in types:
            known = ", ".join(sorted(types))
            raise ConfigError(f"config {p}: unknown key {key!r} (known: {known})")
        if isinstance(value, bool) or not isinstance(value, types[name]):
            raise ConfigError(f"config {p}: {key!r} must be {types[name][-1].__name__}, "
                              f"got {value!r}")
        out[name] = float(cast(float, value)) if types[name] == (int, float) else value
    return out


def default_socket_path(*, for_client: bool = False) -> Path:
    """Where the socket lives unless told: ``$RUNTIME_DIRECTORY/tactedge.sock`` under systemd
    (``RuntimeDirectory=tactedge``), else ``$XDG_RUNTIME_DIR/tactedge/tactedge.sock``, else a
    per-user folder in /tmp (mode 0700, checked to be ours).

    A client first honours ``$TACTEDGE_SOCKET`` and the system service's
    ``/run/tactedge/tactedge.sock`` when it exists.
    """
    if for_client:
        env = os.environ.get("TACTEDGE_SOCKET")
        if env:
            return Path(env)
        system = Path("/run/tactedge") / SOCKET_NAME
        if system.exists():
            return system
    runtime = os.environ.get("RUNTIME_DIRECTORY")
    if runtime:
        return Path(runtime.split(":")[0]) / SOCKET_NAME
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg:
        return Path(xdg) / "tactedge" / SOCKET_NAME
    return fallback_socket_path()


def fallback_socket_path() -> Path:
    """The per-user socket in /tmp, used when neither systemd nor a session gives a folder.
    Anyone can create a folder there first: daemon and client both check it
    (:func:`private_dir`, :func:`check_private_dir`)."""
    return Path(f"/tmp/tactedge-{os.getuid()}") / SOCKET_NAME


def private_dir(folder: Path) -> None:
    """Create ``folder`` (0700) if missing; refuse one that is not ours or open to others."""
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the socket folder {folder}: {exc.strerror}") from exc
    why = check_private_dir(folder)
    if why is not None:
        raise ConfigError(f"{why}; not putting the socket there (set XDG_RUNTIME_DIR or "
                          "--socket)")


def check_private_dir(folder: Path) -> str | None:
    """Why ``folder`` cannot be trusted with the socket (it is not a real folder, not this
    user's, or open to others), or None when it can, or does not exist yet."""
    try:
        st = os.lstat(folder)
    except FileNotFoundError:
        return None
    except OSError as exc:
        return f"cannot inspect {folder}: {exc.strerror}"
    if not stat.S_ISDIR(st.st_mode):
        return f"{folder} is not a folder (a symlink?)"
    if st.st_uid != os.getuid():
        return f"{folder} belongs to uid {st.st_uid}, not to this user ({os.getuid()})"
    if st.st_mode & 0o077:
        return f"{folder} is open to others (mode {stat.S_IMODE(st.st_mode):04o}, not 0700)"
    return None
