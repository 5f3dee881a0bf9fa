"""What the service's named parts see of it: the objects it serves with.

:class:`~tactedge.daemon.service.Service` holds the classifier, the skin, the stream,
the socket server and the notifier as its attributes, set when it starts (the model
is swapped on a reload, the notifier may be replaced before a start); its parts
(:mod:`~tactedge.daemon.ordering`, :mod:`~tactedge.daemon.reloads`,
:mod:`~tactedge.daemon.status`) read them through this view at each use, never
keeping a copy that could go stale.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

from tactedge.daemon.config import DaemonConfig
from tactedge.daemon.notify import Notifier
from tactedge.daemon.scheduling import Scheduling
from tactedge.daemon.server import SocketServer
from tactedge.runtime.classifier import Classifier

if TYPE_CHECKING:
    from tactedge.runtime.classifier import PredictionStream
    from tactedge.sources.base import FrameSource

__all__ = ["ServiceHost"]


class ServiceHost(Protocol):
    """The running service, as its parts use it."""

    @property
    def cfg(self) -> DaemonConfig: ...

    @property
    def notifier(self) -> Notifier: ...

    @property
    def clf(self) -> Classifier: ...

    @property
    def source(self) -> FrameSource: ...

    @property
    def stream(self) -> PredictionStream: ...

    @property
    def server(self) -> SocketServer: ...

    @property
    def scheduling(self) -> Scheduling: ...

    def stride(self) -> int:
        """Frames between windows, as served now (the flag's, else the bundle's)."""
        ...

    def status_text(self) -> str:
        """One line for the service manager (``STATUS=``)."""
        ...
