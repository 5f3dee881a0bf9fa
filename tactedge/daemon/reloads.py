"""Reload coordination on the serving loop: which reload runs, who is told what.

A reload is asked for by SIGHUP (the configured model) or by a client's ``reload``
request (the configured model, or a name inside ``--models-dir``). :class:`Reloads`
resolves the name (a name refused before any file is read is answered alone:
nothing is announced, and what it logs is bounded per client), hands the rest to
the :class:`~tactedge.daemon.reloader.Reloader` that prepares bundles off the loop,
and, once the serving loop has swapped a prepared model in (or kept the old one),
counts, logs and announces the outcome: the ``model`` event to every subscriber and
``READY=1`` to the service manager. The replies to the requesters, and the requests
their clients sent meanwhile, are :mod:`~tactedge.daemon.ordering`'s.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tactedge.daemon import protocol
from tactedge.daemon.host import ServiceHost
from tactedge.daemon.limits import LogBudget
from tactedge.daemon.model_files import configured_model_path, read_bundle_file, resolve_model_name
from tactedge.daemon.reloader import Reloader, ReloadJob
from tactedge.errors import TactedgeError

__all__ = ["Refusal", "Reloads", "Waiters"]

# the service's log, whichever of its parts writes the line
log = logging.getLogger("tactedge.daemon.service")

Waiters = Sequence[tuple[int, Any]]  # (client id, request id) of each reload request answered
Refusal = tuple[Waiters, str]  # requesters to answer with a refusal, and why


def _what(job: ReloadJob) -> str:
    return "the configured model" if job.name is None else repr(job.name)


class Reloads:
    """The reloads of the service ``host``; ``logs`` bounds what one client makes it log."""

    def __init__(self, host: ServiceHost, logs: LogBudget) -> None:
        self._host = host
        self._logs = logs
        self.counts = {"ok": 0, "failed": 0, "superseded": 0}
        self.reloader = Reloader(self._prepare, lambda job: host.notifier.reloading())

    def _prepare(self, path: Path) -> Any:
        """In the reload thread: load, check against the skin, run once; no swap."""
        h = self._host
        return h.clf.prepare(path, geometry=h.source.geometry, data=read_bundle_file(path))

    def request(self, name: str | None, origin: str, waiters: Waiters = (),
                asked: int = 0) -> Refusal | None:
        """Ask for a reload (SIGHUP: ``name`` None, the configured model; a request: a
        name in --models-dir or None). A name refused before any file is read, or a
        pending reload this one supersedes, is returned for its requesters' refusal;
        otherwise the bundle is prepared off the loop and :meth:`finish` tells of it."""
        try:
            path = configured_model_path(self._host.cfg) if name is None else (
                resolve_model_name(self._host.cfg.models_dir, name))
        except TactedgeError as exc:
            self._refused_name(name, waiters, str(exc))
            return waiters, str(exc)
        lost, winner = self.reloader.request(name, origin, path, waiters, asked)
        if lost is None:
            return None
        self.counts["superseded"] += 1
        log.info("reload of %s (%s) superseded by a later one of %s", _what(lost),
                 lost.origin, _what(winner))
        return lost.waiters, f"superseded by a later reload request of {_what(winner)}"

    def _refused_name(self, name: str | None, waiters: Waiters, why: str) -> None:
        """A name refused before any file is read: its reply alone. Nothing is announced
        (no RELOADING=1 / READY=1, no model event: nothing changed for anyone else), and
        what it logs is bounded per client: a loop of refused names costs its sender
        only its replies."""
        self.counts["failed"] += 1
        cid = waiters[0][0] if waiters else None
        ok, held_back = self._logs.take(("refused", cid))
        if ok:
            log.warning("reload of %s refused%s: %s",
                        "the configured model" if name is None else "a name",
                        f" ({held_back} more from this client not logged)" if held_back
                        else "", why)

    def awaits(self, cid: int, rid: Any) -> bool:
        """Is request ``rid`` of client ``cid`` answered by a reload still to finish?"""
        jobs = (self.reloader.running, self.reloader.pending)
        return any((cid, rid) in job.waiters for job in jobs if job is not None)

    def finish(self, job: ReloadJob) -> None:
        """Count, log and tell everyone of a finished reload (the model event, READY=1);
        the serving loop has swapped its model in, or kept the old one."""
        h = self._host
        why = job.error
        ok = why is None
        self.counts["ok" if ok else "failed"] += 1
        digest = h.clf.bundle.digest[:12]
        key = ("prepared", job.waiters[0][0] if job.waiters else None)
        logged, held_back = (True, 0) if job.origin != "request" else self._logs.take(key)
        more = f" ({held_back} more reloads of this client not logged)" if held_back else ""
        if logged and ok:
            log.info("reloaded (%s): model now %s%s", job.origin, digest, more)
        elif logged:
            log.warning("reload (%s) refused, model %s keeps serving%s: %s", job.origin,
                        digest, more, why)
        doc: dict[str, Any] = {"event": "model", "ok": ok, "origin": job.origin,
                               "requested": job.name, "model": protocol.model_info(h.clf.bundle)}
        if why is not None:
            doc["reason"] = why
        h.server.publish("model", protocol.encode(doc))
        h.notifier.ready(h.status_text())
