"""Operating-system help for hardware sources: who holds a device node, the udev hint."""

from __future__ import annotations

import os
from pathlib import Path

UDEV_HINT = (
    "install the udev rule shipped with tactedge and add the service account to its group:\n"
    "  sudo install -m 644 deploy/udev/70-tactedge.rules /etc/udev/rules.d/\n"
    "  sudo groupadd -f tactedge && sudo usermod -aG tactedge $USER\n"
    "  sudo udevadm control --reload && sudo udevadm trigger\n"
    "then unplug and replug the skin (and log in again for the new group)"
)


def holders(node: str | os.PathLike[str], proc: str | os.PathLike[str] = "/proc") -> list[str]:
    """``"PID (command)"`` for every process with ``node`` open, found by scanning
    ``/proc/*/fd`` (processes of other users are invisible without privileges)."""
    target = os.path.realpath(node)
    found: list[str] = []
    root = Path(proc)
    try:
        entries = list(root.iterdir())
    except OSError:
        return found
    for entry in entries:
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            fds = list((entry / "fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                if os.path.realpath(os.readlink(fd)) == target:
                    break
            except OSError:
                continue
        else:
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            cmd = "?"
        found.append(f"{entry.name} ({cmd.strip() or '?'})")
    return found


def busy_text(node: str) -> str:
    who = holders(node)
    if who:
        return f"{node} is held by " + ", ".join(who) + "; stop it (e.g. the tactedge daemon)"
    return f"{node} is held by another process (not visible to this user; try 'sudo fuser {node}')"
