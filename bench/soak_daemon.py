#!/usr/bin/env python3
"""Soak the daemon: a faulty simulated skin, unruly clients, bad reloads; then account.

    python -m tactedge.bench.soak_daemon --minutes 30 [--json] [--workdir DIR]

Runs the real ``tactedge daemon`` process on ``sim://`` in real time with a
fault mix (dropped and corrupted reports, the skin unplugged and replugged about
once a minute, device resets) and, while it runs:

* a steady client subscribed to everything for the whole run;
* clients joining and leaving: reading a few events and closing, closing
  without reading, vanishing with unread data, reconnecting;
* stalling clients that subscribe with probabilities and never read (the daemon
  must drop their oldest events and then disconnect them);
* malformed, oversized and unknown requests;
* reloads in the middle: a corrupt bundle, a bundle of another geometry (both
  must be refused while the old model keeps serving), a good one, and SIGHUP;
* a flood: one client sends 20 reloads of a good bundle in one write; all must be
  answered, by at most 3 preparations, and (a goal) no frame may be lost to the
  skin's buffer overflowing meanwhile.

At the end, with a stalled client still connected, it checks (every check is
in the output; the exit code is 1 unless all pass):

* frame accounting, from the counters of the daemon's last ``status`` event
  (``source`` = the decoder's counters, ``stream`` = the windower's), see
  :func:`account`;
* zero unhandled exceptions in the daemon's log (no ``Traceback``, no
  ``Exception in thread``);
* RSS growth <= 5 MB from minute 5 to the end (from half-time in soaks shorter
  than 10 minutes: a short soak reports it, it does not judge it), judged on the
  peaks: the highest RSS of the last two minutes less the highest of minutes 5-7
  (:func:`rss_growth`). RSS sawed between two levels about 4 MB apart all through a
  soak (a Zen 5, 2026-12-24: every refused reload request trimmed the heap, which
  the serving loop re-touched at once; fixed, ``docs/daemon.md``), and a process's
  heap may still move that way, so the difference of two single samples (also
  reported) measures such a phase as much as any leak;
* the daemon still serves: a new client gets ``hello`` and predictions;
* SIGTERM: exit 0 within 2 s, the socket file gone.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tactedge.bench.soak_clients import (
    FLOOD,
    Conn,
    Tally,
    churn_client,
    reload_flood,
    stalling_client,
    steady_client,
)
from tactedge.machine import cpu_label
from tactedge.runtime.bundle import default_model_path
from tactedge.runtime.integrity import seal
from tactedge.runtime.metadata import METADATA_KEY, BundleMetadata
from tactedge.runtime.onnx_props import read_props, with_props

REPORTS_PER_S = 375  # 750 Hz, two frames per HID report
RSS_GROWTH_MB = 5.0


# -- bundles ------------------------------------------------------------------------------


def make_bundles(models: Path) -> dict[str, Path]:
    """good.onnx (the shipped model), good2.onnx (a copy), corrupt.onnx (truncated),
    rate1000.onnx (the shipped model relabelled for a 1000 Hz skin, properly sealed)."""

    models.mkdir(parents=True, exist_ok=True)
    src = default_model_path()
    data = src.read_bytes()
    out = {"good": models / "good.onnx", "good2": models / "good2.onnx",
           "corrupt": models / "corrupt.onnx", "geometry": models / "rate1000.onnx"}
    out["good"].write_bytes(data)
    out["good2"].write_bytes(data)
    out["corrupt"].write_bytes(data[: len(data) // 3])
    out["geometry"].write_bytes(_other_geometry(data))
    return out


def _other_geometry(data: bytes) -> bytes:
    props = read_props(data)
    doc = json.loads(props[METADATA_KEY])
    doc["geometry"]["rate_hz"] = 1000.0

    def build(integrity: dict[str, Any]) -> bytes:
        doc["report"]["integrity"] = integrity
        text = BundleMetadata.from_dict(doc).to_json()
        return with_props(data, {**props, METADATA_KEY: text})

    sealed, _ = seal(build)
    return sealed


# -- the daemon ---------------------------------------------------------------------------


def _rss_kb(pid: int, key: str = "VmRSS") -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return -1


def start_daemon(work: Path, minutes: float, seed: int) -> tuple[subprocess.Popen[bytes], Path,
                                                                  Path, str]:
    sock = work / "d.sock"
    log = work / "daemon.log"
    p_unplug = 1.0 / (60 * REPORTS_PER_S)  # about once a minute
    # a gap every ~4 s (a window spans 1.33 s: about a third of them are dropped), a
    # reset every ~5 min, an unplug every ~minute and one early on, so short soaks see it
    faults = f"drop:0.0003,corrupt:0.0003,reset:{1.0 / (300 * REPORTS_PER_S):.3g}," \
             f"unplug:{p_unplug:.3g},unplug@{int(REPORTS_PER_S * 8)}"
    url = f"sim://?material=3&seed={seed}&reconnect=1&downtime=1.0&faults={faults}"
    cmd = [sys.executable, "-m", "tactedge", "daemon", "--source", url,
           "--socket", str(sock), "--model", str(work / "models" / "good.onnx"),
           "--models-dir", str(work / "models"), "--stride", "75",
           "--log-format", "json", "--stall-timeout", "2"]
    logf = open(log, "wb")  # noqa: SIM115 - the daemon writes it until it exits
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT,
                            env=env)
    logf.close()
    deadline = time.monotonic() + 30
    while not sock.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit("the daemon did not start:\n" + log.read_text(errors="replace"))
        time.sleep(0.05)
    return proc, sock, log, url


# -- clients ------------------------------------------------------------------------------




def account(status: dict[str, Any]) -> dict[str, Any]:
    """The frame and window accounting, from one ``status`` event.

    Three sets of counters, kept by three different parts: ``source.injected``
    (what the simulated skin did: :class:`tactedge.sources.sim.SimCounters`),
    ``source.counters`` (what the decoder saw) and ``stream`` (what the windower and
    the model did: ``StreamStats``). The checks:

    * every frame the skin numbered is decoded, or went in a dropped or a corrupted
      report, or was skipped by a device-buffer overflow:
      ``injected.frames = counters.frames + dropped_frames + corrupted_frames +
      overflow_frames``;
    * every corrupt report on the wire was refused by the decoder:
      ``crc_errors + malformed = injected.corrupted``;
    * every decoded frame was windowed: ``counters.frames = stream.frames``;
    * every window had exactly one fate: ``windows = dropped_gap + no_contact +
      predictions``.

    ``stream.lost_frames`` (the sum of ``lost_before``) is reported beside
    ``counters.lost``: it exceeds it by one for each gap of unknown size (a
    reconnect, a reboot first seen at sequence 0).
    """
    src = status["source"]["counters"]
    inj = status["source"].get("injected") or {}
    st = status["stream"]
    checks = {
        "skin frames = decoded + dropped + corrupted + overflow": bool(inj) and
            inj["frames"] == src["frames"] + inj["dropped_frames"] + inj["corrupted_frames"]
            + inj["overflow_frames"],
        "corrupt reports sent = refused": bool(inj) and
            src["crc_errors"] + src["malformed"] == inj["corrupted"],
        "decoded = windowed": src["frames"] == st["frames"],
        "published = classified + no-contact":
            status.get("predictions") == st["predictions"] + st["no_contact"],
        "windows = gap-dropped + no-contact + classified":
            st["windows"] == st["dropped_gap"] + st["no_contact"] + st["predictions"],
    }
    return {
        "skin_frames": inj.get("frames"),
        "frames_decoded": src["frames"],
        "frames_in_dropped_reports": inj.get("dropped_frames"),
        "frames_in_corrupt_reports": inj.get("corrupted_frames"),
        "frames_skipped_overflow": inj.get("overflow_frames"),
        "frames_windowed": st["frames"],
        "lost_by_sequence": src["lost"],
        "lost_in_stream": st["lost_frames"],
        "corrupt_reports": {"sent": inj.get("corrupted"), "crc_errors": src["crc_errors"],
                            "malformed": src["malformed"]},
        "unplugs": inj.get("unplugs"), "resets": inj.get("resets"),
        "disconnects": src["disconnects"], "reconnects": src["reconnects"],
        "gaps": st["gaps"],
        "windows": st["windows"],
        "dropped_gap": st["dropped_gap"],
        "no_contact": st["no_contact"],
        "classified": st["predictions"],
        "published": status.get("predictions"),
        "checks": checks,
    }


# -- the run ------------------------------------------------------------------------------


def soak(minutes: float, work: Path, seed: int = 7) -> dict[str, Any]:
    total = minutes * 60.0
    bundles = make_bundles(work / "models")
    proc, sock, log, url = start_daemon(work, minutes, seed)
    t0 = time.monotonic()
    stop = threading.Event()
    tally = Tally()
    threads = [threading.Thread(target=steady_client, args=(sock, stop, tally), daemon=True)]
    threads += [threading.Thread(target=churn_client, args=(sock, stop, tally, seed + i),
                                 daemon=True) for i in range(3)]
    threads += [threading.Thread(target=stalling_client, args=(sock, stop, tally), daemon=True)]
    for t in threads:
        t.start()
    rss: list[tuple[float, int]] = []
    plan = [(0.30, "corrupt"), (0.45, "geometry"), (0.52, "flood"), (0.60, "good2"),
            (0.75, "SIGHUP")]
    reloads: list[dict[str, Any]] = []
    flood: dict[str, Any] = {}
    try:
        while (now := time.monotonic() - t0) < total:
            if proc.poll() is not None:
                tally.error(f"the daemon exited early with {proc.returncode}")
                break
            rss.append((now, _rss_kb(proc.pid)))
            while plan and now >= plan[0][0] * total:
                _, what = plan.pop(0)
                if what == "flood":
                    flood = {**reload_flood(sock, bundles, tally), "at_s": round(now)}
                    continue
                reloads.append({**_reload(sock, proc, what, bundles, tally), "at_s": round(now)})
            time.sleep(min(1.0, max(0.05, total - now)))
        while plan:  # a very short soak still does every reload
            what = plan.pop(0)[1]
            if what == "flood":
                flood = reload_flood(sock, bundles, tally)
            else:
                reloads.append(_reload(sock, proc, what, bundles, tally))
        final = _final_status(sock)
        serves = _still_serves(sock)
        stalled = Conn(sock)  # a stalled client connected at SIGTERM time
        stalled.send('{"request":"subscribe","events":["prediction","status"],'
                     '"probabilities":true}')
        time.sleep(0.5)
        peak = _rss_kb(proc.pid, "VmHWM")
    finally:
        stop.set()
        t_term = time.monotonic()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            code: int | None = proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            code = None
        term_s = time.monotonic() - t_term
    for t in threads:
        t.join(5.0)
    text = log.read_text(errors="replace")
    tracebacks = text.count("Traceback") + text.count("Exception in thread")
    rss_from = 300.0 if total >= 600 else total / 2
    base = [kb for t, kb in rss if t >= rss_from]
    point = (rss[-1][1] - base[0]) / 1024 if base and rss else None
    growth = rss_growth(rss, rss_from, total)
    acct = account(final["status"]) if final.get("status") else None
    checks: dict[str, bool] = {
        "frame accounting": bool(acct and all(acct["checks"].values())),
        "no unhandled exceptions": tracebacks == 0,
        "still serves": serves,
        "no client errors": not tally.errors,
        "corrupt reload refused": _refused(reloads, "corrupt"),
        "other geometry refused": _refused(reloads, "geometry"),
        "good reload served": _served(reloads, "good2"),
        f"reload flood: {FLOOD} answered by <= 3 preparations": bool(
            flood.get("answered") == FLOOD and 1 <= flood.get("preparations", 0) <= 3),
        "SIGTERM exit 0": code == 0,
        "socket removed": not sock.exists(),
    }
    # Goals are measured against time or memory and so depend on the machine; the
    # checks above hold on any machine (the test suite asserts only those).
    goals: dict[str, bool] = {"SIGTERM to exit <= 2 s": term_s <= 2.0,
                              "no frame lost to overflow during the reload flood":
                                  flood.get("overflow_frames") == 0}
    if total >= 600:
        goals[f"RSS growth <= {RSS_GROWTH_MB:g} MB from minute 5"] = (
            growth is not None and growth <= RSS_GROWTH_MB)
    return {
        "minutes": minutes,
        "source": url,
        "cpu": cpu_label(),
        "passed": all(checks.values()) and all(goals.values()),
        "checks": checks,
        "goals": goals,
        "accounting": acct,
        "final_status": final.get("status"),
        "rss_mb": {"start": round(rss[0][1] / 1024, 1) if rss else None,
                   "at_" + ("minute_5" if total >= 600 else "half_time"):
                       round(base[0] / 1024, 1) if base else None,
                   "end": round(rss[-1][1] / 1024, 1) if rss else None,
                   "growth": None if growth is None else round(growth, 2),
                   "end_minus_first_sample": None if point is None else round(point, 2),
                   "peak": round(peak / 1024, 1),
                   # a sample a minute (the last one each minute), to tell a steady climb
                   # from steps at the reloads (their times: "reloads", "at_s")
                   "per_minute": _per_minute(rss)},
        "reloads": reloads,
        "reload_flood": flood,
        "clients": dict(sorted(tally.counts.items())),
        "client_errors": tally.errors[:20],
        "daemon_log": {"lines": text.count("\n"), "tracebacks": tracebacks},
        "sigterm": {"exit_code": code, "seconds": round(term_s, 3)},
    }


def _reload(sock: Path, proc: subprocess.Popen[bytes], what: str, bundles: dict[str, Path],
            tally: Tally) -> dict[str, Any]:
    c = Conn(sock)
    try:
        c.line()  # hello
        c.send('{"request":"subscribe","events":["model"]}')
        # the subscription must be in force before the reload publishes its event
        c.until(lambda e: e.get("event") == "reply" and e.get("request") == "subscribe", 10.0)
        # Every subscriber gets every model event, and the churning clients keep asking
        # for refused reloads ("../../etc/passwd"): wait for this reload's own event, or
        # another client's refusal is taken for this one's verdict.
        if what == "SIGHUP":
            proc.send_signal(signal.SIGHUP)
            ours = _model_event(origin="SIGHUP")
        else:
            name = bundles[what].name
            c.send(json.dumps({"request": "reload", "model": name, "id": what}))
            ours = _model_event(origin="request", requested=name)
        ev = c.until(ours, 30.0)
        return {"what": what, "event": ev}
    except (OSError, ValueError) as exc:
        tally.error(f"reload {what}: {type(exc).__name__}: {exc}")
        return {"what": what, "event": None}
    finally:
        c.close()


def rss_growth(rss: list[tuple[float, int]], start: float, total: float) -> float | None:
    """MB: the peak RSS of the last span less the peak of the first span from ``start``
    (span: two minutes, longer than the up-and-down RSS shows in a soak, or a quarter
    of a short soak). A leak raises every peak; memory that is taken and handed back
    over and over raises none of them."""
    span = 120.0 if total >= 600 else total / 4
    early = [kb for t, kb in rss if start <= t < start + span]
    late = [kb for t, kb in rss if t >= total - span]
    if not early or not late:
        return None
    return (max(late) - max(early)) / 1024


def _per_minute(rss: list[tuple[float, int]]) -> list[list[float]]:
    last: dict[int, int] = {}
    for t, kb in rss:
        last[int(t // 60)] = kb
    return [[m, round(kb / 1024, 1)] for m, kb in sorted(last.items())]


def _model_event(origin: str, requested: str | None = None) -> Callable[[dict[str, Any]], bool]:
    """The model event of one reload: its origin and, for a request, the file asked for."""
    def match(e: dict[str, Any]) -> bool:
        return (e.get("event") == "model" and e.get("origin") == origin
                and e.get("requested") == requested)
    return match


def _ok(ev: dict[str, Any] | None) -> bool | None:
    if not ev:
        return None
    return bool(ev.get("ok", ev.get("status") in ("loaded", "ok", "reloaded")))


def _refused(reloads: list[dict[str, Any]], what: str) -> bool:
    return any(r["what"] == what and _ok(r["event"]) is False for r in reloads)


def _served(reloads: list[dict[str, Any]], what: str) -> bool:
    return any(r["what"] == what and _ok(r["event"]) is True for r in reloads)


def _final_status(sock: Path) -> dict[str, Any]:
    c = Conn(sock)
    try:
        c.line()
        c.send('{"request":"status","id":"final"}')
        ev = c.until(lambda e: e.get("event") in ("status", "reply") and
                     e.get("id") == "final", 10.0)
        if ev is None:
            return {}
        return {"status": ev.get("status", ev)}
    finally:
        c.close()


def _still_serves(sock: Path) -> bool:
    c = Conn(sock)
    try:
        hello = c.line()
        c.send('{"request":"subscribe","events":["prediction"]}')
        ev = c.until(lambda e: e.get("event") == "prediction", 15.0)
        return bool(hello and hello.get("event") == "hello" and ev)
    except OSError:
        return False
    finally:
        c.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, required=True)
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    ap.add_argument("--workdir", type=Path, default=None, help="keep bundles and the log here")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)
    if not args.minutes > 0:
        ap.error("--minutes must be positive")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="tactedge-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        doc = soak(args.minutes, work, args.seed)
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        for name, ok in (*doc["checks"].items(), *doc["goals"].items()):
            print(f"{'ok    ' if ok else 'FAILED'} {name}")
        brief = {k: doc[k] for k in ("accounting", "rss_mb", "sigterm", "clients",
                                     "reload_flood")}
        brief["reloads"] = [{"what": r["what"], "at_s": r.get("at_s"), "ok": _ok(r["event"]),
                             "reason": (r["event"] or {}).get("reason")}
                            for r in doc["reloads"]]
        print(json.dumps(brief, indent=2))
    return 0 if doc["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
