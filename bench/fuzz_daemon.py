#!/usr/bin/env python3
"""Fuzz the daemon's socket protocol: random request lines from several clients at once.

    python -m tactedge.bench.fuzz_daemon --minutes 10 [--clients 6] [--seed 1] [--json]

Runs the real ``tactedge daemon`` (a real-time ``sim://`` skin, ``--models-dir`` set)
and, round after round, connects ``--clients`` clients that each send a few hundred
random request lines — every kind (``status``, ``reload``, ``subscribe``, unknown
ones), in both forms (JSON object, shell word), with random field types, lengths and
encodings (lone surrogates escaped and raw, invalid UTF-8, over-long lines, deep
nesting, hostile model names, valid ones) — split into random writes, while they read
the replies. A subscriber reads every prediction meanwhile. It counts:

* requests sent, and replies: every line must get exactly one reply, in order (a
  reply carries the line's ``id`` exactly when the line is readable JSON with a valid
  id; ``lost`` = lines without their reply, ``misordered`` = replies whose id is not
  the next line's);
* daemon exits (the daemon is restarted after one, and the run goes on);
* missed predictions at the subscriber (gaps in ``seq`` and ``dropped`` counts);
* the daemon's RSS at the start and at the end (``VmRSS``).

Exit status 1 unless there were zero exits, lost and misordered replies and missed
predictions. The test suite runs a few rounds of it (``tests/test_daemon_fuzz.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tactedge.runtime.bundle import default_model_path

HANG_S = 60.0  # a guard against a wedged daemon, never a timing expectation
HANG_S_POLLS = 1200  # x 0.05 s
MAX_LINE = 4096  # docs/daemon-protocol.md §5
KINDS = ("status", "reload", "subscribe")
EVENTS = ("prediction", "status", "model")


# -- lines ----------------------------------------------------------------------------------


def _text(rng: random.Random, models: list[str]) -> str:
    """A string field: names that exist, hostile names, random unicode, lengths to 300."""
    pick = rng.random()
    if pick < 0.05 and models:
        return rng.choice(models)
    if pick < 0.45:
        return rng.choice(["../etc/passwd", ".hidden", "a/b", "a\\b", "\0", "", ".", "..",
                           "\ud800", "\udfff", "x\ud800y", "missing.onnx", "a" * 256,
                           "é" * 200, "\u202e", "con", " ", "\n", "nul\x00l", "🙂" * 70])
    alphabet = "abc./\\-_ \t\"'{}[]:,\x7f\u00e9\u4e2d\ud800\U0001f642\n\r"
    return "".join(rng.choice(alphabet) for _ in range(rng.randint(0, rng.choice([8, 40, 300]))))


def _value(rng: random.Random, models: list[str], depth: int = 0) -> Any:
    pick = rng.random()
    if pick < 0.35:
        return _text(rng, models)
    if pick < 0.5:
        return rng.choice([0, -1, 1, 2**31, -(2**63), 10**30, rng.randint(-9, 9)])
    if pick < 0.6:
        return rng.choice([0.5, -0.0, 1e308, 1e-308, 3.14])
    if pick < 0.7:
        return rng.choice([True, False, None])
    if depth > 2:
        return None
    if pick < 0.85:
        return [_value(rng, models, depth + 1) for _ in range(rng.randint(0, 4))]
    return {_text(rng, []): _value(rng, models, depth + 1) for _ in range(rng.randint(0, 3))}


def _args(rng: random.Random, kind: Any, models: list[str]) -> dict[str, Any]:
    args: dict[str, Any] = {}
    # A reload that reads a file makes its client's later requests wait for its reply,
    # and preparations are spaced 0.5 s apart: a few of them, most names refused unread.
    if kind == "reload" and rng.random() < 0.97:
        if rng.random() < 0.03:
            args["model"] = rng.choice(models)
        else:
            args["model"] = _text(rng, []) if rng.random() < 0.8 else _value(rng, [])
    if kind == "subscribe":
        if rng.random() < 0.6:
            args["events"] = (rng.sample(EVENTS, rng.randint(0, 3)) if rng.random() < 0.6
                              else _value(rng, models))
        if rng.random() < 0.5:
            args["probabilities"] = rng.random() < 0.5 if rng.random() < 0.7 else _value(
                rng, models)
    if rng.random() < 0.15:
        args[_text(rng, [])] = _value(rng, models)  # an unknown argument
    return args


def make_line(rng: random.Random, n: int, models: list[str]) -> tuple[bytes, Any]:
    """One request line (without its newline) and the ``id`` its reply must carry (None:
    none). ``n`` makes each valid id unique."""
    pick = rng.random()
    if pick < 0.2:  # junk: never an id
        junk: list[Callable[[], bytes]] = [
            lambda: b"",
            lambda: b"   \t",
            lambda: bytes(rng.randrange(256) for _ in range(rng.randint(1, 200))).replace(
                b"\n", b"?"),
            lambda: b"\xff\xfe" + b"status",
            lambda: b"[" * rng.choice([10, 1000, 4000]),
            lambda: b'{"request": "status", "id": ' + b"9" * 5000 + b"}",
            lambda: b"x" * rng.choice([4097, 9000, 20000]),
            lambda: b'{"request": "status"',
            lambda: b"status {",
            lambda: b"reload 5",
            lambda: rng.choice(["status", "reload", "subscribe", "bogus", "STATUS"]).encode(),
        ]
        return rng.choice(junk)(), None
    kind: Any = rng.choice(KINDS) if rng.random() < 0.85 else _value(rng, models)
    args = _args(rng, kind, models)
    r = rng.random()
    rid: Any
    if r < 0.5:
        rid, expect = n, n
    elif r < 0.75:
        rid = f"r{n}-" + _text(rng, [])[:20]
        expect = rid
    elif r < 0.85:
        rid, expect = rng.choice([True, 1.5, None, [n], {"n": n}]), None
    else:
        rid, expect = None, None
    doc: dict[str, Any] = dict(args)
    if rid is not None:
        doc["id"] = rid
    ascii_only = rng.random() < 0.6
    if isinstance(kind, str) and kind in KINDS and rng.random() < 0.3:  # the shell form
        rest = json.dumps(doc, ensure_ascii=ascii_only) if doc or rng.random() < 0.5 else ""
        text = kind + (" " + rest if rest else "")
    else:
        doc = {"request": kind, **doc} if rng.random() < 0.95 else doc
        text = json.dumps(doc, ensure_ascii=ascii_only)
    try:
        line = text.encode("utf-8")
    except UnicodeEncodeError:  # a raw lone surrogate: bytes that are not UTF-8
        line, expect = text.encode("utf-8", "surrogatepass"), None
    if len(line) > MAX_LINE or b"\n" in line:
        expect = None  # refused unread (too long), or not one line
        line = line.replace(b"\n", b" ")
    return line, expect


# -- the daemon -----------------------------------------------------------------------------


@dataclass
class Figures:
    requests: int = 0
    replies: int = 0
    lost: int = 0
    misordered: int = 0
    daemon_exits: int = 0
    predictions: int = 0
    missed_predictions: int = 0
    rounds: int = 0
    clients_left: int = 0  # fuzz clients still connected at the end (all had closed)
    rss_ready_mb: float | None = None  # at READY=1
    rss_start_mb: float | None = None  # after the first round (warm: sessions, buffers)
    rss_end_mb: float | None = None
    # RSS after each round; a sample may fall inside a reload, while a second session is
    # alive: the lowest of the first and of the last ten rounds compare like with like
    rss_rounds_mb: list[float] = field(default_factory=list)
    rss_floor_first_mb: float | None = None
    rss_floor_last_mb: float | None = None
    seconds: float = 0.0
    failures: list[str] = field(default_factory=list)


class DaemonProc:
    def __init__(self, work: Path, model: Path, models: Path, source: str, stride: int) -> None:
        self.sock = work / "d.sock"
        self.log = work / "daemon.log"
        notify = work / f"notify-{time.monotonic_ns()}"
        nsock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        nsock.bind(str(notify))
        nsock.settimeout(0.2)
        env = {**os.environ, "NOTIFY_SOCKET": str(notify)}
        env.pop("WATCHDOG_USEC", None)
        cmd = [sys.executable, "-m", "tactedge", "daemon", "--source", source,
               "--socket", str(self.sock), "--model", str(model), "--models-dir", str(models),
               "--stride", str(stride), "--max-clients", "64"]
        with open(self.log, "ab") as logf:
            self.proc = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=logf,
                                         stderr=subprocess.STDOUT)
        end = time.monotonic() + HANG_S
        try:
            while True:  # READY=1: the socket listens
                if self.proc.poll() is not None or time.monotonic() > end:
                    raise SystemExit("the daemon did not start:\n" + self.tail())
                try:
                    if nsock.recv(4096).startswith(b"READY=1"):
                        break
                except TimeoutError:
                    continue
        finally:
            nsock.close()
            notify.unlink(missing_ok=True)

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:]

    def alive(self) -> bool:
        return self.proc.poll() is None

    def rss_mb(self) -> float | None:
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        except OSError:
            pass
        return None

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(HANG_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def _connect(path: Path) -> tuple[socket.socket, bytearray, dict[str, Any]]:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(HANG_S)
    s.connect(str(path))
    buf = bytearray()
    return s, buf, json.loads(_read_line(s, buf))


def _read_line(s: socket.socket, buf: bytearray) -> bytes:
    while True:
        nl = buf.find(b"\n")
        if nl >= 0:
            line = bytes(buf[:nl])
            del buf[: nl + 1]
            return line
        data = s.recv(65536)
        if not data:
            raise EOFError("the daemon closed the connection")
        buf += data


class Subscriber(threading.Thread):
    """Reads every prediction; counts what it missed (gaps in seq, ``dropped``)."""

    def __init__(self, path: Path) -> None:
        super().__init__(daemon=True, name="fuzz-subscriber")
        self.sock, self.buf, self.hello = _connect(path)
        self.sock.sendall(b'subscribe {"events": ["prediction"], "id": "sub"}\n')
        self.seen = 0
        self.missed = 0
        self.last: int | None = None
        self.error: str | None = None
        self.subscribed = threading.Event()
        self.start()

    def run(self) -> None:
        try:
            while True:
                ev = json.loads(_read_line(self.sock, self.buf))
                if ev.get("event") == "reply" and ev.get("id") == "sub":
                    self.subscribed.set()
                if ev.get("event") != "prediction" or not self.subscribed.is_set():
                    continue
                self.seen += 1
                self.missed += int(ev.get("dropped", 0))
                if self.last is not None and ev["seq"] != self.last + 1:
                    self.missed += max(0, ev["seq"] - self.last - 1)
                self.last = ev["seq"]
        except (OSError, EOFError, ValueError) as exc:
            self.error = f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        self.sock.close()
        self.join(5)


def fuzz_client(path: Path, rng: random.Random, lines: int, models: list[str],
                first_id: int) -> dict[str, Any]:
    """Send ``lines`` random lines in random writes (from a writer thread) while reading
    replies; compare each reply with the line it answers."""
    plan = [make_line(rng, first_id + i, models) for i in range(lines)]
    s, buf, hello = _connect(path)
    chunks: list[bytes] = []
    data = b"".join(line + b"\n" for line, _ in plan)
    at = 0
    while at < len(data):
        step = rng.choice([1, 7, 100, 1000, 5000, 30000])
        chunks.append(data[at : at + step])
        at += step
    sent_err: list[str] = []

    def write() -> None:
        try:
            for c in chunks:
                s.sendall(c)
        except OSError as exc:
            sent_err.append(str(exc))

    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    got = 0
    misordered = 0
    error = None
    try:
        while got < len(plan):
            ev = json.loads(_read_line(s, buf))
            if ev.get("event") != "reply":
                if ev.get("event") in ("bye", "error"):
                    error = f"daemon sent {ev}"
                    break
                continue
            if ev.get("id") != plan[got][1]:
                misordered += 1
            got += 1
    except (OSError, EOFError, ValueError) as exc:
        error = f"{type(exc).__name__}: {exc}"
    writer.join(HANG_S)
    s.close()
    return {"requests": len(plan), "replies": got, "lost": len(plan) - got,
            "misordered": misordered, "error": error or (sent_err[0] if sent_err else None)}


def run(work: Path, *, seconds: float | None = None, rounds: int | None = None,
        clients: int = 6, lines: int = 300, seed: int = 1, model: Path | None = None,
        source: str = "sim://?material=3&seed=5", stride: int = 75,
        progress: bool = False) -> Figures:
    """Fuzz until ``seconds`` have passed or ``rounds`` are done (one of them)."""
    if model is None:

        model = default_model_path()
    models = work / "models"
    models.mkdir(parents=True, exist_ok=True)
    shutil.copy(model, models / "good.onnx")
    shutil.copy(model, models / "also-good.onnx")
    (models / "torn.onnx").write_bytes(model.read_bytes()[:300])
    names = ["good.onnx", "also-good.onnx", "torn.onnx"]
    rng = random.Random(seed)
    fig = Figures()
    t0 = time.monotonic()
    d = DaemonProc(work, models / "good.onnx", models, source, stride)
    fig.rss_ready_mb = d.rss_mb()
    sub = Subscriber(d.sock)
    next_id = 1
    try:
        while True:
            if rounds is not None and fig.rounds >= rounds:
                break
            if seconds is not None and time.monotonic() - t0 >= seconds:
                break
            seeds = [rng.randrange(2**32) for _ in range(clients)]
            results: list[dict[str, Any]] = [{} for _ in range(clients)]

            def one(i: int, first: int) -> None:
                results[i] = fuzz_client(d.sock, random.Random(seeds[i]), lines, names, first)  # noqa: B023

            threads = [threading.Thread(target=one, args=(i, next_id + i * lines))
                       for i in range(clients)]
            next_id += clients * lines
            for t in threads:
                t.start()
            for t in threads:
                t.join(HANG_S * 5)
            fig.rounds += 1
            rss = d.rss_mb()
            if rss is not None:
                fig.rss_rounds_mb.append(round(rss, 1))
            if fig.rounds == 1:
                fig.rss_start_mb = rss
            for r in results:
                for k in ("requests", "replies", "lost", "misordered"):
                    setattr(fig, k, getattr(fig, k) + int(r.get(k, 0)))
                if r.get("error") and len(fig.failures) < 20:
                    fig.failures.append(str(r["error"]))
            if not d.alive():
                fig.daemon_exits += 1
                fig.failures.append(f"daemon exited {d.proc.returncode}: {d.tail()[-500:]}")
                fig.predictions += sub.seen
                fig.missed_predictions += sub.missed
                sub.close()
                d = DaemonProc(work, models / "good.onnx", models, source, stride)
                sub = Subscriber(d.sock)
            if progress and fig.rounds % 10 == 0:
                print(f"{time.monotonic() - t0:7.0f} s  rounds {fig.rounds}  requests "
                      f"{fig.requests}  lost {fig.lost}  misordered {fig.misordered}  exits "
                      f"{fig.daemon_exits}  predictions {fig.predictions + sub.seen}  missed "
                      f"{fig.missed_predictions + sub.missed}  RSS {d.rss_mb()} MB", flush=True)
        # the daemon still answers, the subscriber still reads, and no fuzz client is
        # still held (each closed its connection: the daemon must have let it go)
        s, buf, _ = _connect(d.sock)
        s.sendall(b'subscribe {"events": []}\n')
        for _ in range(HANG_S_POLLS):
            s.sendall(b'{"request": "status", "id": "last"}\n')
            while (ev := json.loads(_read_line(s, buf))).get("id") != "last":
                pass
            fig.clients_left = int(ev["status"]["clients"]["connected"]) - 2
            if fig.clients_left == 0:
                break
            time.sleep(0.05)  # a closed connection is seen within the server's period
        s.close()
        fig.rss_end_mb = d.rss_mb()
        if fig.rss_rounds_mb:
            fig.rss_floor_first_mb = min(fig.rss_rounds_mb[:10])
            fig.rss_floor_last_mb = min(fig.rss_rounds_mb[-10:])
        if sub.error is not None:
            fig.failures.append(f"subscriber: {sub.error}")
    finally:
        fig.predictions += sub.seen
        fig.missed_predictions += sub.missed
        sub.close()
        rc = d.stop()
        if rc != 0:
            fig.daemon_exits += 1
            fig.failures.append(f"daemon exited {rc} on SIGTERM: {d.tail()[-500:]}")
        fig.seconds = round(time.monotonic() - t0, 1)
    return fig


def passed(fig: Figures) -> bool:
    return (fig.daemon_exits == 0 and fig.lost == 0 and fig.misordered == 0
            and fig.missed_predictions == 0 and not fig.failures and fig.predictions > 0
            and fig.clients_left == 0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--clients", type=int, default=6)
    ap.add_argument("--lines", type=int, default=300, help="lines per client per round")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="tactedge-fuzz-"))
    fig = run(work, seconds=args.minutes * 60, clients=args.clients, lines=args.lines,
              seed=args.seed, progress=not args.json)
    if args.json:
        print(json.dumps(asdict(fig)))
    else:
        for k, v in asdict(fig).items():
            print(f"{k:>20}: {v}")
        print("PASS" if passed(fig) else "FAIL")
    return 0 if passed(fig) else 1


if __name__ == "__main__":
    sys.exit(main())
