"""Reloads are prepared off the serving loop: nobody waits on them but who asked.

The service runs in a thread of this process (its real loop, socket and skin), with
the preparation held on an event, so what happens *while* a reload is prepared is
seen without relying on how long a preparation takes.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from daemon_harness import HANG_S, LineClient, ServiceThread
from daemon_harness import until as until_true
from runtime_bundles import write_bundle

from tactedge.daemon.config import DaemonConfig
from tactedge.daemon.reloader import Reloader
from tactedge.daemon.service import Service
from tactedge.errors import BundleCorruptError


class Held:
    """A running service whose reload preparations wait for ``gate``."""

    def __init__(self, tmp: Path) -> None:
        self.models = tmp / "models"
        self.models.mkdir()
        live = write_bundle(self.models / "live.onnx")
        write_bundle(self.models / "other.onnx", seed=7)
        write_bundle(self.models / "third.onnx", seed=9)
        self.socket = tmp / "d.sock"
        # real time (the tiny model: a window every 5 frames, 150 a second): clients that
        # read now and then are never disconnected for stalling
        self.svc = Service(DaemonConfig(source="sim://?material=1&seed=3", model=str(live),
                                        models_dir=str(self.models), socket=str(self.socket)))
        self.gate = threading.Event()
        self.calls: list[tuple[str, float]] = []
        real = self.svc._reloader._prepare

        def held(path: Path) -> Any:
            self.calls.append((path.name, time.monotonic()))
            assert self.gate.wait(HANG_S), "the test never opened the gate"
            return real(path)

        self.svc._reloader._prepare = held
        self.runner = ServiceThread(self.svc, tmp)  # returns once READY=1 came

    def client(self, events: str = "[]") -> LineClient:
        """A client subscribed to ``events`` (default: replies only)."""
        c = LineClient(self.socket)
        assert c.reply(f'subscribe {{"events": {events}}}')["ok"]
        return c

    def wait_calls(self, n: int) -> None:
        until_true(lambda: len(self.calls) >= n)

    def stop(self) -> None:
        self.gate.set()
        self.runner.stop()


@pytest.fixture
def held(tmp_path: Path) -> Iterator[Held]:
    h = Held(tmp_path)
    try:
        yield h
    finally:
        h.stop()


def reply_of(c: LineClient) -> dict[str, Any]:
    return c.until(lambda e: e["event"] == "reply")


def nothing_for(c: LineClient, seconds: float) -> bool:
    """True if nothing comes within ``seconds`` (a slow daemon only makes it truer)."""
    if c.buf:
        return False  # part of a line is here already
    c.sock.settimeout(seconds)
    try:
        c.sock.recv(1, socket.MSG_PEEK)  # data (or the end of the connection) came
        return False
    except TimeoutError:
        return True
    finally:
        c.sock.settimeout(HANG_S)


def test_predictions_and_other_clients_go_on_while_a_reload_is_prepared(held: Held) -> None:
    watcher = held.client('["model"]')
    predictions = held.client('["prediction"]')
    first = watcher.hello["model"]["digest"]
    asker = held.client()
    asker.send('reload {"model": "other.onnx", "id": "r"}\nstatus {"id": "s"}')
    held.wait_calls(1)
    # the preparation is held: the loop must still classify and answer everyone else
    seqs = [predictions.until(lambda e: e["event"] == "prediction")["seq"] for _ in range(20)]
    assert seqs == sorted(seqs) and len(set(seqs)) == 20
    assert not held.gate.is_set()
    other = held.client()
    assert other.reply('status {"id": 1}')["ok"] is True
    # ...but the asker's status waits behind its reload's reply (replies in request order)
    assert nothing_for(asker, 0.3)
    held.gate.set()
    ev = watcher.until(lambda e: e["event"] == "model")
    assert ev["ok"] and ev["requested"] == "other.onnx" and ev["model"]["digest"] != first
    r = asker.read()
    assert (r["event"], r["request"], r["id"], r["ok"]) == ("reply", "reload", "r", True)
    assert r["model"]["digest"] == ev["model"]["digest"]
    s = asker.read()
    assert (s["request"], s["id"]) == ("status", "s")
    p = predictions.until(lambda e: e["event"] == "prediction" and e["model"] != first)
    assert p["model"] == ev["model"]["digest"]


def test_reload_requests_that_pile_up_cost_two_preparations(held: Held) -> None:
    a = held.client()
    a.send('reload {"model": "other.onnx", "id": "a"}')
    held.wait_calls(1)  # a's preparation runs (held)
    waiting = [held.client() for _ in range(3)]
    for i, c in enumerate(waiting):  # the same model: they all join the one pending job
        c.send(f'reload {{"model": "other.onnx", "id": {i}}}')
    # one client's burst: ten reloads of one model and a status, in one write
    burst = held.client()
    burst.send("\n".join([f'reload {{"model": "other.onnx", "id": {i}}}' for i in range(10)]
                         + ['status {"id": "after"}']))
    rel = held.svc._reloader  # 3 clients + the burst's first join the pending job
    until_true(lambda: rel.pending is not None and len(rel.pending.waiters) == 4)
    late = held.client()  # another model replaces the pending job
    late.send('reload {"model": "third.onnx", "id": "late"}')
    for i, c in enumerate(waiting):
        r = reply_of(c)
        assert (r["id"], r["ok"]) == (i, False) and "superseded" in r["error"]
        assert "third.onnx" in r["error"]
    t_open = time.monotonic()
    held.gate.set()
    assert reply_of(a)["ok"] is True
    r = reply_of(late)
    assert (r["id"], r["ok"]) == ("late", True)
    assert r["model"]["path"].endswith("third.onnx")
    # the burst was sent before "late": all ten of its reloads lose to it, the first
    # with the other clients', the nine held behind it when they reach the loop
    replies = [reply_of(burst) for _ in range(11)]
    assert [x["id"] for x in replies] == [*range(10), "after"]
    assert not any(x["ok"] for x in replies[:10]) and replies[10]["ok"]
    assert all("superseded" in x["error"] and "third.onnx" in x["error"] for x in replies[:10])
    assert replies[-1]["request"] == "status"
    names = [n for n, _ in held.calls]
    assert names == ["other.onnx", "third.onnx"], names
    # the second preparation started at least the interval after the first had finished
    assert held.calls[1][1] - t_open >= held.svc._reloader.min_interval
    counts = held.client().reply("status")["status"]["reloads"]
    assert counts == {"ok": 2, "failed": 0, "superseded": 2}


def test_a_client_burst_of_one_model_costs_one_preparation(held: Held) -> None:
    a = held.client()
    a.send('reload {"model": "other.onnx", "id": "first"}')
    held.wait_calls(1)
    a.send("\n".join([f'reload {{"model": "third.onnx", "id": {i}}}' for i in range(10)]
                     + ['status {"id": "after"}']))
    # all eleven lines read and held behind the first reload before its preparation may end:
    # on a loaded machine the loop could otherwise read some of them only after the next
    # preparation started, and they would cost one more
    until_true(lambda: sum(len(v) for v in list(held.svc._held.values())) == 11)
    held.gate.set()
    replies = [a.read() for _ in range(12)]
    assert [x["id"] for x in replies] == ["first", *range(10), "after"]
    assert all(x["ok"] for x in replies), replies
    assert all(x["model"]["path"].endswith("third.onnx") for x in replies[1:11])
    assert [n for n, _ in held.calls] == ["other.onnx", "third.onnx"]


def test_sighup_during_a_preparation_rereads_the_file_after_it(held: Held) -> None:
    c = held.client('["model"]')
    held.svc._hup = True
    held.wait_calls(1)
    held.svc._hup = True  # the file may have changed after the running one read it
    until_true(lambda: held.svc._reloader.pending is not None)
    held.gate.set()
    evs = [c.until(lambda e: e["event"] == "model") for _ in range(2)]
    assert [e["origin"] for e in evs] == ["SIGHUP", "SIGHUP"] and all(e["ok"] for e in evs)
    assert [n for n, _ in held.calls] == ["live.onnx", "live.onnx"]


def test_a_preparation_that_raises_anything_is_a_refusal() -> None:
    started: list[str] = []

    def prepare(path: Path) -> Any:
        if path.name == "corrupt.onnx":
            raise BundleCorruptError("not an ONNX model")
        raise MemoryError("out of memory")

    r = Reloader(prepare, lambda job: started.append(job.path.name), min_interval=0.0)
    for name in ("corrupt.onnx", "odd.onnx"):
        lost, winner = r.request(None, "SIGHUP", Path(name))
        assert lost is None and winner.path.name == name
        end = time.monotonic() + HANG_S
        while (done := r.step(time.monotonic())) is None:
            assert time.monotonic() < end
            time.sleep(0.001)
        assert done.prepared is None and done.error
    assert started == ["corrupt.onnx", "odd.onnx"]
    assert not r.active


def test_what_a_client_sends_behind_its_reload_gets_one_reply_each(held: Held) -> None:
    a = held.client()
    a.send('reload {"model": "other.onnx", "id": "r"}')
    held.wait_calls(1)
    lines = [f'{{"request": "status", "id": {i}}}' if i % 2 else "{not json" for i in range(80)]
    a.send("\n".join(lines))
    # all of them wait behind the reload's reply (what is beyond MAX_IN_FLIGHT waits
    # unread in the socket): nothing comes before it, not even a refusal
    assert nothing_for(a, 0.3)
    held.gate.set()
    r = a.read()
    assert (r["request"], r["id"], r["ok"]) == ("reload", "r", True)
    late = [a.read() for _ in range(80)]
    assert [e.get("id") for e in late] == [i if i % 2 else None for i in range(80)]
    assert all(e["ok"] == bool(i % 2) for i, e in enumerate(late))
    assert nothing_for(a, 0.3)  # one reply per request, no more
