"""The systemd unit: `systemd-analyze verify` where the tool is installed.

CI machines carry only the repository's own install, usually without systemd: there
the verify test is skipped (and says so); the checks of the unit's content run always.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "deploy" / "systemd" / "tactedge.service"
RULES = ROOT / "deploy" / "udev" / "70-tactedge.rules"


def _service() -> dict[str, list[str]]:
    """[Service] as key -> every value (systemd keys may repeat)."""
    out: dict[str, list[str]] = {}
    section = None
    for raw in UNIT.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]":
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def test_unit_is_a_notify_service_with_a_watchdog_and_the_udev_group() -> None:
    s = _service()
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
    assert s["WatchdogSec"] and s["RuntimeDirectory"] == ["tactedge"]
    assert s["ExecReload"] == ["/bin/kill -HUP $MAINPID"]
    assert "--group tactedge" in s["ExecStart"][0]
    groups = set(re.findall(r'GROUP="([^"]+)"', RULES.read_text()))
    assert groups == {s["Group"][0]}, "the service's group must be the one the udev rule grants"
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp"):
        assert s[key] == ["yes"], key
    assert s["ProtectSystem"] == ["strict"]
    assert s["RestrictAddressFamilies"] == ["AF_UNIX AF_NETLINK"]
    assert set(s["DeviceAllow"]) == {"char-hidraw rw", "char-usb_device rw"}


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze not installed (apt-get install systemd to run this)")
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    # verify wants ExecStart to exist: point it at this environment's tactedge
    exe = Path(sys.executable).parent / "tactedge"
    if not exe.exists():
        pytest.skip(f"no tactedge entry point at {exe}")
    unit = tmp_path / "tactedge.service"
    unit.write_text(UNIT.read_text().replace("/usr/bin/tactedge", str(exe)))
    out = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                         text=True, timeout=120)
    problems = [line for line in (out.stdout + out.stderr).splitlines()
                if "tactedge.service" in line]
    assert out.returncode == 0 and not problems, out.stdout + out.stderr
