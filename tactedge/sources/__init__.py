"""Where frames come from: ``open_sensor(url)`` picks a backend by URL scheme.

Built-in schemes: ``sim://``, ``replay://PATH``, ``hid://VID:PID``,
``usb://VID:PID``. Backends are named by ``"module:Class"`` strings and
imported only when used, so ``sim://`` never imports hidapi. A third party adds
one with an entry point in the ``tactedge.sources`` group::

    [project.entry-points."tactedge.sources"]
    can = "mypkg.skin:CanSkin"      # a FrameSource subclass with from_url()
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any
from urllib.parse import parse_qsl, unquote, urlsplit

from tactedge.errors import ConfigError
from tactedge.sources.base import FrameSource, SourceCounters

__all__ = ["BACKENDS", "FrameSource", "SourceCounters", "SourceURL", "open_sensor"]

BACKENDS: dict[str, str] = {
    "sim": "tactedge.sources.sim:SimSource",
    "replay": "tactedge.sources.replay:ReplaySource",
    "hid": "tactedge.sources.hid:HidSource",
    "usb": "tactedge.sources.usb:UsbSource",
}

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


@dataclass(frozen=True)
class SourceURL:
    """A parsed source URL. ``target`` is what follows ``scheme://`` up to ``?``."""

    scheme: str
    target: str
    query: Mapping[str, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, url: str) -> SourceURL:
        if "://" not in url:
            raise ConfigError(
                f"not a source URL: {url!r}; expected e.g. sim://?material=3, "
                "hid://1209:0001, usb://1209:0001, replay://session.tecap"
            )
        parts = urlsplit(url)
        target = unquote(parts.netloc + parts.path)
        query: dict[str, str] = {}
        for key, value in parse_qsl(parts.query, keep_blank_values=True):
            if key in query:
                raise ConfigError(f"{url!r}: query parameter {key!r} given twice")
            query[key] = value
        return cls(parts.scheme.lower(), target, query)

    def check_keys(self, allowed: set[str]) -> None:
        unknown = sorted(set(self.query) - allowed)
        if unknown:
            raise ConfigError(
                f"{self.scheme}:// does not know {', '.join(unknown)}; "
                f"it takes {', '.join(sorted(allowed)) or 'no parameters'}"
            )

    def get(self, key: str, default: str | None = None) -> str | None:
        return self.query.get(key, default)

    def get_int(self, key: str, default: int) -> int:
        raw = self.query.get(key)
        try:
            return default if raw is None else int(raw, 0)
        except ValueError as exc:
            raise ConfigError(f"{self.scheme}://: {key}={raw!r} is not an integer") from exc

    def get_float(self, key: str, default: float) -> float:
        raw = self.query.get(key)
        try:
            return default if raw is None else float(raw)
        except ValueError as exc:
            raise ConfigError(f"{self.scheme}://: {key}={raw!r} is not a number") from exc

    def get_speed(self, default: float | None = 1.0) -> float | None:
        """``speed=max`` → ``None`` (as fast as possible), else a positive factor."""
        raw = self.query.get("speed")
        if raw is None:
            return default
        if raw.lower() == "max":
            return None
        speed = self.get_float("speed", 1.0)
        if not speed > 0:
            raise ConfigError(f"{self.scheme}://: speed must be positive or 'max', got {raw!r}")
        return speed

    def get_bool(self, key: str, default: bool) -> bool:
        raw = self.query.get(key)
        if raw is None:
            return default
        if raw.lower() in _TRUE:
            return True
        if raw.lower() in _FALSE:
            return False
        raise ConfigError(f"{self.scheme}://: {key}={raw!r} is not a boolean")

    def vid_pid(self, default_vid: int, default_pid: int) -> tuple[int, int]:
        """``VID:PID`` in hex (``1209:0001``); empty means the defaults."""
        if not self.target:
            return default_vid, default_pid
        try:
            vid_s, pid_s = self.target.split(":")
            vid, pid = int(vid_s, 16), int(pid_s, 16)
        except ValueError as exc:
            raise ConfigError(
                f"{self.scheme}://{self.target}: expected VID:PID in hex, e.g. 1209:0001"
            ) from exc
        if not (0 <= vid <= 0xFFFF and 0 <= pid <= 0xFFFF):
            raise ConfigError(f"{self.scheme}://{self.target}: VID and PID are 16-bit")
        return vid, pid


def _backend(scheme: str) -> type[FrameSource]:
    spec = BACKENDS.get(scheme)
    if spec is None:
        for ep in entry_points(group="tactedge.sources"):
            if ep.name == scheme:
                spec = ep.value
                break
    if spec is None:
        raise ConfigError(
            f"no source for {scheme}://; known schemes: {', '.join(sorted(BACKENDS))} "
            "(more via the 'tactedge.sources' entry point group)"
        )
    module_name, _, attr = spec.partition(":")
    cls = getattr(importlib.import_module(module_name), attr)
    if not (isinstance(cls, type) and issubclass(cls, FrameSource)):
        raise ConfigError(f"{spec} (for {scheme}://) is not a FrameSource")
    return cls


def open_sensor(url: str, **options: Any) -> FrameSource:
    """Open the skin named by ``url``; keyword options (e.g. ``reconnect=True``) go to the
    backend and win over the URL's query parameters."""
    parsed = SourceURL.parse(url)
    return _backend(parsed.scheme).from_url(parsed, **options)
