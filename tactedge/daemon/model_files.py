"""Which bundle files the daemon reads, and how: the configured model, a name a client
asks for inside ``--models-dir``, and reading a bundle without ever blocking on it."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from tactedge.daemon.config import DaemonConfig
from tactedge.errors import BundleError, DaemonError
from tactedge.runtime.bundle import default_model_path

__all__ = ["configured_model_path", "read_bundle_file", "resolve_model_name"]

_NAME_MAX = 255  # bytes in one file name (Linux NAME_MAX)


def configured_model_path(cfg: DaemonConfig) -> Path:
    """The bundle the daemon serves at start and reloads on SIGHUP."""
    if cfg.model is not None:
        return Path(cfg.model)
    return default_model_path()


def resolve_model_name(models_dir: str | None, name: str) -> Path:
    """``name`` as a plain file inside ``models_dir``; DaemonError for anything else.

    A socket client must not make the daemon parse an arbitrary file: no path
    separators, no ``..``, nothing hidden, and no symlink that leads outside.
    """
    if models_dir is None:
        raise DaemonError("reload by name needs --models-dir (none is configured)")
    shown = repr(name) if len(name) <= 80 else repr(name[:60]) + f"... ({len(name)} characters)"
    if (not name or "/" in name or "\\" in name or "\0" in name or name in (".", "..")
            or name.startswith(".")):
        raise DaemonError(f"model name {shown} must be a plain file name inside --models-dir")
    try:
        size = len(name.encode("utf-8"))
    except UnicodeEncodeError:  # a lone surrogate ("\ud800"): no file can have that name
        raise DaemonError(f"model name {shown} is not valid Unicode text") from None
    if size > _NAME_MAX:
        raise DaemonError(f"model name {shown} is longer than a file name can be "
                          f"({_NAME_MAX} bytes)")
    try:
        root = Path(models_dir).resolve()
        path = (root / name).resolve()
        if path.parent != root:
            raise DaemonError(f"model {shown} leads outside --models-dir; refused")
        if not path.is_file():
            raise DaemonError(f"no model {shown} in {root}")
    except OSError as exc:  # an unsearchable folder (EACCES), a symlink loop, ...
        raise DaemonError(f"cannot look for model {shown} in {models_dir}: "
                          f"{exc.strerror or exc}") from exc
    return path


def read_bundle_file(path: Path) -> bytes:
    """The bytes of the bundle at ``path``, which must be a regular file.

    Opened without blocking and checked before reading: a FIFO (or a device) at the
    model path once made a reload wait for a writer for ever, and every later reload
    with it."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise BundleError(f"no bundle at {path}") from None
    except OSError as exc:
        raise BundleError(f"cannot open bundle {path}: {exc.strerror or exc}") from None
    with open(fd, "rb", closefd=True) as f:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise BundleError(f"{path} is not a regular file (a FIFO, device, socket or "
                              "folder); refused")
        try:
            return f.read()
        except OSError as exc:
            raise BundleError(f"cannot read bundle {path}: {exc.strerror or exc}") from None
