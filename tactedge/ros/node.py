"""The ROS 2 node of ``tactedge ros``: the daemon's events as topics, its reload as a service.

A client of the daemon like any other (:class:`~tactedge.daemon.client.DaemonClient`,
reconnecting with its backoff when the daemon restarts); the daemon never loads ROS.
One thread reads the daemon and publishes; the executor (the caller's thread) serves
the reload service and the timer that reports a daemon gone silent. Topics, types,
QoS and the diagnostics rules: ``docs/ros.md``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

# The ROS 2 client library and message packages: the 'ros' extra.
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.context import Context
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import String
from std_srvs.srv import Trigger

from tactedge.daemon.client import DaemonClient
from tactedge.errors import DaemonError
from tactedge.ros.diagnostics import STALE_PERIODS, Assessment, assess, unreachable

__all__ = ["DIAGNOSTICS_QOS", "FRAMES_QOS", "MODEL_QOS", "PREDICTIONS_QOS", "BridgeConfig",
           "TactileBridge"]

log = logging.getLogger(__name__)

# Every prediction matters to a controller and they are small: reliable, a short queue
# (a subscriber more than this many windows behind gets the newest, not a backlog).
PREDICTIONS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
# The model being served: latched, so a node that starts later learns the class names.
MODEL_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Raw frames: many a second, the newest is what a viewer wants; a late one is worthless.
FRAMES_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                        reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)
# What diagnostic_aggregator and rqt_robot_monitor subscribe with.
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE)

_LEVELS = {0: DiagnosticStatus.OK, 1: DiagnosticStatus.WARN, 2: DiagnosticStatus.ERROR,
           3: DiagnosticStatus.STALE}


@dataclass(frozen=True)
class BridgeConfig:
    """``socket``: the daemon's (None: the SDK's default). ``namespace``: where the
    topics and the service live. ``frame_id``: the headers' frame. ``frames``: also
    publish every raw taxel frame (off by default: 750 messages a second on the
    default skin). A daemon that says nothing for 2.5 status periods is reported as
    ERROR (it sends status every period, unplugged skin or not); the connection is
    kept, since a wedged daemon is restarted by its unit's watchdog and its socket
    then closes, which the bridge follows."""

    socket: str | None = None
    namespace: str = "tactedge"
    node_name: str = "tactedge_bridge"
    frame_id: str = "tactile_skin"
    frames: bool = False
    reload_timeout: float = 30.0


class TactileBridge:
    """The node: construct, then spin its :attr:`node` with an executor; :meth:`close`."""

    def __init__(self, cfg: BridgeConfig, context: Context | None = None) -> None:
        self.cfg = cfg
        node = Node(cfg.node_name, namespace=cfg.namespace, context=context)
        self.node = node
        self._predictions = node.create_publisher(String, "predictions", PREDICTIONS_QOS)
        self._model = node.create_publisher(String, "model", MODEL_QOS)
        self._diagnostics = node.create_publisher(DiagnosticArray, "/diagnostics",
                                                  DIAGNOSTICS_QOS)
        self._frames = (node.create_publisher(Image, "frames", FRAMES_QOS) if cfg.frames
                        else None)
        node.declare_parameter("reload_model", "")
        self._service = node.create_service(Trigger, "reload", self._reload)
        self.status_name = f"{node.get_fully_qualified_name()}: tactile skin"
        self._lock = threading.Lock()  # publishing vs. close()
        self._stop = threading.Event()
        self._hello: dict[str, Any] = {}
        self._status: dict[str, Any] | None = None
        self._last_status = time.monotonic()
        self._period = 1.0
        self._connected = False
        self._why_down = "waiting for the daemon"
        self._last_unreachable = 0.0
        self.published = 0  # predictions published
        self.daemon_dropped = 0  # events the daemon dropped for this bridge (slow to read)
        self.connects = 0
        self._events = ["prediction", "status", "model", *(["frames"] if cfg.frames else [])]
        self._timer = node.create_timer(0.25, self._watch)
        self._reader = threading.Thread(target=self._read, name="tactedge-daemon", daemon=True)
        self._reader.start()

    # -- reading the daemon (its own thread) -------------------------------------------

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                # reconnect_timeout: a bounded wait, so a stop is seen while no daemon runs
                with DaemonClient(self.cfg.socket, probabilities=True, reconnect_timeout=1.0,
                                  events=self._events) as client:
                    self._serve(client)
            except DaemonError as exc:
                self._down(str(exc))
            except Exception:  # a bad line or a bug: say so, and come back as after a restart
                log.exception("bridge reader failed; reconnecting")
                self._down("bridge reader failed; reconnecting")
                self._stop.wait(1.0)

    def _serve(self, client: DaemonClient) -> None:
        self._hello_from(client.hello)
        for ev in client.events():
            if self._stop.is_set():
                return
            dropped = ev.pop("dropped", 0)  # to a subscriber, a gap in seq
            if dropped:
                self.daemon_dropped += dropped
                log.warning("the daemon dropped %d events for this bridge (it fell behind)",
                            dropped)
            kind = ev.get("event")
            if kind == "prediction":
                self._publish_prediction(ev)
            elif kind == "frames":
                self._publish_frames(ev)
            elif kind == "status":
                self._publish_status(ev)
            elif kind == "hello":  # a new daemon behind the same socket
                self._hello_from(ev)
            elif kind == "model":  # a reload (served or refused): the model served now
                self._hello["model"] = ev.get("model", {})
                self._publish_model()
            elif kind == "bye":
                self._down("the daemon is stopping")

    def _hello_from(self, hello: Mapping[str, Any]) -> None:
        self._hello = dict(hello)
        self._period = float(hello.get("status_period_s", 1.0))
        self._status = None  # counters restart with a new daemon
        self._last_status = time.monotonic()
        if not self._connected:
            self.connects += 1
        self._connected = True
        self._publish_model()

    def _publish_model(self) -> None:
        model = {"daemon_pid": self._hello.get("pid"), **self._hello.get("model", {})}
        with self._lock:
            if not self._stop.is_set():
                self._model.publish(String(data=json.dumps(model)))

    def _publish_prediction(self, ev: dict[str, Any]) -> None:
        ev.pop("event", None)
        t_end = ev.get("t_end", 0)
        sec, usec = divmod(int(t_end), 1_000_000)
        ev["stamp"] = {"sec": sec, "nanosec": usec * 1000}
        ev["frame_id"] = self.cfg.frame_id
        ev["daemon_pid"] = self._hello.get("pid")
        msg = String(data=json.dumps(ev, separators=(",", ":")))
        with self._lock:
            if not self._stop.is_set():
                self._predictions.publish(msg)
                self.published += 1

    def _publish_frames(self, ev: dict[str, Any]) -> None:
        """Each frame as a ``sensor_msgs/Image`` (rows x cols, mono8 or mono16), stamped
        with its device time."""
        g = self._hello.get("source", {}).get("geometry", {})
        rows, cols = int(g.get("rows", 1)), int(g.get("cols", 1))
        wide = int(g.get("adc_bits", 8)) > 8
        dtype, encoding = (np.dtype("<u2"), "mono16") if wide else (np.dtype("u1"), "mono8")
        taxels = np.asarray(ev.get("taxels", []), dtype=np.float64)
        values = np.nan_to_num(taxels).clip(0, np.iinfo(dtype).max).astype(dtype)
        if values.ndim != 2 or values.shape[1] != rows * cols or self._frames is None:
            return
        frame_id = self.cfg.frame_id
        with self._lock:
            if self._stop.is_set():
                return
            for t_us, row in zip(ev.get("t_device", []), values, strict=False):
                sec, usec = divmod(int(t_us), 1_000_000)
                msg = Image(height=rows, width=cols, encoding=encoding, is_bigendian=0,
                            step=cols * dtype.itemsize, data=row.tobytes())
                msg.header.stamp.sec, msg.header.stamp.nanosec = sec, usec * 1000
                msg.header.frame_id = frame_id
                self._frames.publish(msg)

    def _publish_status(self, ev: dict[str, Any]) -> None:
        ev.pop("event", None)
        self._last_status = time.monotonic()
        self._send(assess(ev, self._status, self._hello), str(ev.get("source", {}).get("url")))
        self._status = ev

    def _down(self, why: str) -> None:
        if self._connected or why != self._why_down:
            log.warning("%s", why)
        self._connected = False
        self._why_down = why
        self._publish_unreachable()

    # -- the executor's side -------------------------------------------------------------

    def _publish_unreachable(self) -> None:
        self._last_unreachable = time.monotonic()
        self._send(unreachable(self._why_down, str(self.cfg.socket or "default socket")), "")

    def _watch(self) -> None:
        """ERROR on /diagnostics while no daemon speaks (once a status period)."""
        now = time.monotonic()
        if self._connected and now - self._last_status > STALE_PERIODS * self._period:
            self._connected = False
            self._why_down = f"no status from the daemon for {now - self._last_status:.1f} s"
        if not self._connected and now - self._last_unreachable >= self._period:
            self._publish_unreachable()

    def _send(self, a: Assessment, hardware_id: str) -> None:
        status = DiagnosticStatus(level=_LEVELS[a.level], name=self.status_name,
                                  message=a.message, hardware_id=hardware_id,
                                  values=[KeyValue(key=k, value=v) for k, v in a.values])
        with self._lock:
            if self._stop.is_set():
                return
            msg = DiagnosticArray(status=[status])
            msg.header.stamp = self.node.get_clock().now().to_msg()
            self._diagnostics.publish(msg)

    def _reload(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """The daemon's reload: the ``reload_model`` parameter names a bundle in its
        --models-dir; empty, the configured model."""
        name = str(self.node.get_parameter("reload_model").value or "") or None
        try:
            with DaemonClient(self.cfg.socket, reconnect=False, events=[],
                              timeout=self.cfg.reload_timeout) as client:
                model = client.reload(name)
        except DaemonError as exc:
            response.success, response.message = False, str(exc)
            return response
        except OSError as exc:
            response.success, response.message = False, f"lost the daemon: {exc}"
            return response
        response.success = True
        response.message = f"serving {model.get('digest')} ({model.get('path')})"
        return response

    def close(self) -> None:
        """Stop reading and publishing; the node is destroyed (the context stays)."""
        with self._lock:
            self._stop.set()
        # it sees the stop at its next event (status comes every period) or reconnect try;
        # a daemon thread, so a wedged daemon cannot hold the process
        self._reader.join(timeout=2.0 * self._period + 1.0)
        self.node.destroy_node()
