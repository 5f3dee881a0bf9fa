"""The systemd unit: its content, `systemd-analyze verify`, and the daemon under the
unit's own syscall filter.

The verify and sandbox tests need systemd's tools (and libseccomp's bindings for the
sandbox: the `pyseccomp` of the dev extra); `.ci/run` installs systemd where Debian's
packages can be reached, and each test says why where it skips. The checks of the
unit's content run always.
"""

from __future__ import annotations

import grp
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from daemon_harness import TINY_SIM, Daemon
from runtime_bundles import write_bundle

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "deploy" / "systemd" / "tactedge.service"
RULES = ROOT / "deploy" / "udev" / "70-tactedge.rules"
SANDBOX = Path(__file__).resolve().parent / "unit_sandbox.py"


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
    assert set(s["DeviceAllow"]) == {"char-hidraw rw", "char-usb_device rw",
                                     "/dev/cpu_dma_latency w"}
    # the latency bound the daemon is told to hold is one the unit lets it open
    assert "--cpu-latency-us" in s["ExecStart"][0]
    assert 'KERNEL=="cpu_dma_latency"' in RULES.read_text()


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


def _sandbox_missing() -> str | None:
    if shutil.which("systemd-analyze") is None:
        return "systemd-analyze not installed (apt-get install systemd)"
    try:
        import pyseccomp  # noqa: F401
    except ImportError:
        try:
            import seccomp  # noqa: F401
        except ImportError:
            return "no libseccomp bindings (pip install pyseccomp, or apt-get install " \
                   "python3-seccomp)"
    return None


def _sandboxed(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SANDBOX), str(UNIT), "--", *argv],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.skipif(_sandbox_missing() is not None, reason=str(_sandbox_missing()))
def test_the_units_filter_refuses_what_it_names(tmp_path: Path) -> None:
    """The filter is in force: calls of @privileged fail with EPERM, even for root."""
    target = tmp_path / "f"
    target.touch()
    other = next((g.gr_gid for g in grp.getgrall() if g.gr_gid != os.getegid()), 1)
    code = (f"import os, errno\ntry:\n    os.chown({str(target)!r}, -1, {other})\n"
            "    print('ALLOWED')\nexcept OSError as e:\n    print(errno.errorcode[e.errno])")
    out = _sandboxed(sys.executable, "-c", code)
    assert out.returncode == 0 and out.stdout.strip() == "EPERM", out.stdout + out.stderr


@pytest.mark.slow
@pytest.mark.skipif(_sandbox_missing() is not None, reason=str(_sandbox_missing()))
def test_the_daemon_reaches_ready_under_the_units_own_sandbox(tmp_path: Path) -> None:
    """ExecStart's flags (--group: the unit's Group=, here this process's group), the
    unit's syscall filter, and a home it cannot write (ProtectHome=yes): READY=1, a
    prediction, a reload by SIGHUP and by request, a clean stop."""
    tiny = write_bundle(tmp_path / "m.onnx")
    models = tmp_path / "models"
    models.mkdir()
    write_bundle(models / "b.onnx", seed=4)
    group = grp.getgrgid(os.getegid()).gr_name
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny), "--group", group,
               "--models-dir", str(models),
               prefix=(sys.executable, str(SANDBOX), str(UNIT), "--"),
               env={"HOME": unwritable_home(tmp_path), "XDG_CACHE_HOME": ""})
    try:
        c = d.client()
        assert c.until(lambda e: e["event"] == "prediction")["model"] == \
            c.hello["model"]["digest"]
        at = len(d.notify.messages)
        d.signal(signal.SIGHUP)
        d.notify.wait_for(lambda m: m.startswith("READY=1"), start=at)
        assert c.reply('{"request": "reload", "model": "b.onnx"}')["ok"] is True
        assert c.reply("status")["ok"] is True
    finally:
        assert d.stop() == 0, d.log()
    assert "Operation not permitted" not in d.log() and "Traceback" not in d.log()
    assert "persist telemetry" not in d.log() and "[W:onnxruntime" not in d.log()


def unwritable_home(tmp: Path) -> str:
    """A home nothing can be made in, even by root (ProtectHome=yes hides the real one):
    a regular file."""
    home = tmp / "home-is-a-file"
    home.write_text("")
    return str(home)


def test_no_runtime_warning_on_start_with_a_home_it_cannot_write(tmp_path: Path) -> None:
    tiny = write_bundle(tmp_path / "m.onnx")
    d = Daemon(tmp_path, "--source", TINY_SIM, "--model", str(tiny),
               env={"HOME": unwritable_home(tmp_path), "XDG_CACHE_HOME": ""})
    d.client().until(lambda e: e["event"] == "prediction")
    assert d.stop() == 0
    # onnxruntime's warnings start "[W:onnxruntime"; its telemetry one, on every start
    assert "persist telemetry" not in d.log() and "[W:onnxruntime" not in d.log(), d.log()


def test_every_document_the_unit_names_is_installed_by_its_readme() -> None:
    docs = [v for raw in UNIT.read_text().splitlines()
            if raw.startswith("Documentation=") for v in raw.partition("=")[2].split()]
    assert docs
    readme = (UNIT.parent / "README.md").read_text()
    installs = [line for line in readme.splitlines() if line.startswith("sudo install")]
    for uri in docs:
        assert uri.startswith("file:///usr/share/doc/tactedge/"), uri
        name = uri.rsplit("/", 1)[-1]
        assert (ROOT / "docs" / name).is_file(), name
        assert any(f"docs/{name}" in line and "/usr/share/doc/tactedge" in line
                   for line in installs), f"no install step puts {name} there"


ROS_UNIT = ROOT / "deploy" / "systemd" / "tactedge-ros.service"


def test_the_ros_unit_starts_after_the_daemon_and_can_reach_its_socket() -> None:
    text = ROS_UNIT.read_text()
    assert re.search(r"^After=.*\btactedge\.service\b", text, re.M)
    assert re.search(r"^ExecStart=/usr/bin/tactedge ros /run/tactedge/tactedge\.sock", text,
                     re.M)
    assert "SupplementaryGroups=tactedge" in text  # /run/tactedge is 0750 tactedge
    assert "SuccessExitStatus=143" in text  # its SIGTERM exit is a clean stop
    assert not re.search(r"^(IPAddressDeny|PrivateDevices)=", text, re.M)  # DDS needs both
    readme = (ROS_UNIT.parent / "README.md").read_text()
    docs = re.findall(r"^Documentation=(\S+)", text, re.M)
    assert docs
    for uri in docs:
        name = uri.removeprefix("file:///usr/share/doc/tactedge/")
        assert (ROOT / "docs" / name).is_file() and f"docs/{name}" in readme, uri


def test_systemd_analyze_verify_the_ros_unit(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "tactedge"
    if not exe.exists():
        pytest.skip(f"no tactedge entry point at {exe}")
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed")
    for unit in (UNIT, ROS_UNIT):  # After=/Wants= name the daemon's unit: verify both
        (tmp_path / unit.name).write_text(unit.read_text().replace("/usr/bin/tactedge",
                                                                   str(exe)))
    out = subprocess.run(["systemd-analyze", "verify", str(tmp_path / ROS_UNIT.name)],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    problems = [line for line in (out.stdout + out.stderr).splitlines()
                if "tactedge-ros.service" in line]
    assert out.returncode == 0 and not problems, out.stdout + out.stderr
