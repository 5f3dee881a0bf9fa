"""``tactedge devices``: list connected skins on HID and on USB (bulk), with serials.

By default it looks for the protocol's VID:PID (``--vid/--pid`` change it,
``--any`` lists every HID/USB device). A bus whose library is missing is
reported, not fatal: a HID-only robot need not install pyusb.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from tactedge.errors import MissingDependencyError
from tactedge.sources import hid, usb
from tactedge.wire.decoder import TEST_PID, TEST_VID


def _hex(text: str) -> int:
    return int(text, 16)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vid", type=_hex, default=None, help="USB vendor id, hex (default 1209)")
    parser.add_argument("--pid", type=_hex, default=None, help="USB product id, hex (default 0001)")
    parser.add_argument("--any", action="store_true", help="list every HID and USB device")
    parser.add_argument("--bus", choices=("hid", "usb", "all"), default="all")
    parser.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    vid = None if args.any else (args.vid if args.vid is not None else TEST_VID)
    pid = None if args.any else (args.pid if args.pid is not None else TEST_PID)
    found: list[dict[str, Any]] = []
    problems: list[str] = []
    if args.bus in ("hid", "all"):
        try:
            found += hid.enumerate_hid(vid, pid)
        except MissingDependencyError as exc:
            problems.append(f"hid: {exc}")
        except OSError as exc:
            problems.append(f"hid: enumeration failed: {exc}")
    if args.bus in ("usb", "all"):
        try:
            found += usb.enumerate_usb(vid, pid)
        except MissingDependencyError as exc:
            problems.append(f"usb: {exc}")
        except (OSError, ValueError) as exc:
            problems.append(f"usb: enumeration failed: {exc}")
    for d in found:
        d["url"] = f"{d['bus']}://{d['vid']:04X}:{d['pid']:04X}" + (
            f"?serial={d['serial']}" if d["serial"] else ""
        )
    if args.json:
        print(json.dumps({"devices": found, "problems": problems}, indent=1))
        return 0
    if not found:
        what = "devices" if args.any else f"skins with VID:PID {vid:04X}:{pid:04X}"
        print(f"no {what} found")
    for d in found:
        serial = d["serial"] or "(serial unreadable: permission? see deploy/udev)"
        print(f"{d['url']:<40} {d['path']:<22} {serial} {d['product']}".rstrip())
    for p in problems:
        print(p)
    return 0
