"""Run a command under the syscall filter of a systemd unit, as systemd would apply it.

    python tests/unit_sandbox.py UNIT.service -- COMMAND [ARG...]

Reads the unit's ``SystemCallFilter=`` lines (the first without ``~`` starts an
allow list; each ``~`` line takes its sets out of it), expands every ``@set`` with
``systemd-analyze syscall-filter`` (systemd's own tables), and loads the result with
libseccomp (the ``pyseccomp`` bindings, or Debian's ``python3-seccomp``): a call not
allowed fails with ``SystemCallErrorNumber=`` (EPERM here), as in the unit. The
filter survives ``exec``; loading it sets no_new_privs, as ``NoNewPrivileges=yes``.
Exit 77 (with the reason on stderr) where a piece is missing.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

SKIP = 77


def unit_filter(unit: Path) -> tuple[list[str], str]:
    """The unit's SystemCallFilter= values in order, and its SystemCallErrorNumber=."""
    lines, errno_name = [], "EPERM"
    for raw in unit.read_text().splitlines():
        key, _, value = raw.strip().partition("=")
        if key == "SystemCallFilter":
            lines.append(value.strip())
        elif key == "SystemCallErrorNumber":
            errno_name = value.strip()
    return lines, errno_name


def expand(name: str, seen: set[str] | None = None) -> set[str]:
    """A syscall name, or every call of a ``@set`` (nested sets included)."""
    if not name.startswith("@"):
        return {name}
    seen = set() if seen is None else seen
    if name in seen:
        return set()
    seen.add(name)
    out = subprocess.run(["systemd-analyze", "syscall-filter", name], capture_output=True,
                         text=True, check=True, timeout=60).stdout
    calls: set[str] = set()
    for line in out.splitlines()[1:]:
        item = line.strip()
        if item and not item.startswith("#"):
            calls |= expand(item, seen)
    return calls


def allowed(values: list[str]) -> set[str]:
    allow: set[str] | None = None
    for value in values:
        deny = value.startswith("~")
        names = set().union(*(expand(n) for n in value.lstrip("~").split()))
        if allow is None:
            if deny:
                raise SystemExit("a deny-list filter first: not what this unit does")
            allow = names
        elif deny:
            allow -= names
        else:
            allow |= names
    return allow or set()


def main() -> int:
    if "--" not in sys.argv:
        raise SystemExit(__doc__)
    sep = sys.argv.index("--")
    unit, argv = Path(sys.argv[1]), sys.argv[sep + 1:]
    if shutil.which("systemd-analyze") is None:
        print("systemd-analyze is missing (apt-get install systemd)", file=sys.stderr)
        return SKIP
    try:
        import pyseccomp as seccomp
    except ImportError:
        try:
            import seccomp  # type: ignore[no-redef]  # Debian's python3-seccomp
        except ImportError:
            print("no libseccomp bindings (pip install pyseccomp)", file=sys.stderr)
            return SKIP
    values, errno_name = unit_filter(unit)
    calls = allowed(values)
    try:
        f = seccomp.SyscallFilter(seccomp.ERRNO(getattr(errno, errno_name)))
    except OSError as exc:  # libseccomp itself missing
        print(f"libseccomp unusable: {exc}", file=sys.stderr)
        return SKIP
    unknown = 0
    for name in sorted(calls):
        try:
            f.add_rule(seccomp.ALLOW, name)
        except (RuntimeError, ValueError, OSError):
            unknown += 1  # not a call of this architecture: systemd skips it too
    f.load()
    os.execvp(argv[0], argv)
    return 1  # not reached


if __name__ == "__main__":
    sys.exit(main())
