"""Replies in order: every request gets exactly one, in the order its client sent them.

The socket server's I/O thread hands each parsed request (or the encoded refusal of a
malformed one) to :meth:`RequestOrder.enqueue`; the serving loop answers them with
:meth:`RequestOrder.answer_waiting`, in arrival order. A ``reload`` is answered only
when its preparation ends, off the loop, so the requests its client sends meanwhile
are held (at most :data:`~tactedge.daemon.protocol.MAX_IN_FLIGHT`, by the server's
flow control) and answered after that reply; a run of held reloads of one model is
answered by one preparation. A handler that raises is its request's failure, answered
and logged, never the daemon's.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Callable
from typing import Any

from tactedge.daemon import protocol
from tactedge.daemon.host import ServiceHost
from tactedge.daemon.limits import LogBudget
from tactedge.daemon.reloads import Reloads, Waiters

__all__ = ["RequestOrder"]

# the service's log, whichever of its parts writes the line
log = logging.getLogger("tactedge.daemon.service")

Item = protocol.Request | bytes  # a parsed request, or the encoded refusal of a malformed one


class RequestOrder:
    """The requests of the service ``host``'s clients, answered in order.

    ``status_body(now)`` is what a ``status`` request is answered with; ``logs`` bounds
    what one client's failing requests make the daemon log."""

    def __init__(self, host: ServiceHost, reloads: Reloads, logs: LogBudget,
                 status_body: Callable[[float], dict[str, Any]]) -> None:
        self._host = host
        self._reloads = reloads
        self._logs = logs
        self._status_body = status_body
        # Unbounded by its type, bounded by the server: MAX_IN_FLIGHT per client at most
        self._requests: queue.Queue[tuple[int, Item]] = queue.Queue()
        # clients awaiting a reload's reply: their later requests, with arrival numbers
        self.held: dict[int, list[tuple[int, Item]]] = {}
        self.asked = 0  # arrival number of the last request (and SIGHUP) taken

    def enqueue(self, cid: int, req: Item) -> None:
        """From the I/O thread: hand a request to the serving loop."""
        self._requests.put_nowait((cid, req))

    def answer_waiting(self) -> None:
        """On the serving loop: answer (or hold) every request handed over so far."""
        # Nearly always nothing: a look at the queue's deque (atomic under the GIL) spares
        # the lock and the Empty exception on the path right after a publish
        if not self._requests.queue:
            return
        while True:
            try:
                cid, req = self._requests.get_nowait()
            except queue.Empty:
                return
            self.asked += 1
            held = self.held.get(cid)
            if held is None:
                self._answer(cid, req, self.asked)
            else:  # answered after its reload's reply (at most MAX_IN_FLIGHT wait)
                held.append((self.asked, req))

    def sighup(self) -> None:
        """A SIGHUP: a reload of the configured model, ordered among the requests."""
        self.asked += 1
        self.reload(None, "SIGHUP", asked=self.asked)

    def reload(self, name: str | None, origin: str, waiters: Waiters = (),
               asked: int = 0) -> None:
        """Ask for a reload; the requesters of one refused at once are answered now."""
        refused = self._reloads.request(name, origin, waiters, asked)
        if refused is not None:
            self.reply_reloads(refused[0], False, refused[1])

    def reply_reloads(self, waiters: Waiters, ok: bool, why: str | None) -> None:
        """Answer reload requests, then the requests their clients sent meanwhile."""
        server = self._host.server
        model = protocol.model_info(self._host.clf.bundle)
        for cid, rid in waiters:
            server.send_to(cid, protocol.reply("reload", rid, ok, None if ok else why,
                                               model=model))
        for cid in dict.fromkeys(cid for cid, _ in waiters):  # each client once, in order
            self.release(cid)

    def release(self, cid: int) -> None:
        """Answer what ``cid`` sent while its reload was prepared, up to its next reload."""
        held = self.held.pop(cid, None) or []
        i = 0
        while i < len(held):
            if cid in self.held:  # one of them was a reload: the rest wait for it
                self.held[cid].extend(held[i:])
                return
            asked, req = held[i]
            i += 1
            if isinstance(req, bytes) or req.kind != "reload":
                self._answer(cid, req, asked)
                continue
            # A run of reloads of one model: one preparation answers them all (it starts
            # after every one of them was sent), so a client's burst costs one, not N.
            name, run = req.args.get("model"), [(cid, req.id)]
            while i < len(held):
                asked_next, nxt = held[i]
                if (isinstance(nxt, bytes) or nxt.kind != "reload"
                        or nxt.args.get("model") != name):
                    break
                run.append((cid, nxt.id))
                asked = asked_next
                i += 1
            self.held[cid] = []
            self.reload(name, "request", run, asked)

    # -- one request ---------------------------------------------------------------------

    def _answer(self, cid: int, req: Item, asked: int) -> None:
        """One reply to ``req``, whatever happens: a handler's unexpected exception is
        this request's failure (answered, logged), never the daemon's."""
        try:
            self._answer_one(cid, req, asked)
        except Exception as exc:  # noqa: BLE001 - a request must never stop the daemon
            if isinstance(req, bytes):  # passing a refusal on failed: nothing to answer with
                log.exception("cannot send a refusal to client %d", cid)
            else:
                self._request_failed(cid, req, exc)

    def _request_failed(self, cid: int, req: protocol.Request, exc: Exception) -> None:
        ok, held_back = self._logs.take(("failed", cid))
        if ok:
            log.error("request %r of client %d failed%s", req.kind, cid,
                      f" ({held_back} more not logged)" if held_back else "",
                      exc_info=(type(exc), exc, exc.__traceback__))
        if req.kind == "reload" and self._reloads.awaits(cid, req.id):
            return  # its reply comes with its preparation's end
        self._host.server.send_to(cid, protocol.reply(
            req.kind, req.id, False, f"the daemon could not answer this request "
            f"({type(exc).__name__}: {str(exc)[:200]})"))
        if req.kind == "reload" and cid in self.held:
            self.release(cid)

    def _answer_one(self, cid: int, req: Item, asked: int) -> None:
        server = self._host.server
        if isinstance(req, bytes):  # a refusal, kept in order with the other replies
            server.send_to(cid, req)
        elif req.kind == "subscribe":
            sub = server.subscribe(cid, req.args.get("events"), req.args.get("probabilities"))
            if sub is not None:
                server.send_to(cid, protocol.reply("subscribe", req.id, True,
                                                   subscription=sub))
        elif req.kind == "status":
            body = self._status_body(time.monotonic())
            server.send_to(cid, protocol.reply("status", req.id, True, status=body))
        elif req.kind == "reload":
            self.held[cid] = []  # its later requests wait for this reply
            self.reload(req.args.get("model"), "request", [(cid, req.id)], asked)
