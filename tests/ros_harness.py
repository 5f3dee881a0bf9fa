"""ROS 2 in the test process: a real rclpy subscriber, and ``tactedge ros`` as a process.

Everything stays on this machine: :func:`tactedge.ros.localhost.localhost_env` (loopback
discovery, loopback and shared-memory transports only, a random domain per run) is put
in ``os.environ`` before ``rclpy.init``, and the bridge processes inherit it.
Waits are on messages arriving, with a hang guard only.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import String
from std_srvs.srv import Trigger

from tactedge.ros.node import DIAGNOSTICS_QOS, FRAMES_QOS, MODEL_QOS, PREDICTIONS_QOS

HANG_S = 60.0


class Listener:
    """A node subscribed to one bridge's topics; messages kept in order of arrival."""

    def __init__(self, namespace: str) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node(f"listener_{random.randrange(1 << 30)}", context=self.context)
        self.ns = namespace
        self.predictions: list[dict[str, Any]] = []
        self.models: list[dict[str, Any]] = []
        self.diagnostics: list[Any] = []  # DiagnosticStatus of this bridge, with arrival time
        self.frames: list[Any] = []  # sensor_msgs/Image
        self._cond = threading.Condition()
        n = self.node
        n.create_subscription(String, f"{namespace}/predictions",
                              lambda m: self._add(self.predictions, json.loads(m.data)),
                              PREDICTIONS_QOS)
        n.create_subscription(String, f"{namespace}/model",
                              lambda m: self._add(self.models, json.loads(m.data)), MODEL_QOS)
        n.create_subscription(DiagnosticArray, "/diagnostics", self._diag, DIAGNOSTICS_QOS)
        n.create_subscription(Image, f"{namespace}/frames",
                              lambda m: self._add(self.frames, m), FRAMES_QOS)
        self.reload_client: Any = n.create_client(Trigger, f"{namespace}/reload")
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(n)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # the context shut down under us
                return

    def _add(self, into: list[Any], item: Any) -> None:
        with self._cond:
            into.append(item)
            self._cond.notify_all()

    def _diag(self, msg: DiagnosticArray) -> None:
        for s in msg.status:
            if s.name.startswith(f"{self.ns}/"):
                self._add(self.diagnostics, (time.monotonic(), s))

    def wait(self, what: Callable[[], Any], deadline: float = HANG_S) -> Any:
        """The first truthy ``what()``, re-evaluated on every message."""
        end = time.monotonic() + deadline
        with self._cond:
            while True:
                got = what()
                if got:
                    return got
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(
                        f"hang guard: {len(self.predictions)} predictions, "
                        f"{len(self.diagnostics)} diagnostics, {len(self.models)} models")
                self._cond.wait(min(left, 0.5))

    def wait_diagnostic(self, level: bytes, start: int = 0) -> tuple[int, float, Any]:
        def find() -> tuple[int, float, Any] | None:
            for i in range(start, len(self.diagnostics)):
                t, s = self.diagnostics[i]
                if s.level == level:
                    return i, t, s
            return None

        found: tuple[int, float, Any] = self.wait(find)
        return found

    def reload(self) -> Any:
        assert self.reload_client.wait_for_service(timeout_sec=HANG_S)
        done = threading.Event()
        future = self.reload_client.call_async(Trigger.Request())
        future.add_done_callback(lambda _: done.set())
        assert done.wait(HANG_S), "no answer from the reload service"
        return future.result()

    def close(self) -> None:
        self.context.try_shutdown()
        self._thread.join(5)
        self.node.destroy_node()


class Bridge:
    """One ``tactedge ros`` process."""

    def __init__(self, tmp: Path, socket: Path, namespace: str, *args: str) -> None:
        self.log_path = tmp / f"bridge-{time.monotonic_ns()}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in wait()
        argv = [sys.executable, "-m", "tactedge", "ros", str(socket), "--namespace", namespace,
                *args]
        self.proc = subprocess.Popen(argv, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                     stdout=subprocess.DEVNULL, stderr=self._log)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-3000:]

    def wait(self, timeout: float = HANG_S) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            self._log.close()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        self.wait()
